"""``aba bench tools``: what the operator tools cost a running episode.

One system on loopback (the shipped checkpoints); ``pairs`` pairs of the same episode (same task,
condition, method and seed), one run without and one with ``aba record`` (all channels, decoded
ones included) attached, in the order A B B A A B … so slow drift of the machine's load falls on
both sides alike. Each episode's wall time (reset to the episode summary, s) is measured in the
controller; the recorder is started before and stopped after its episode and is not timed
itself. ``aba monitor`` runs its live dashboard (rendering to a pipe as to a terminal) through
both sides, so the difference is the recorder's alone; the CPU time each tool used over each
episode (psutil, user + system) is reported as a share of one core.

Output (JSON): per-episode times, the median ratio with/without − 1 (``overhead``), the tools'
CPU shares, the machine's load averages, and ``checks`` against the issue's targets (recorder
≤ 5 % wall time, monitor ≤ 5 % of a core). On a shared 2-core machine the pair-to-pair spread is
reported too (``spread``), and a distribution-free 95 % interval of the median overhead
(``overhead_ci95``): an overhead inside an interval that spans 0 is not resolved.
"""

from __future__ import annotations

import json
import math
import os
import signal
import statistics
import subprocess
import sys
import time
import uuid
from pathlib import Path
from typing import Any

import typer

ABA = [sys.executable, "-m", "aba"]


def _cpu_s(pid: int) -> float:
    import psutil

    t = psutil.Process(pid).cpu_times()
    return float(t.user + t.system)


def _wait_line(proc: subprocess.Popen, contains: str, timeout: float = 60.0) -> None:
    import select

    assert proc.stderr is not None
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if select.select([proc.stderr], [], [], 0.2)[0]:
            line = proc.stderr.readline()
            if contains in line:
                return
            if not line and proc.poll() is not None:
                break
    raise RuntimeError(f"{' '.join(proc.args[3:5])}: no {contains!r} line within {timeout:g} s")


def median_interval(values: list[float], level: float = 0.95) -> tuple[float, float] | None:
    """A distribution-free interval for the median (order statistics, binomial(n, ½)): the widest
    symmetric pair (x_(k), x_(n+1-k)) whose coverage is at least ``level``; None below 6 values."""
    n = len(values)
    if n < 6:
        return None
    xs = sorted(values)
    k = 0
    # coverage of (x_(j), x_(n+1-j)) is 1 - 2·P(Bin(n, ½) < j); take the largest j that keeps ≥ level
    for j in range(1, n // 2 + 1):
        tail = sum(math.comb(n, i) for i in range(j)) / 2 ** n
        if 1 - 2 * tail >= level:
            k = j
    return None if k == 0 else (xs[k - 1], xs[n - k])


def _episode(session: Any, launcher: Any, pool: Any, task: str, condition: str, seed: int, method: str, pair: int,
             recorded: bool, monitor: subprocess.Popen, out_dir: Path) -> dict[str, Any]:
    """One timed episode, with ``aba record`` attached when ``recorded`` (started before, stopped
    after, not timed); its row: wall time, steps, and the tools' CPU over the episode."""
    from aba.loop.rollout import run_episode

    recorder = None
    path = out_dir / f"bench-{pair}.mcap"
    if recorded:
        recorder = subprocess.Popen([*ABA, "record", "--out", str(path), "--connect", launcher.endpoint,
                                     "--namespace", launcher.namespace, "--json"], stdout=subprocess.PIPE,
                                    stderr=subprocess.PIPE, text=True)
        _wait_line(recorder, "recording")
        time.sleep(0.5)  # its subscription declared through the hub before the episode starts
    tools = [monitor, *([recorder] if recorder is not None else [])]
    cpu0 = [_cpu_s(p.pid) for p in tools]
    t0 = time.perf_counter()
    rec = run_episode(session, launcher.keys, task, condition, seed, method, pool=pool, timeout=60)
    wall = time.perf_counter() - t0
    cpu = [_cpu_s(p.pid) - c for p, c in zip(tools, cpu0, strict=True)]
    row: dict[str, Any] = {"pair": pair, "recorded": recorded, "seed": seed, "wall_s": round(wall, 3),
                           "steps": rec.steps, "success": rec.success, "monitor_cpu_core": round(cpu[0] / wall, 4)}
    if recorder is not None:
        recorder.send_signal(signal.SIGINT)
        out, _err = recorder.communicate(timeout=60)
        doc = json.loads(out)
        row.update(recorder_cpu_core=round(cpu[1] / wall, 4), recorded_messages=doc["messages"],
                   recorded_mb=round(doc["bytes"] / 1e6, 3), recorder_dropped=doc["dropped"])
        path.unlink(missing_ok=True)
    return row


def run(checkpoints: Path, task: str, condition: str, method: str, pairs: int, seed: int, out_dir: Path) -> dict[str, Any]:
    """Run the benchmark (see the module docstring); the JSON document."""
    from aba.loop.rollout import run_episode
    from aba_runtime.launcher import Launcher
    from aba_runtime.pool import MatcherPool
    from aba_runtime.supervision import default_specs
    from aba_runtime.transport import client_config, free_port, open_session

    extra = {"policy": ["--checkpoints", str(checkpoints)], "detector": ["--checkpoints", str(checkpoints)],
             "matcher": ["--checkpoints", str(checkpoints), "--preload", task]}
    launcher = Launcher(namespace=f"bench{uuid.uuid4().hex[:8]}", port=free_port(), specs=default_specs(1, extra))
    out_dir.mkdir(parents=True, exist_ok=True)
    episodes: list[dict[str, Any]] = []
    env = {**os.environ, "TTY_COMPATIBLE": "1", "TTY_INTERACTIVE": "1", "COLUMNS": "140"}
    with launcher:
        launcher.wait_ready(180)
        session = open_session(client_config(launcher.endpoint))
        pool = MatcherPool(session, launcher.keys)
        try:
            pool.wait_for(1, timeout=60)
            run_episode(session, launcher.keys, task, condition, seed, method, pool=pool, timeout=60)  # warm-up
            # the monitor runs through both sides (its CPU is reported); only the recorder differs
            monitor = subprocess.Popen([*ABA, "monitor", "--connect", launcher.endpoint, "--namespace",
                                        launcher.namespace], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                       text=True, env=env)
            time.sleep(3.0)  # the monitor's start-up (imports, first status query) is not its steady state
            order = [(i, rec) for i in range(pairs) for rec in ((False, True) if i % 2 == 0 else (True, False))]
            try:
                for i, recorded in order:
                    episodes.append(_episode(session, launcher, pool, task, condition, seed + i, method, i,
                                             recorded, monitor, out_dir))
            finally:
                monitor.send_signal(signal.SIGINT)
                try:
                    monitor.wait(30)
                except subprocess.TimeoutExpired:
                    monitor.kill()
                    monitor.wait(10)
        finally:
            pool.close()
            session.close()
    ratios = []
    for i in range(pairs):
        a = next(e for e in episodes if e["pair"] == i and not e["recorded"])
        b = next(e for e in episodes if e["pair"] == i and e["recorded"])
        ratios.append(b["wall_s"] / a["wall_s"] - 1 if a["steps"] == b["steps"] else None)
    same = [r for r in ratios if r is not None]
    overhead = statistics.median(same) if same else None
    ci = median_interval(same)
    mon = [e["monitor_cpu_core"] for e in episodes]
    recd = [e["recorder_cpu_core"] for e in episodes if e["recorded"]]
    return {
        "what": "episode wall time without and with `aba record` attached (`aba monitor` attached to both); the "
                "tools' CPU",
        "task": task, "condition": condition, "method": method, "pairs": pairs,
        "episodes": episodes,
        "overhead": None if overhead is None else round(overhead, 4),
        "pair_overheads": [None if r is None else round(r, 4) for r in ratios],
        "spread": round(statistics.pstdev(same), 4) if len(same) > 1 else None,
        "overhead_ci95": None if ci is None else [round(ci[0], 4), round(ci[1], 4)],
        "monitor_cpu_core_mean": round(statistics.mean(mon), 4),
        "recorder_cpu_core_mean": round(statistics.mean(recd), 4),
        "machine": {"cpus": os.cpu_count(), "loadavg": [round(x, 2) for x in os.getloadavg()]},
        "checks": {"recorder_overhead_le_5pct": overhead is not None and overhead <= 0.05,
                   "monitor_le_5pct_core": statistics.mean(mon) <= 0.05},
    }


def command(
    checkpoints: Path = typer.Option(Path("checkpoints"), help="shipped checkpoints, one folder per task"),
    task: str = typer.Option("sweep-trash", help="task of the timed episodes"),
    condition: str = typer.Option("doritos", help="condition (an OOD one makes the loop ask and intervene)"),
    method: str = typer.Option("aba", help="method of the timed episodes"),
    pairs: int = typer.Option(3, min=1, max=50, help="pairs of episodes (without / with the tools)"),
    seed: int = typer.Option(1000, help="seed of the first pair (pair i uses seed + i)"),
    out: Path | None = typer.Option(None, help="also write the JSON document here"),
    work: Path = typer.Option(Path("runs") / "bench-record", help="folder for the (deleted) recordings"),
) -> None:
    """Wall time an episode loses to `aba record`, and the CPU of `aba record` and `aba monitor` (prints JSON)."""
    doc = run(checkpoints, task, condition, method, pairs, seed, work)
    text = json.dumps(doc, indent=2)
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(text + "\n")
    typer.echo(text)
