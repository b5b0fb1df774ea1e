"""``aba bench aba``: latency and throughput of the ABA core on this machine (issue #5).

What it measures, with the shipped checkpoints (``checkpoints/<task>/``: embedding bank, plan
bank, mask indexes, OOD calibration; no dataset):

1. **Detector** — ``OODDetector.score`` on one embedding per call (bank rows plus Gaussian noise of
   ``noise`` × the per-dimension std), p50 / p99 in µs per task; in-process (the vectorised
   nearest-neighbour scoring) and as a round trip through the detector service over Zenoh
   (``aba.runtime.clients.DetectorClient``). Target: ≤ 1 ms per step (p50).
2. **Matcher** — one OOD query at the **full candidate count** (λ_q off: one candidate per ID
   trajectory), for backends ``sim`` (simulator masks) and ``cv`` (masks from RGB). Queries are
   real OOD observations: the task's OOD condition (sweep-trash/doritos, object-in-cup/pencil)
   simulated with the scripted demonstrator for a few seeds, an observation every ``stride``
   steps, matched with the oracle's refined correspondence ("match doritos with m&ms; align left
   and right edges"). The candidates' plans come from the shipped plan bank through
   ``TaskSide.plans_of`` — passed exactly as the matcher worker passes them, so K-means runs per
   query as it does in the service. p50 / p99 ms and the median / p99 of each step
   (``MatchResult.timings_ms``); in-process, and through one matcher worker over Zenoh
   (``MatchRequest`` via ``aba.runtime.clients.MatcherPool``; the worker's own ``timings_ms`` come back in
   the reply, the rest is segmentation labels, ẑ, codec and transport). Target: p50 ≤ 50 ms.
   **Queries are distinct.** The matcher caches the mode labels of its last ``mode_cache`` (16)
   candidate sets (a refinement at the same step reuses them). The queries cycle through the
   observations, so with few of them a worker would answer from that cache — and with 2 workers
   each sees half the observations, so the cache would make a pool scale better than linearly (an
   earlier version of this benchmark, 3 seeds × stride 8, measured 2.45× that way). The defaults
   (10 seeds, stride 4: 100+ observations per task) keep every worker's cycle longer than the
   cache; the report says so per task (``queries.<task>.cache_hits_possible``, false).
3. **Matcher pool** — requests/s of the pool with 1 and with 2 workers of **one** running system
   (2 matcher workers launched with ``--lambda-q 1000``, so a worker keeps every trajectory's
   nearest row = the full candidate count; the 1-worker pool is ``MatcherPool(only=[first
   worker])``, the other worker idles), driven by ``pool_threads`` client threads through one
   thread-safe ``MatcherPool``, ``pool_requests`` requests per measurement. The measurements are
   interleaved in rounds whose order alternates — (1, 2), (2, 1), (1, 2), … for ``pool_repeats``
   rounds, so a steady drift of the machine's speed favours neither side — and the ratio is the
   median of the per-round ratios (the round with the median throughput is reported per worker
   count, with every round's figure). The benchmark queries through the hub's own session, as
   ``aba rollout``'s controller does.
   The query is the heaviest realistic one (object-in-cup, 200 candidates). CPU time of every
   process during the timed window is reported (``/proc``), so a short ratio can be traced to
   the hub + clients (this process), the workers (a worker above 1.0 core would be using more
   than one thread), the idle services, or other jobs on the machine. Target: ratio ≥ 1.8.

``run_benchmark(...)`` returns the report (a JSON-able dict); ``command`` is the typer command
(``aba bench aba --help``). Progress goes to stderr, the JSON to stdout (and ``--out``).
"""

from __future__ import annotations

import contextlib
import itertools
import json
import os
import platform
import shlex
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import typer

from aba.runtime.transport import TransportConfig, use_runtime_layout

TASKS = ("sweep-trash", "object-in-cup")
# the OOD condition of each task and the oracle's refined correspondence for its object
OOD_QUERY = {
    "sweep-trash": ("doritos", "match doritos with m&ms; align left and right edges"),
    "object-in-cup": ("pencil", "match pencil with pen; align left and right edges"),
}
BACKENDS = ("sim", "cv")
TARGETS = {"detector_p50_us": 1000.0, "matcher_p50_ms": 50.0, "pool_ratio": 1.8}
BUSY_PATTERN = "aba.app.cli rollout"  # the other long jobs on this machine
_CLK_TCK = os.sysconf("SC_CLK_TCK")


# ----------------------------------------------------------------------------- small helpers
def _stats(values: Sequence[float], digits: int = 3) -> dict[str, float | int]:
    a = np.asarray(values, dtype=np.float64)
    if a.size == 0:
        return {"n": 0}
    return {"n": int(a.size), "p50": round(float(np.percentile(a, 50)), digits),
            "p99": round(float(np.percentile(a, 99)), digits), "mean": round(float(a.mean()), digits),
            "min": round(float(a.min()), digits), "max": round(float(a.max()), digits)}


def _steps(parts: dict[str, list[float]]) -> dict[str, dict[str, float]]:
    return {k: {"p50": round(float(np.median(v)), 3), "p99": round(float(np.percentile(v, 99)), 3)}
            for k, v in parts.items()}


def busy_processes() -> list[str]:
    """Command lines of the other long jobs (``pgrep -af 'aba.app.cli rollout'``), not this process."""
    try:
        out = subprocess.run(["pgrep", "-af", BUSY_PATTERN], capture_output=True, text=True, timeout=10).stdout
    except (OSError, subprocess.SubprocessError):
        return []
    me = os.getpid()
    return [ln for ln in out.splitlines() if ln and int(ln.split(None, 1)[0]) != me]


def activity(sample_s: float = 5.0, top: int = 5) -> dict[str, Any]:
    """CPU the *other* processes use over ``sample_s`` seconds: machine busy cores (from /proc/stat)
    and the busiest processes (not this one) with their command lines."""
    me = os.getpid()

    def snap() -> dict[int, float]:
        out = {}
        for d in Path("/proc").iterdir():
            if d.name.isdigit() and int(d.name) != me:
                v = _proc_cpu_s(int(d.name))
                if np.isfinite(v):
                    out[int(d.name)] = v
        return out

    m0, p0, t0 = _machine_cpu(), snap(), time.perf_counter()
    time.sleep(sample_s)
    m1, p1, wall = _machine_cpu(), snap(), time.perf_counter() - t0
    ncpu = os.cpu_count() or 1
    machine = (m1[0] - m0[0]) / (m1[1] - m0[1]) * ncpu if m1[1] > m0[1] else float("nan")
    procs = sorted(((p1[p] - p0[p]) / wall, p) for p in p1 if p in p0 and p1[p] > p0[p])[::-1][:top]
    busiest = []
    for cores, pid in procs:
        with contextlib.suppress(OSError):
            cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            cmd = " ".join(cmd.split())
            busiest.append({"pid": pid, "cores": round(cores, 3), "cmd": cmd[:160]})
    return {"sample_s": sample_s, "busy_cores": round(machine, 3), "busiest": busiest}


def wait_until_quiet(max_wait_s: float, poll_s: float = 60.0, log: Callable[[str], None] = print,
                     max_busy_cores: float = 0.3) -> dict[str, Any]:
    """Poll every ``poll_s`` until no other long job runs (no ``aba.app.cli rollout`` process and the
    other processes use at most ``max_busy_cores``), at most ``max_wait_s``; what was seen."""
    t0 = time.monotonic()
    first = busy_processes()
    act = activity()
    first_act = act
    busy = first
    while (busy or act["busy_cores"] > max_busy_cores) and time.monotonic() - t0 < max_wait_s:
        what = busy[0] if busy else (act["busiest"][0]["cmd"] if act["busiest"] else "?")
        log(f"waiting for the machine to be quiet ({(time.monotonic() - t0) / 60:.0f} of {max_wait_s / 60:.0f} min; "
            f"others use {act['busy_cores']:.2f} cores): {what[:110]}")
        time.sleep(min(poll_s, max(0.0, max_wait_s - (time.monotonic() - t0))))
        busy, act = busy_processes(), activity()
    return {"waited_s": round(time.monotonic() - t0, 1), "max_wait_s": max_wait_s, "max_busy_cores": max_busy_cores,
            "busy_at_start": first, "activity_at_start": first_act, "busy_when_started": busy,
            "activity_when_started": act, "quiet": not busy and act["busy_cores"] <= max_busy_cores}


def _proc_cpu_s(pid: int) -> float:
    """utime + stime of process ``pid`` (all its threads), seconds; nan when it is gone."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / _CLK_TCK
    except (OSError, IndexError, ValueError):
        return float("nan")


def _threads_cpu_s(pid: int) -> dict[str, float]:
    """Per thread of ``pid``: '<tid> <name>' → utime + stime seconds."""
    out = {}
    with contextlib.suppress(OSError):
        for d in Path(f"/proc/{pid}/task").iterdir():
            with contextlib.suppress(OSError, IndexError, ValueError):
                raw = (d / "stat").read_text()
                name = raw[raw.index("(") + 1: raw.rindex(")")]
                f = raw.rsplit(")", 1)[1].split()
                out[f"{d.name} {name}"] = (int(f[11]) + int(f[12])) / _CLK_TCK
    return out


def _cpu_jiffies() -> list[int]:
    """The all-CPUs line of /proc/stat (user, nice, system, idle, iowait, irq, softirq, steal, …);
    empty when unreadable."""
    try:
        return [int(x) for x in Path("/proc/stat").read_text().splitlines()[0].split()[1:]]
    except (OSError, ValueError, IndexError):
        return []


def _machine_cpu() -> tuple[float, float]:
    """(busy, total) jiffies of all CPUs from /proc/stat."""
    vals = _cpu_jiffies()
    if len(vals) < 4:
        return float("nan"), float("nan")
    idle = vals[3] + (vals[4] if len(vals) > 4 else 0)
    return float(sum(vals[:8]) - idle), float(sum(vals[:8]))


def _steal_s() -> float:
    """CPU time the hypervisor gave to other guests while this VM wanted it (all CPUs, seconds;
    /proc/stat's ``steal``): a round with a lot of it was measured on a machine that stalled."""
    vals = _cpu_jiffies()
    return vals[7] / _CLK_TCK if len(vals) > 7 else float("nan")


def _self_cpu_s() -> float:
    t = os.times()
    return t.user + t.system


class CpuWindow:
    """CPU used by this process, each launched process and the whole machine over a window."""

    def __init__(self, procs: dict[str, int], thread_detail: Sequence[str] = ()) -> None:
        self.procs = procs
        self.detail = [n for n in thread_detail if n in procs]

    def __enter__(self) -> CpuWindow:
        self.t0 = time.perf_counter()
        self.self0 = _self_cpu_s()
        self.p0 = {n: _proc_cpu_s(p) for n, p in self.procs.items()}
        self.th0 = {n: _threads_cpu_s(self.procs[n]) for n in self.detail}
        self.m0 = _machine_cpu()
        self.steal0 = _steal_s()
        self.load0 = os.getloadavg()
        return self

    def __exit__(self, *exc: object) -> None:
        self.wall = time.perf_counter() - self.t0
        self.self_s = _self_cpu_s() - self.self0
        self.p_s = {n: _proc_cpu_s(p) - self.p0[n] for n, p in self.procs.items()}
        th1 = {n: _threads_cpu_s(self.procs[n]) for n in self.detail}
        self.th_s = {n: {t: v - self.th0[n].get(t, 0.0) for t, v in th1[n].items()} for n in self.detail}
        m1 = _machine_cpu()
        self.steal = _steal_s() - self.steal0
        self.machine = ((m1[0] - self.m0[0]) / (m1[1] - self.m0[1]) * (os.cpu_count() or 1)
                        if m1[1] > self.m0[1] else float("nan"))
        self.load1 = os.getloadavg()

    def report(self) -> dict[str, Any]:
        """Cores used (CPU seconds / wall seconds) during the window."""
        w = max(self.wall, 1e-9)
        per = {n: round(s / w, 3) for n, s in self.p_s.items()}
        ours = self.self_s / w + sum(v for v in per.values() if np.isfinite(v))
        threads = {n: {t: round(v / w, 3) for t, v in sorted(d.items(), key=lambda kv: -kv[1]) if v / w >= 0.005}
                   for n, d in self.th_s.items()}
        return {"wall_s": round(self.wall, 3), "hub_and_clients_cores": round(self.self_s / w, 3),
                "processes_cores": per, "machine_busy_cores": round(self.machine, 3),
                "other_jobs_cores": round(self.machine - ours, 3), "loadavg_1m": [self.load0[0], self.load1[0]],
                # cores' worth of time the hypervisor gave other guests (counted in machine_busy_cores)
                "steal_cores": round(self.steal / w, 3),
                # per thread ('<tid> <name>') of each matcher worker, threads above 0.005 cores
                "worker_threads_cores": threads}


class Phases:
    """A rich progress bar on stderr (or nothing)."""

    def __init__(self, enabled: bool = True) -> None:
        self.enabled = enabled
        self._bar = None
        if enabled:
            from rich.console import Console
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

            self.console = Console(stderr=True, highlight=False)
            self._bar = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                                 TimeElapsedColumn(), console=self.console)

    def __enter__(self) -> Phases:
        if self._bar is not None:
            self._bar.start()
        return self

    def __exit__(self, *exc: object) -> None:
        if self._bar is not None:
            self._bar.stop()

    def log(self, text: str) -> None:
        if self._bar is not None:
            self._bar.console.print(text, markup=False)

    def phase(self, name: str, total: int) -> Callable[[int], None]:
        if self._bar is None:
            return lambda n=1: None
        job = self._bar.add_task(name, total=total)
        return lambda n=1: self._bar.advance(job, n)  # type: ignore[union-attr]


# ----------------------------------------------------------------------------- queries
def ood_observations(task: str, condition: str, seeds: int = 3, stride: int = 8, max_per_seed: int | None = None,
                     catalog: Any = None) -> list[dict[str, Any]]:
    """Observations of the scripted demonstrator on an OOD condition: every ``stride`` steps of
    ``seeds`` episodes (images, segmentation, proprio, seed, step)."""
    from services.sim.env import AbaSimEnv

    env = AbaSimEnv(task, condition, catalog=catalog)
    out: list[dict[str, Any]] = []
    try:
        for seed in range(seeds):
            obs, _ = env.reset(seed=1000 + seed)
            demo = env.demonstrator()
            taken = 0
            while True:
                if obs["step"] % stride == 0:
                    out.append({"images": {c: v.copy() for c, v in obs["images"].items()},
                                "segmentation": {c: v.copy() for c, v in obs["segmentation"].items()},
                                "proprio": np.asarray(obs["proprio"], np.float32).copy(), "seed": 1000 + seed,
                                "step": int(obs["step"])})
                    taken += 1
                if demo.finished or env.sim.step_count >= env.max_steps or (max_per_seed and taken >= max_per_seed):
                    break
                obs, _r, term, trunc, _i = env.step(demo.act())
                if term or trunc:
                    break
    finally:
        env.close()
    return out


def distinct_by_proprio(observations: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The first observation of each distinct proprioception (every episode starts at the same
    pose), so that no two queries share a candidate set."""
    seen: set[bytes] = set()
    out = []
    for o in observations:
        key = np.asarray(o["proprio"], np.float32).tobytes()
        if key not in seen:
            seen.add(key)
            out.append(o)
    return out


def _request(task: str, text: str, obs: dict[str, Any], backend: str, top_m: int, tag: str) -> Any:
    from aba_proto import MatchRequest

    return MatchRequest(f"bench-{tag}", "bench", int(obs["step"]), task, text, proprio=obs["proprio"],
                        images=obs["images"], segmentation=obs["segmentation"] if backend == "sim" else None,
                        top_m=top_m, backend=backend, method="aba")


# ----------------------------------------------------------------------------- 1. detector
def detector_queries(bank_z: np.ndarray, n: int, noise: float, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    rows = rng.integers(0, len(bank_z), n)
    std = bank_z.std(0, keepdims=True)
    scale = rng.uniform(0.0, noise, (n, 1))  # from exact bank rows (ID) to far off (OOD)
    return (bank_z[rows] + scale * std * rng.standard_normal((n, bank_z.shape[1]))).astype(np.float32)


def bench_detector_inprocess(ckpt_dir: Path, queries: int, noise: float, warmup: int = 20,
                             advance: Callable[[int], None] = lambda n=1: None) -> dict[str, Any]:
    from threadpoolctl import threadpool_limits

    from services.detector.service import load_detector

    det, bank = load_detector(ckpt_dir)
    zs = detector_queries(bank.z, queries + warmup, noise)

    def timed(count: bool) -> tuple[list[float], list[float], int]:
        lat, cpu, flagged = [], [], 0
        for i, z in enumerate(zs):
            t, c = time.perf_counter_ns(), time.process_time_ns()
            _s, ood, _n = det.score(z)
            dt, dc = (time.perf_counter_ns() - t) / 1e3, (time.process_time_ns() - c) / 1e3
            if i >= warmup:
                lat.append(dt)
                cpu.append(dc)
                flagged += bool(ood[0])
                if count:
                    advance(1)
        return lat, cpu, flagged

    lat, cpu, flagged = timed(True)  # as the detector service runs it (numpy's default BLAS threads)
    with threadpool_limits(1, user_api="blas"):
        lat1, cpu1, _f = timed(False)
    return {"bank_rows": len(bank), "dim": int(bank.z.shape[1]), "threshold": round(det.threshold, 5),
            "k": det.calibration.k, "noise_max": noise, "ood_fraction": round(flagged / max(1, len(lat)), 3),
            "latency_us": _stats(lat, 1), "cpu_us_p50": round(float(np.median(cpu)), 1),
            # the same calls with BLAS limited to one thread (threadpoolctl), for comparison
            "blas_1_thread": {"latency_us": _stats(lat1, 1), "cpu_us_p50": round(float(np.median(cpu1)), 1)}}


def bench_detector_service(session: Any, keys: Any, task: str, ckpt_dir: Path, queries: int, noise: float,
                           warmup: int = 10, advance: Callable[[int], None] = lambda n=1: None) -> dict[str, Any]:
    from aba.domain.embedding_bank import load_bank
    from aba.runtime.clients import DetectorClient

    bank = load_bank(ckpt_dir / "embedding_bank.npz")
    zs = detector_queries(bank.z, queries + warmup, noise, seed=1)
    client = DetectorClient(session, keys, task)
    lat, flagged = [], 0
    for i, z in enumerate(zs):
        t = time.perf_counter_ns()
        v = client.score("bench", i, z)
        dt = (time.perf_counter_ns() - t) / 1e3
        if i >= warmup:
            lat.append(dt)
            flagged += v.is_ood
            advance(1)
    return {"ood_fraction": round(flagged / max(1, len(lat)), 3), "round_trip_us": _stats(lat, 1)}


# ----------------------------------------------------------------------------- 2. matcher
def bench_matcher_inprocess(side: Any, task: str, text: str, observations: list[dict[str, Any]], backend: str,
                            queries: int, top_m: int = 5, warmup: int = 2,
                            advance: Callable[[int], None] = lambda n=1: None) -> dict[str, Any]:
    matcher = side.matcher(backend)
    lat, cpu, n_cand, entropies = [], [], [], []
    parts: dict[str, list[float]] = {}
    for i in range(warmup + queries):
        obs = observations[i % len(observations)]
        seg = obs["segmentation"] if backend == "sim" else None
        t, c = time.perf_counter(), time.process_time()
        # side.plans_of exactly as the worker passes it (services/matcher/service.py)
        res = matcher.match(obs["images"], seg, obs["proprio"], text, top_m, plans_fn=side.plans_of, backend=backend)
        dt, dc = (time.perf_counter() - t) * 1e3, (time.process_time() - c) * 1e3
        if i < warmup:
            continue
        lat.append(dt)
        cpu.append(dc)
        n_cand.append(len(res.rows))
        entropies.append(res.entropy)
        for k, v in res.timings_ms.items():
            parts.setdefault(k, []).append(v)
        advance(1)
    return {"candidates": int(np.median(n_cand)), "candidates_min": int(np.min(n_cand)),
            "latency_ms": _stats(lat), "cpu_ms_p50": round(float(np.median(cpu)), 3),
            # process CPU / wall over the queries: above 1 would mean the matching uses more than one thread
            "cpu_per_wall": round(float(np.sum(cpu) / max(np.sum(lat), 1e-9)), 3),
            "entropy_mean": round(float(np.nanmean(entropies)), 3), "steps_ms": _steps(parts)}


def bench_matcher_service(pool: Any, task: str, text: str, observations: list[dict[str, Any]], backend: str,
                          queries: int, top_m: int = 5, warmup: int = 2,
                          advance: Callable[[int], None] = lambda n=1: None) -> dict[str, Any]:
    lat, worker_total, outside, n_cand = [], [], [], []
    parts: dict[str, list[float]] = {}
    for i in range(warmup + queries):
        obs = observations[i % len(observations)]
        req = _request(task, text, obs, backend, top_m, f"svc-{backend}-{i}")
        t = time.perf_counter()
        reply = pool.match(req)
        dt = (time.perf_counter() - t) * 1e3
        if i < warmup:
            continue
        lat.append(dt)
        n_cand.append(len(reply.traj_ids))
        total = float(reply.timings_ms.get("total", float("nan")))
        worker_total.append(total)
        outside.append(dt - total)
        for k, v in reply.timings_ms.items():
            parts.setdefault(k, []).append(float(v))
        advance(1)
    return {"candidates": int(np.median(n_cand)), "round_trip_ms": _stats(lat),
            "worker_match_ms": _stats(worker_total),
            "outside_match_ms": _stats(outside),  # the worker's labels + ẑ, codec, Zenoh (round trip − match)
            "worker_steps_ms": _steps(parts)}


# ----------------------------------------------------------------------------- 3. pool
def pool_throughput(pool: Any, task: str, text: str, observations: list[dict[str, Any]], backend: str,
                    requests: int, threads: int, procs: dict[str, int], top_m: int = 5, tag: str = "",
                    advance: Callable[[int], None] = lambda n=1: None) -> dict[str, Any]:
    counter = itertools.count()
    lat: list[float] = []
    errors: list[str] = []
    served0 = dict(pool.served)
    retries0 = pool.retries
    start = threading.Barrier(threads + 1)

    def client() -> None:
        start.wait()
        while True:
            i = next(counter)
            if i >= requests:
                return
            req = _request(task, text, observations[i % len(observations)], backend, top_m, f"pool{tag}-{i}")
            t = time.perf_counter()
            try:
                pool.match(req)
            except Exception as exc:  # reported, not hidden: a failed request is not counted as served
                errors.append(f"{type(exc).__name__}: {exc}")
                continue
            lat.append((time.perf_counter() - t) * 1e3)
            advance(1)

    workers = [threading.Thread(target=client, daemon=True) for _ in range(threads)]
    for w in workers:
        w.start()
    with CpuWindow(procs, [n for n in procs if n.startswith("matcher")]) as win:
        start.wait()
        for w in workers:
            w.join()
    served = {k: v - served0.get(k, 0) for k, v in pool.served.items() if v - served0.get(k, 0)}
    return {"workers": len(pool.workers()), "client_threads": threads, "requests": requests,
            "completed": len(lat), "errors": len(errors), "first_error": errors[0] if errors else "",
            "requests_per_s": round(len(lat) / win.wall, 3), "latency_ms": _stats(lat),
            "served_per_worker": served, "retries": pool.retries - retries0, "cpu": win.report()}


def _worker_cores(r: dict[str, Any]) -> float:
    """Cores used by the matcher workers during one pool measurement."""
    return float(sum(v for k, v in r["cpu"]["processes_cores"].items() if k.startswith("matcher")))


def pool_diagnosis(one: dict[str, Any], two: dict[str, Any]) -> dict[str, Any]:
    """Where the 2-worker throughput went: CPU granted to the workers, requests per worker-core
    second (the pool's efficiency, independent of how much CPU the machine could give), and the CPU
    taken by the hub + clients and by other jobs."""
    c1, c2 = _worker_cores(one), _worker_cores(two)
    e1 = one["requests_per_s"] / c1 if c1 > 0 else float("nan")
    e2 = two["requests_per_s"] / c2 if c2 > 0 else float("nan")
    others = max(one["cpu"]["other_jobs_cores"], two["cpu"]["other_jobs_cores"])
    steal = max(one["cpu"].get("steal_cores", 0.0), two["cpu"].get("steal_cores", 0.0))
    hub = two["cpu"]["hub_and_clients_cores"]
    return {"worker_cores": [round(c1, 3), round(c2, 3)],
            "requests_per_worker_core_s": [round(e1, 2), round(e2, 2)],
            "per_core_efficiency_2_over_1": round(e2 / e1, 3) if e1 > 0 else float("nan"),
            "hub_and_clients_cores_at_2": hub, "other_jobs_cores_max": others, "steal_cores_max": steal,
            "cores_left_for_2_workers": round((os.cpu_count() or 1) - hub - max(others, 0.0), 3),
            "limited_by_other_jobs": bool(others > 0.3)}


# ----------------------------------------------------------------------------- the system
def _launch(matchers: int, matcher_args: list[str], checkpoints: Path) -> Any:
    from aba.runtime.launcher import Launcher, default_specs
    from aba.runtime.transport import free_port

    extra = {"policy": ["--checkpoints", str(checkpoints)], "detector": ["--checkpoints", str(checkpoints)],
             "matcher": ["--checkpoints", str(checkpoints), *matcher_args]}
    launcher = Launcher(namespace=f"bench{uuid.uuid4().hex[:8]}", port=free_port(), specs=default_specs(matchers, extra))
    launcher.start()
    try:
        launcher.wait_ready(180)
    except BaseException:
        launcher.stop()
        raise
    return launcher


def _served(launcher: Any, service: str, key: str) -> tuple[float, float]:
    """(requests served, seconds spent serving them) on ``key`` by the first ``service`` instance,
    from its status reply (``aba.runtime.service.Service.status``); nan when it does not answer."""
    for st in launcher.statuses():
        if st.service == service:
            return st.stats.get(f"served:{key}", 0.0), st.stats.get(f"served_s:{key}", 0.0)
    return float("nan"), float("nan")


def _warm_pool(pool: Any, task: str, text: str, obs: dict[str, Any], backend: str, workers: int, top_m: int) -> None:
    """Every worker answers a few requests first (first cv request warms LUTs, first K-means imports)."""
    want = {w: 2 for w in pool.workers()}
    tries = 0
    while any(v > 0 for v in want.values()) and tries < 8 * workers:
        before = dict(pool.served)
        ths = [threading.Thread(target=pool.match, args=(_request(task, text, obs, backend, top_m, f"warm-{tries}-{j}"),))
               for j in range(workers)]
        for t in ths:
            t.start()
        for t in ths:
            t.join()
        for w, v in pool.served.items():
            if w in want:
                want[w] -= v - before.get(w, 0)
        tries += workers


def _machine() -> dict[str, Any]:
    model = ""
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    affinity = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None
    commit = ""
    with contextlib.suppress(OSError, subprocess.SubprocessError):
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                                timeout=10).stdout.strip()
    pools: dict[str, int] = {}
    with contextlib.suppress(Exception):  # thread pools as a matcher worker would see them (same imports)
        import cv2
        from threadpoolctl import threadpool_info

        import services.matcher.id_side  # noqa: F401

        pools = {f"{i['internal_api']}:{i.get('prefix', '')}": int(i["num_threads"]) for i in threadpool_info()}
        pools["opencv"] = int(cv2.getNumThreads())
    return {"cpu_count": os.cpu_count(), "cpu_affinity": affinity, "cpu_model": model, "python": platform.python_version(),
            "numpy": np.__version__, "platform": platform.platform(), "git_commit": commit,
            "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY", ""), "thread_pools": pools,
            # what every launched process runs Zenoh with (aba.runtime.transport)
            "zenoh": {"runtime": use_runtime_layout(), "shared_memory": TransportConfig().shared_memory}}


def _targets(rep: dict[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}

    def add(name: str, value: float, limit: float, op: str) -> None:
        ok = value <= limit if op == "<=" else value >= limit
        out[name] = {"value": value, "target": f"{op} {limit:g}", "pass": bool(np.isfinite(value) and ok)}

    for task, d in rep.get("detector", {}).items():
        if "inprocess" in d:
            add(f"detector/{task}/inprocess_p50_us", d["inprocess"]["latency_us"]["p50"], TARGETS["detector_p50_us"], "<=")
        if "service" in d:
            add(f"detector/{task}/service_p50_us", d["service"]["round_trip_us"]["p50"], TARGETS["detector_p50_us"], "<=")
    for task, d in rep.get("matcher", {}).items():
        for backend, b in d.get("inprocess", {}).items():
            add(f"matcher/{task}/{backend}/inprocess_p50_ms", b["latency_ms"]["p50"], TARGETS["matcher_p50_ms"], "<=")
        for backend, b in d.get("service", {}).items():
            add(f"matcher/{task}/{backend}/service_p50_ms", b["round_trip_ms"]["p50"], TARGETS["matcher_p50_ms"], "<=")
    for backend, p in rep.get("pool", {}).get("backends", {}).items():
        if "ratio" in p:
            add(f"pool/{backend}/ratio_2_over_1", p["ratio"], TARGETS["pool_ratio"], ">=")
    out["all_pass"] = all(v["pass"] for v in out.values())
    return out


def run_benchmark(tasks: Sequence[str] = TASKS, backends: Sequence[str] = BACKENDS,
                  checkpoints: str | Path = "checkpoints", detector_queries: int = 2000,
                  detector_service_queries: int = 300, noise: float = 0.5, queries: int = 100,
                  service_queries: int = 60, seeds: int = 10, stride: int = 4, max_per_seed: int | None = None,
                  pool_task: str = "object-in-cup", pool_backends: Sequence[str] = BACKENDS,
                  pool_requests: int = 600, pool_threads: int = 4, pool_workers: Sequence[int] = (1, 2),
                  pool_repeats: int = 8,
                  top_m: int = 5, services: bool = True, progress: bool = True, command_line: str = "",
                  quiet: dict[str, Any] | None = None) -> dict[str, Any]:
    """The ABA core benchmark (module docstring); returns the report."""
    from aba.domain.catalog import check_task, default_catalog
    from services.matcher.id_side import TaskSide
    from services.matcher.matching import MatcherConfig

    for t in [*tasks, pool_task]:
        check_task(t)
    bad = [b for b in [*backends, *pool_backends] if b not in BACKENDS]
    if bad:
        raise ValueError(f"unknown backend(s) {bad}; valid: {', '.join(BACKENDS)}")
    root = Path(checkpoints)
    t_start = time.perf_counter()
    rep: dict[str, Any] = {
        "benchmark": "aba bench aba", "command": command_line or shlex.join(["python", *sys.argv]),
        "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "machine": _machine(),
        "load_before": list(os.getloadavg()), "busy_before": busy_processes(),
        "others_before": activity(2.0),
        "settings": {"tasks": list(tasks), "backends": list(backends), "checkpoints": str(root),
                     "detector_queries": detector_queries, "detector_service_queries": detector_service_queries,
                     "detector_noise": noise, "matcher_queries": queries, "matcher_service_queries": service_queries,
                     "obs_seeds": seeds, "obs_stride": stride, "top_m": top_m, "pool_task": pool_task,
                     "pool_backends": list(pool_backends), "pool_requests": pool_requests,
                     "pool_threads": pool_threads, "pool_workers": list(pool_workers),
                     "pool_repeats": pool_repeats, "services": services},
    }
    if quiet is not None:
        rep["wait_for_quiet"] = quiet
    cat = default_catalog()
    all_tasks = list(dict.fromkeys([*tasks, *([pool_task] if services and pool_workers else [])]))
    with Phases(progress) as ph:
        # -- OOD observations from the simulator
        obs: dict[str, list[dict[str, Any]]] = {}
        rep["queries"] = {}
        for task in all_tasks:
            cond, text = OOD_QUERY[task]
            ph.log(f"simulating {task}/{cond} ({seeds} seeds) for OOD queries")
            obs[task] = distinct_by_proprio(ood_observations(task, cond, seeds, stride, max_per_seed, cat))
            rep["queries"][task] = {"condition": cond, "correspondence": text, "observations": len(obs[task]),
                                    # queries cycle through the observations: with more distinct ones per
                                    # matcher than its mode cache holds, no query hits the cache (module doc)
                                    "mode_cache": MatcherConfig().mode_cache,
                                    "cache_hits_possible": len(obs[task]) // max(1, max(pool_workers or (1,)))
                                    <= MatcherConfig().mode_cache,
                                    "seeds": sorted({o["seed"] for o in obs[task]}),
                                    "steps": sorted({o["step"] for o in obs[task]})}
        # -- in-process
        rep["detector"] = {t: {} for t in tasks}
        rep["matcher"] = {t: {} for t in tasks}
        for task in tasks:
            adv = ph.phase(f"detector {task} in-process", detector_queries)
            rep["detector"][task]["inprocess"] = bench_detector_inprocess(root / task, detector_queries, noise,
                                                                          advance=adv)
        for task in tasks:
            cond, text = OOD_QUERY[task]
            side = TaskSide(task, root / task, Path("data"), cat.labels(), MatcherConfig(lambda_q=None), cat)
            rep["matcher"][task]["id_rows"] = len(side.bank)
            rep["matcher"][task]["inprocess"] = {}
            for backend in backends:
                adv = ph.phase(f"matcher {task} {backend} in-process", queries)
                rep["matcher"][task]["inprocess"][backend] = bench_matcher_inprocess(
                    side, task, text, obs[task], backend, queries, top_m, advance=adv)
            del side
        # -- through the services
        if services:
            from aba.runtime.clients import MatcherPool
            from aba_proto import Keys

            n_max = max([1, *pool_workers])
            need = list(dict.fromkeys([*tasks, *([pool_task] if pool_workers else [])]))
            margs = ["--lambda-q", "1000", *[a for t in need for a in ("--preload", t)]]
            rep["pool"] = {"task": pool_task, "backends": {b: {} for b in pool_backends}, "matcher_args": margs,
                           "repeats": pool_repeats}
            ph.log(f"launching the system with {n_max} matcher worker(s) ({' '.join(margs)})")
            launcher = _launch(n_max, margs, root)
            session = launcher.session  # as `aba rollout` queries: through the hub's own session
            pools: list[Any] = []
            try:
                every = MatcherPool(session, Keys(launcher.namespace), timeout=60)
                pools.append(every)
                ids = every.wait_for(n_max, timeout=60)
                # one pool per worker count, over the first n workers of the same running system
                sub = {n: MatcherPool(session, Keys(launcher.namespace), timeout=60, only=ids[:n])
                       for n in sorted({1, *pool_workers})}
                pools += list(sub.values())
                for n, p in sub.items():
                    p.wait_for(n, timeout=60)
                procs = {name: p.pid for name, p in launcher.procs.items()}
                rep["services_launched"] = sorted(procs)
                for task in tasks:
                    adv = ph.phase(f"detector {task} over Zenoh", detector_service_queries)
                    before = _served(launcher, "detector", "score")
                    rep["detector"][task]["service"] = bench_detector_service(
                        session, launcher.keys, task, root / task, detector_service_queries, noise, advance=adv)
                    after = _served(launcher, "detector", "score")
                    # the detector's own time per query (payload in → reply sent; its status), the
                    # rest of the round trip is transport and the client
                    n_served = after[0] - before[0]
                    rep["detector"][task]["service"]["service_time_us_mean"] = (
                        round((after[1] - before[1]) / n_served * 1e6, 1) if n_served > 0 else float("nan"))
                for task in tasks:
                    cond, text = OOD_QUERY[task]
                    rep["matcher"][task]["service"] = {}
                    for backend in backends:
                        adv = ph.phase(f"matcher {task} {backend} over Zenoh", service_queries)
                        rep["matcher"][task]["service"][backend] = bench_matcher_service(
                            sub[1], task, text, obs[task], backend, service_queries, top_m, advance=adv)
                _c, text = OOD_QUERY[pool_task]
                runs: dict[str, dict[int, list[dict[str, Any]]]] = {b: {n: [] for n in pool_workers}
                                                                    for b in pool_backends}
                rep["pool"]["round_order"] = [list(pool_workers if r % 2 == 0 else pool_workers[::-1])
                                              for r in range(pool_repeats)]
                for backend in pool_backends:
                    for n in pool_workers:
                        _warm_pool(sub[n], pool_task, text, obs[pool_task][0], backend, n, top_m)
                    adv = ph.phase(f"pool {pool_task} {backend} × {list(pool_workers)} worker(s), "
                                   f"{pool_repeats} rounds", pool_requests * len(pool_workers) * pool_repeats)
                    for r in range(pool_repeats):  # interleaved on the same system: 1, 2 | 2, 1 | 1, 2 | ...
                        for n in rep["pool"]["round_order"][r]:
                            runs[backend][n].append(pool_throughput(
                                sub[n], pool_task, text, obs[pool_task], backend, pool_requests, pool_threads,
                                procs, top_m, tag=f"{n}{backend}{r}", advance=adv))
            finally:
                for p in pools:
                    p.close()
                launcher.stop()
            for backend, by_n in runs.items():
                b = rep["pool"]["backends"][backend]
                for n, rs in by_n.items():
                    # the round with the median throughput stands for n; every round is kept
                    b[str(n)] = dict(sorted(rs, key=lambda x: x["requests_per_s"])[len(rs) // 2],
                                     rounds_requests_per_s=[x["requests_per_s"] for x in rs],
                                     rounds_steal_cores=[x["cpu"]["steal_cores"] for x in rs],
                                     # a round far below the others: one request waited out the pool's
                                     # timeout and was retried (retries, latency max) or the machine stalled
                                     rounds_retries=[x["retries"] for x in rs],
                                     rounds_latency_max_ms=[x["latency_ms"].get("max", float("nan")) for x in rs],
                                     # where each round's CPU went: the workers, this process (hub +
                                     # clients), other jobs; and the requests per worker-core second
                                     rounds_worker_cores=[round(_worker_cores(x), 3) for x in rs],
                                     rounds_hub_and_clients_cores=[x["cpu"]["hub_and_clients_cores"] for x in rs],
                                     rounds_other_jobs_cores=[x["cpu"]["other_jobs_cores"] for x in rs],
                                     rounds_requests_per_worker_core_s=[
                                         round(x["requests_per_s"] / _worker_cores(x), 2) if _worker_cores(x) > 0
                                         else float("nan") for x in rs])
                if 1 in by_n and 2 in by_n:
                    ratios = [two["requests_per_s"] / one["requests_per_s"]
                              for one, two in zip(by_n[1], by_n[2], strict=True) if one["requests_per_s"] > 0]
                    if ratios:
                        b["ratio"] = round(float(np.median(ratios)), 3)  # median over the rounds
                        b["rounds_ratio"] = [round(x, 3) for x in ratios]
                        b["diagnosis"] = pool_diagnosis(b["1"], b["2"])
    rep["load_after"] = list(os.getloadavg())
    rep["busy_after"] = busy_processes()
    rep["others_after"] = activity(2.0)
    rep["duration_s"] = round(time.perf_counter() - t_start, 1)
    rep["targets"] = _targets(rep)
    return rep


# ----------------------------------------------------------------------------- the command
def command(
    task: list[str] | None = typer.Option(None, "--task", help="task to benchmark (repeatable; default both)"),
    backend: list[str] | None = typer.Option(None, "--backend", help="matcher backend sim | cv (repeatable; default both)"),
    checkpoints: Path = typer.Option(Path("checkpoints"), help="shipped checkpoints, one folder per task"),
    detector_queries: int = typer.Option(2000, min=1, help="in-process detector calls timed per task"),
    detector_service_queries: int = typer.Option(300, min=1, help="detector round trips over Zenoh per task"),
    queries: int = typer.Option(100, min=1, help="in-process matcher queries per task and backend"),
    service_queries: int = typer.Option(60, min=1, help="matcher round trips over Zenoh per task and backend"),
    seeds: int = typer.Option(10, min=1, help="OOD episodes simulated per task for the query observations"),
    stride: int = typer.Option(4, min=1, help="one query observation every this many control steps"),
    pool_task: str = typer.Option("object-in-cup", help="task of the pool throughput query"),
    pool_backend: list[str] | None = typer.Option(None, "--pool-backend", help="pool query backend (repeatable; default both)"),
    pool_requests: int = typer.Option(600, min=1, help="requests per pool measurement"),
    pool_repeats: int = typer.Option(8, min=1, help="rounds of (1 worker, 2 workers) measurements, interleaved, "
                                                  "the order alternating"),
    pool_threads: int = typer.Option(4, min=1, max=64, help="client threads driving the pool"),
    no_services: bool = typer.Option(False, "--no-services", help="in-process only (no Zenoh, no pool)"),
    wait_quiet: float = typer.Option(0.0, min=0.0, help=f"minutes to wait (polling every 60 s) while `{BUSY_PATTERN}` jobs run"),
    out: Path | None = typer.Option(None, "--out", help="also write the JSON report here"),
    quiet: bool = typer.Option(False, "--quiet", help="no progress bar on stderr"),
) -> None:
    """Detector, matcher and matcher-pool latency / throughput of the ABA core on this machine (JSON)."""
    from aba.domain.catalog import CatalogError

    for b in [*(backend or []), *(pool_backend or [])]:
        if b not in BACKENDS:
            raise typer.BadParameter(f"unknown backend {b!r}; choose from {', '.join(BACKENDS)}")
    for t in [*(task or []), pool_task]:
        if t not in TASKS:
            raise typer.BadParameter(f"unknown task {t!r}; choose from {', '.join(TASKS)}")
    for t in task or TASKS:
        if not (checkpoints / t / "embedding_bank.npz").is_file():
            raise typer.BadParameter(f"{checkpoints / t}: no embedding_bank.npz", param_hint="--checkpoints")
    err = (lambda s: None) if quiet else (lambda s: typer.echo(s, err=True))
    waited = wait_until_quiet(wait_quiet * 60, log=err) if wait_quiet > 0 else None
    try:
        rep = run_benchmark(tuple(task or TASKS), tuple(backend or BACKENDS), checkpoints,
                            detector_queries=detector_queries, detector_service_queries=detector_service_queries,
                            queries=queries, service_queries=service_queries, seeds=seeds, stride=stride,
                            pool_task=pool_task, pool_backends=tuple(pool_backend or BACKENDS),
                            pool_requests=pool_requests, pool_threads=pool_threads, pool_repeats=pool_repeats,
                            services=not no_services,
                            progress=not quiet, command_line=shlex.join(["aba", *sys.argv[1:]]), quiet=waited)
    except CatalogError as exc:
        raise typer.BadParameter(str(exc)) from None
    text = json.dumps(rep, indent=2)
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(text + "\n")
    typer.echo(text)
