"""Processes that start workers take them along when they die: a SIGKILLed `aba collect` leaves no
demonstration worker behind (parent-death signal, ``aba_runtime.lifetime``). Real processes;
only the processes this test started are signalled, by their pid; every wait is bounded."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

from ..conftest import ROOT
from ..support import process_gone, until


def _children(pid: int) -> list[int]:
    try:
        with open(f"/proc/{pid}/task/{pid}/children") as f:
            return [int(x) for x in f.read().split()]
    except FileNotFoundError:
        return []


def test_a_killed_collect_leaves_no_worker_behind(tmp_path: Path) -> None:
    proc = subprocess.Popen([sys.executable, "-m", "aba", "collect", "--task", "sweep-trash", "--episodes",
                             "40", "--workers", "2", "--out", str(tmp_path)], cwd=ROOT, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    try:
        # the pool's workers (and multiprocessing's resource tracker) are its children
        workers = until("two workers started", lambda: (c := _children(proc.pid)) and len(c) >= 2 and c, 120)
        # wait for a worker to be past its initializer (it imported the sim and is simulating)
        until("a demonstration part written", lambda: any(tmp_path.rglob("*.npz")), 180)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
        until("every worker gone", lambda: all(process_gone(w) for w in workers), 30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
