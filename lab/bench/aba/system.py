"""The ABA core through the launched services over Zenoh on loopback, queried through the hub's
own session (as ``aba rollout``'s controller does).

* Detector: round trips of ``aba_runtime.clients.DetectorClient`` (µs), and the service's own time
  per query from its status (``service_time_us_mean``; the rest is transport and the client).
* Matcher: round trips of a ``MatchRequest`` through one worker (``MatcherPool`` over the first
  worker, ms); the worker's own ``timings_ms`` come back in the reply, the rest of the round trip
  is segmentation labels, ẑ, codec and transport.
* Matcher pool: ``pool`` (throughput rounds with 1 and 2 workers of the same system).
"""

from __future__ import annotations

import time
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from aba_lab.bench.aba.common import OOD_QUERY, Advance, Phases, Settings, no_progress, stats, step_stats
from aba_lab.bench.aba.pool import pool_rounds, round_order, summarise_rounds
from aba_lab.bench.aba.queries import detector_inputs, match_request


def launch(matchers: int, matcher_args: list[str], checkpoints: Path) -> Any:
    """Every service on loopback with ``matchers`` matcher workers, ready (or stopped and raising)."""
    from aba_runtime.launcher import Launcher
    from aba_runtime.supervision import default_specs
    from aba_runtime.transport import free_port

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


def served(launcher: Any, service: str, key: str) -> tuple[float, float]:
    """(requests served, seconds spent serving them) on ``key`` by the first ``service`` instance,
    from its status reply (``aba_runtime.service.Service.status``); nan when it does not answer."""
    for st in launcher.statuses():
        if st.service == service:
            return st.stats.get(f"served:{key}", 0.0), st.stats.get(f"served_s:{key}", 0.0)
    return float("nan"), float("nan")


def bench_detector_service(session: Any, keys: Any, task: str, ckpt_dir: Path, queries: int, noise: float,
                           warmup: int = 10, advance: Advance = no_progress,
                           after_warmup: Callable[[], Any] | None = None) -> dict[str, Any]:
    """``queries`` timed detector round trips (after ``warmup``), round trip in µs; ``after_warmup()``
    (when given) runs once between the warm-up and the timed queries (to read the service's counters
    over exactly the timed ones)."""
    from aba_domain.embedding_bank import load_bank
    from aba_runtime.clients import DetectorClient

    bank = load_bank(ckpt_dir / "embedding_bank.npz")
    zs = detector_inputs(bank.z, queries + warmup, noise, seed=1)
    client = DetectorClient(session, keys, task)
    lat, flagged = [], 0
    for i, z in enumerate(zs):
        if i == warmup and after_warmup is not None:
            after_warmup()
        t = time.perf_counter_ns()
        v = client.score("bench", i, z)
        dt = (time.perf_counter_ns() - t) / 1e3
        if i >= warmup:
            lat.append(dt)
            flagged += v.is_ood
            advance(1)
    return {"ood_fraction": round(flagged / max(1, len(lat)), 3), "round_trip_us": stats(lat, 1)}


def bench_matcher_service(pool: Any, task: str, text: str, observations: list[dict[str, Any]], backend: str,
                          queries: int, top_m: int = 5, warmup: int = 2,
                          advance: Advance = no_progress) -> dict[str, Any]:
    """``queries`` timed matches through ``pool`` (after ``warmup``), cycling through ``observations``;
    round trip, the worker's match and the rest, in ms."""
    lat, worker_total, outside, n_cand = [], [], [], []
    parts: dict[str, list[float]] = {}
    for i in range(warmup + queries):
        obs = observations[i % len(observations)]
        req = match_request(task, text, obs, backend, top_m, f"svc-{backend}-{i}")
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
    return {"candidates": int(np.median(n_cand)), "round_trip_ms": stats(lat), "worker_match_ms": stats(worker_total),
            "outside_match_ms": stats(outside),  # the worker's labels + ẑ, codec, Zenoh (round trip − match)
            "worker_steps_ms": step_stats(parts)}


def detector_over_zenoh(rep: dict[str, Any], s: Settings, launcher: Any, ph: Phases) -> None:
    """``rep["detector"][task]["service"]`` for every task."""
    for task in s.tasks:
        adv = ph.phase(f"detector {task} over Zenoh", s.detector_service_queries)
        before: list[tuple[float, float]] = []  # the counters once warmed up: the mean is over the timed queries
        res = bench_detector_service(launcher.session, launcher.keys, task, s.checkpoints / task,
                                     s.detector_service_queries, s.noise, advance=adv,
                                     after_warmup=lambda acc=before: acc.append(served(launcher, "detector", "score")))
        after = served(launcher, "detector", "score")
        n_served = after[0] - before[0][0] if before else 0.0  # no hook run: no timed query
        res["service_time_us_mean"] = (round((after[1] - before[0][1]) / n_served * 1e6, 1) if n_served > 0
                                       else float("nan"))
        rep["detector"][task]["service"] = res


def matcher_over_zenoh(rep: dict[str, Any], s: Settings, pool: Any, obs: dict[str, list[dict[str, Any]]],
                       ph: Phases) -> None:
    """``rep["matcher"][task]["service"][backend]`` for every task and backend, through ``pool``."""
    for task in s.tasks:
        text = OOD_QUERY[task][1]
        rep["matcher"][task]["service"] = {}
        for backend in s.backends:
            adv = ph.phase(f"matcher {task} {backend} over Zenoh", s.service_queries)
            rep["matcher"][task]["service"][backend] = bench_matcher_service(
                pool, task, text, obs[task], backend, s.service_queries, s.top_m, advance=adv)


def _pools(launcher: Any, n_max: int, counts: tuple[int, ...], opened: list[Any]) -> dict[int, Any]:
    """A ``MatcherPool`` per worker count over the first n workers of the running system, each
    ready (all pools opened are appended to ``opened`` to be closed)."""
    from aba_proto import Keys
    from aba_runtime.pool import MatcherPool

    every = MatcherPool(launcher.session, Keys(launcher.namespace), timeout=60)
    opened.append(every)
    ids = every.wait_for(n_max, timeout=60)
    sub = {}
    for n in sorted({1, *counts}):
        sub[n] = MatcherPool(launcher.session, Keys(launcher.namespace), timeout=60, only=ids[:n])
        opened.append(sub[n])
    for n, p in sub.items():
        p.wait_for(n, timeout=60)
    return sub


def run_through_services(rep: dict[str, Any], s: Settings, obs: dict[str, list[dict[str, Any]]],
                         ph: Phases) -> None:
    """Launch the system once and fill the service parts of ``rep``: ``pool``, ``services_launched``,
    ``detector.<task>.service``, ``matcher.<task>.service``; the system is stopped afterwards."""
    n_max = max([1, *s.pool_workers])
    need = list(dict.fromkeys([*s.tasks, *([s.pool_task] if s.pool_workers else [])]))
    margs = ["--lambda-q", "1000", *[a for t in need for a in ("--preload", t)]]
    order = round_order(s.pool_workers, s.pool_repeats)
    rep["pool"] = {"task": s.pool_task, "backends": {b: {} for b in s.pool_backends}, "matcher_args": margs,
                   "repeats": s.pool_repeats, "round_order": order}
    ph.log(f"launching the system with {n_max} matcher worker(s) ({' '.join(margs)})")
    launcher = launch(n_max, margs, s.checkpoints)
    opened: list[Any] = []
    try:
        pools = _pools(launcher, n_max, s.pool_workers, opened)
        procs = {name: p.pid for name, p in launcher.procs.items()}
        rep["services_launched"] = sorted(procs)
        detector_over_zenoh(rep, s, launcher, ph)
        matcher_over_zenoh(rep, s, pools[1], obs, ph)
        runs = pool_rounds(s, pools, obs.get(s.pool_task, []), procs, order, ph)
    finally:
        for p in opened:
            p.close()
        launcher.stop()
    for backend, by_n in runs.items():
        rep["pool"]["backends"][backend].update(summarise_rounds(by_n))

