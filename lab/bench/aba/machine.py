"""The machine and its CPU, through psutil: who else is busy, and where the CPU goes during a window.

Every figure in cores is CPU seconds over wall seconds (1.0 = one core busy the whole window).
A short pool ratio is traced with these: the hub + clients (this process), each launched process
(a matcher worker above 1.0 core would be using more than one thread), the other jobs on the
machine, and ``steal`` — CPU time the hypervisor gave other guests while this VM wanted it, so a
window with a lot of it ran on a machine that stalled.
"""

from __future__ import annotations

import contextlib
import os
import platform
import re
import subprocess
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import psutil

from aba_runtime.transport import TransportConfig, use_runtime_layout

#: command lines of the other long jobs on this machine (a regular expression, as ``pgrep -f``)
BUSY_PATTERN = "aba.cli.main rollout"
_GONE = (psutil.NoSuchProcess, psutil.AccessDenied, psutil.ZombieProcess)


def cpu_count() -> int:
    """Logical CPUs of the machine."""
    return psutil.cpu_count() or 1


def loadavg() -> list[float]:
    """1, 5 and 15 minute load averages."""
    return list(psutil.getloadavg())


def _cpu_s(times: Any) -> float:
    """user + system seconds of a psutil ``cpu_times()`` result (a process's, all its threads)."""
    return float(times.user + times.system)


def _cmdline(proc: psutil.Process) -> str:
    """The command line of ``proc`` as one line ('' for kernel threads and processes gone)."""
    try:
        return " ".join(" ".join(proc.cmdline()).split())
    except _GONE:
        return ""


def busy_processes() -> list[str]:
    """'<pid> <command line>' of every other long job (command line matching ``BUSY_PATTERN``),
    this process excluded."""
    pattern, me = re.compile(BUSY_PATTERN), os.getpid()
    out = []
    for p in psutil.process_iter(["cmdline"]):
        cmd = " ".join(p.info["cmdline"] or ())
        if p.pid != me and pattern.search(cmd):
            out.append(f"{p.pid} {cmd}")
    return out


def process_cpu_s(pid: int) -> float:
    """CPU seconds (user + system, all threads) process ``pid`` has used; nan when it is gone."""
    try:
        return _cpu_s(psutil.Process(pid).cpu_times())
    except _GONE:
        return float("nan")


def threads_cpu_s(pid: int) -> dict[int, float]:
    """Per thread id of process ``pid``: CPU seconds (user + system) it has used; {} when gone."""
    try:
        return {t.id: t.user_time + t.system_time for t in psutil.Process(pid).threads()}
    except _GONE:
        return {}


def _thread_name(tid: int) -> str:
    """The kernel's name of thread ``tid`` (its ``comm``: 'python', 'rx-0', …); '?' when gone."""
    try:
        return psutil.Process(tid).name()
    except _GONE:
        return "?"


def machine_cpu() -> tuple[float, float, float]:
    """(busy, total, steal) CPU seconds of all CPUs since boot; busy counts user, nice, system,
    irq, softirq and steal, total adds idle and iowait (guest time is inside user)."""
    t = psutil.cpu_times()
    steal = float(getattr(t, "steal", 0.0))
    busy = t.user + t.nice + t.system + getattr(t, "irq", 0.0) + getattr(t, "softirq", 0.0) + steal
    return float(busy), float(busy + t.idle + getattr(t, "iowait", 0.0)), steal


def busy_cores(m0: tuple[float, float, float], m1: tuple[float, float, float]) -> float:
    """Cores the whole machine kept busy between two ``machine_cpu()`` readings; nan when no time passed."""
    return (m1[0] - m0[0]) / (m1[1] - m0[1]) * cpu_count() if m1[1] > m0[1] else float("nan")


def _snapshot(me: int) -> dict[int, tuple[psutil.Process, float]]:
    """Every process but ``me``: (its psutil handle, CPU seconds used so far)."""
    out = {}
    for p in psutil.process_iter(["cpu_times"]):
        if p.pid != me and p.info["cpu_times"] is not None:
            out[p.pid] = (p, _cpu_s(p.info["cpu_times"]))
    return out


def activity(sample_s: float = 5.0, top: int = 5) -> dict[str, Any]:
    """CPU the *other* processes use over ``sample_s`` seconds: the machine's busy cores (this
    process included, it sleeps meanwhile) and the ``top`` busiest processes other than this one,
    in cores, with their command lines (cut to 160 characters)."""
    me = os.getpid()
    m0, p0, t0 = machine_cpu(), _snapshot(me), time.perf_counter()
    time.sleep(sample_s)
    m1, p1, wall = machine_cpu(), _snapshot(me), time.perf_counter() - t0
    used = sorted(((c - p0[pid][1]) / wall, pid) for pid, (_p, c) in p1.items() if pid in p0 and c > p0[pid][1])
    busiest = [{"pid": pid, "cores": round(cores, 3), "cmd": _cmdline(p1[pid][0])[:160]}
               for cores, pid in used[::-1][:top]]
    return {"sample_s": sample_s, "busy_cores": round(busy_cores(m0, m1), 3), "busiest": busiest}


def wait_until_quiet(max_wait_s: float, poll_s: float = 60.0, log: Callable[[str], None] = print,
                     max_busy_cores: float = 0.3) -> dict[str, Any]:
    """Poll every ``poll_s`` seconds until no other long job runs (no ``BUSY_PATTERN`` process and
    the machine busy at most ``max_busy_cores``), at most ``max_wait_s`` seconds; returns what was
    seen at the start and when the wait ended, and whether the machine was quiet then."""
    t0 = time.monotonic()
    busy = first = busy_processes()
    act = first_act = activity()
    while (busy or act["busy_cores"] > max_busy_cores) and time.monotonic() - t0 < max_wait_s:
        what = busy[0] if busy else (act["busiest"][0]["cmd"] if act["busiest"] else "?")
        log(f"waiting for the machine to be quiet ({(time.monotonic() - t0) / 60:.0f} of {max_wait_s / 60:.0f} min; "
            f"others use {act['busy_cores']:.2f} cores): {what[:110]}")
        time.sleep(min(poll_s, max(0.0, max_wait_s - (time.monotonic() - t0))))
        busy, act = busy_processes(), activity()
    return {"waited_s": round(time.monotonic() - t0, 1), "max_wait_s": max_wait_s, "max_busy_cores": max_busy_cores,
            "busy_at_start": first, "activity_at_start": first_act, "busy_when_started": busy,
            "activity_when_started": act, "quiet": not busy and act["busy_cores"] <= max_busy_cores}


class CpuWindow:
    """CPU used over a ``with`` block by this process, each process of ``procs`` (name → pid),
    the threads of the processes named in ``thread_detail``, and the whole machine."""

    def __init__(self, procs: dict[str, int], thread_detail: Sequence[str] = ()) -> None:
        self.procs = procs
        self.detail = [n for n in thread_detail if n in procs]
        self._me = psutil.Process()

    def __enter__(self) -> CpuWindow:
        self.t0 = time.perf_counter()
        self.self0 = _cpu_s(self._me.cpu_times())
        self.p0 = {n: process_cpu_s(p) for n, p in self.procs.items()}
        self.th0 = {n: threads_cpu_s(self.procs[n]) for n in self.detail}
        self.m0 = machine_cpu()
        self.load0 = psutil.getloadavg()
        return self

    def __exit__(self, *exc: object) -> None:
        self.wall = time.perf_counter() - self.t0
        self.self_s = _cpu_s(self._me.cpu_times()) - self.self0
        self.p_s = {n: process_cpu_s(p) - self.p0[n] for n, p in self.procs.items()}
        th1 = {n: threads_cpu_s(self.procs[n]) for n in self.detail}
        m1 = machine_cpu()
        self.load1 = psutil.getloadavg()
        self.th_s = {n: {f"{tid} {_thread_name(tid)}": s - self.th0[n].get(tid, 0.0)
                         for tid, s in th1[n].items() if s > self.th0[n].get(tid, 0.0)} for n in self.detail}
        self.machine = busy_cores(self.m0, m1)
        self.steal = m1[2] - self.m0[2]

    def report(self) -> dict[str, Any]:
        """Cores used during the window: this process (hub + clients), each process, the machine,
        the other jobs (machine minus ours), the hypervisor's steal, and each detailed process's
        threads ('<tid> <name>') above 0.005 cores."""
        w = max(self.wall, 1e-9)
        per = {n: round(s / w, 3) for n, s in self.p_s.items()}
        ours = self.self_s / w + sum(v for v in per.values() if np.isfinite(v))
        threads = {n: {t: round(v / w, 3) for t, v in sorted(d.items(), key=lambda kv: -kv[1]) if v / w >= 0.005}
                   for n, d in self.th_s.items()}
        return {"wall_s": round(self.wall, 3), "hub_and_clients_cores": round(self.self_s / w, 3),
                "processes_cores": per, "machine_busy_cores": round(self.machine, 3),
                "other_jobs_cores": round(self.machine - ours, 3), "loadavg_1m": [self.load0[0], self.load1[0]],
                # counted in machine_busy_cores too
                "steal_cores": round(self.steal / w, 3),
                "worker_threads_cores": threads}


def _cpu_model() -> str:
    """The CPU's model name ('' where /proc/cpuinfo has none; psutil does not report it)."""
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    return platform.processor()


def _thread_pools() -> dict[str, int]:
    """Threads of each numeric library's pool, as a matcher worker sees them (the same imports)."""
    with contextlib.suppress(Exception):
        import cv2
        from threadpoolctl import threadpool_info

        import services.matcher.id_side  # noqa: F401

        pools = {f"{i['internal_api']}:{i.get('prefix', '')}": int(i["num_threads"]) for i in threadpool_info()}
        pools["opencv"] = int(cv2.getNumThreads())
        return pools
    return {}


def machine_info() -> dict[str, Any]:
    """Where the benchmark ran: CPUs (count, this process's affinity, model), versions, the git
    commit, the numeric libraries' thread pools and the Zenoh layout every launched process uses."""
    me = psutil.Process()
    affinity = len(me.cpu_affinity()) if hasattr(me, "cpu_affinity") else None
    commit = ""
    with contextlib.suppress(OSError, subprocess.SubprocessError):
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                                timeout=10).stdout.strip()
    return {"cpu_count": cpu_count(), "cpu_affinity": affinity, "cpu_model": _cpu_model(),
            "python": platform.python_version(), "numpy": np.__version__, "platform": platform.platform(),
            "git_commit": commit, "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY", ""),
            "thread_pools": _thread_pools(),
            "zenoh": {"runtime": use_runtime_layout(), "shared_memory": TransportConfig().shared_memory}}
