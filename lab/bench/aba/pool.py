"""Matcher-pool throughput: requests/s with 1 and with 2 workers of **one** running system.

The system runs 2 matcher workers launched with ``--lambda-q 1000`` (a worker keeps every
trajectory's nearest row: the full candidate count); the 1-worker pool is ``MatcherPool(only=[first
worker])`` and the other worker idles. ``pool_threads`` client threads drive one thread-safe
``MatcherPool`` through the hub's own session, as ``aba rollout``'s controller does,
``pool_requests`` requests per measurement. The measurements are interleaved in rounds whose order
alternates — (1, 2), (2, 1), (1, 2), … for ``pool_repeats`` rounds — so a steady drift of the
machine's speed favours neither side, and the ratio is the median of the per-round ratios; the
round with the median throughput stands for each worker count, with every round's figures kept.
Each measurement records the CPU of every process and worker thread (``machine.CpuWindow``).
"""

from __future__ import annotations

import itertools
import threading
import time
from typing import Any

import numpy as np

from aba_lab.bench.aba.common import OOD_QUERY, Advance, Phases, Settings, no_progress, stats
from aba_lab.bench.aba.machine import CpuWindow, cpu_count
from aba_lab.bench.aba.queries import match_request


def pool_throughput(pool: Any, task: str, text: str, observations: list[dict[str, Any]], backend: str,
                    requests: int, threads: int, procs: dict[str, int], top_m: int = 5, tag: str = "",
                    advance: Advance = no_progress) -> dict[str, Any]:
    """One measurement: ``requests`` matches through ``pool`` by ``threads`` client threads
    (requests/s, latency in ms, requests served per worker, retries, CPU of ``procs``)."""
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
            req = match_request(task, text, observations[i % len(observations)], backend, top_m, f"pool{tag}-{i}")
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
            "requests_per_s": round(len(lat) / win.wall, 3), "latency_ms": stats(lat),
            "served_per_worker": served, "retries": pool.retries - retries0, "cpu": win.report()}


def warm_pool(pool: Any, task: str, text: str, obs: dict[str, Any], backend: str, workers: int, top_m: int) -> None:
    """Every worker answers a few requests first (the first cv request builds lookup tables, the
    first K-means call finishes its imports)."""
    want = {w: 2 for w in pool.workers()}
    tries = 0
    while any(v > 0 for v in want.values()) and tries < 8 * workers:
        before = dict(pool.served)
        ths = [threading.Thread(target=pool.match,
                                args=(match_request(task, text, obs, backend, top_m, f"warm-{tries}-{j}"),))
               for j in range(workers)]
        for t in ths:
            t.start()
        for t in ths:
            t.join()
        for w, v in pool.served.items():
            if w in want:
                want[w] -= v - before.get(w, 0)
        tries += workers


def round_order(workers: tuple[int, ...], repeats: int) -> list[list[int]]:
    """The worker counts of each round, the order alternating: (1, 2), (2, 1), (1, 2), …"""
    return [list(workers if r % 2 == 0 else workers[::-1]) for r in range(repeats)]


def pool_rounds(s: Settings, pools: dict[int, Any], observations: list[dict[str, Any]], procs: dict[str, int],
                order: list[list[int]], ph: Phases) -> dict[str, dict[int, list[dict[str, Any]]]]:
    """Every backend's measurements: backend → worker count → one ``pool_throughput`` per round."""
    text = OOD_QUERY[s.pool_task][1]
    runs: dict[str, dict[int, list[dict[str, Any]]]] = {b: {n: [] for n in s.pool_workers} for b in s.pool_backends}
    for backend in s.pool_backends:
        for n in s.pool_workers:
            warm_pool(pools[n], s.pool_task, text, observations[0], backend, n, s.top_m)
        adv = ph.phase(f"pool {s.pool_task} {backend} × {list(s.pool_workers)} worker(s), {s.pool_repeats} rounds",
                       s.pool_requests * len(s.pool_workers) * s.pool_repeats)
        for r, counts in enumerate(order):
            for n in counts:
                runs[backend][n].append(pool_throughput(
                    pools[n], s.pool_task, text, observations, backend, s.pool_requests, s.pool_threads, procs,
                    s.top_m, tag=f"{n}{backend}{r}", advance=adv))
    return runs


def worker_cores(r: dict[str, Any]) -> float:
    """Cores used by the matcher workers during one pool measurement."""
    return float(sum(v for k, v in r["cpu"]["processes_cores"].items() if k.startswith("matcher")))


def _rounds(rs: list[dict[str, Any]]) -> dict[str, Any]:
    """The measurement with the median throughput among ``rs``, with every round's figures added."""
    return dict(sorted(rs, key=lambda x: x["requests_per_s"])[len(rs) // 2],
                rounds_requests_per_s=[x["requests_per_s"] for x in rs],
                rounds_steal_cores=[x["cpu"]["steal_cores"] for x in rs],
                # a round far below the others: one request waited out the pool's timeout and was
                # retried (retries, latency max) or the machine stalled
                rounds_retries=[x["retries"] for x in rs],
                rounds_latency_max_ms=[x["latency_ms"].get("max", float("nan")) for x in rs],
                # where each round's CPU went: the workers, this process (hub + clients), other
                # jobs; and the requests per worker-core second
                rounds_worker_cores=[round(worker_cores(x), 3) for x in rs],
                rounds_hub_and_clients_cores=[x["cpu"]["hub_and_clients_cores"] for x in rs],
                rounds_other_jobs_cores=[x["cpu"]["other_jobs_cores"] for x in rs],
                rounds_requests_per_worker_core_s=[
                    round(x["requests_per_s"] / worker_cores(x), 2) if worker_cores(x) > 0 else float("nan")
                    for x in rs])


def summarise_rounds(by_n: dict[int, list[dict[str, Any]]]) -> dict[str, Any]:
    """One backend's section of the report: per worker count (``"1"``, ``"2"``) its median round,
    and with both counts the ratio of 2 over 1 workers (median over the rounds), every round's
    ratio and the ``pool_diagnosis``."""
    out: dict[str, Any] = {str(n): _rounds(rs) for n, rs in by_n.items()}
    if 1 in by_n and 2 in by_n:
        ratios = [two["requests_per_s"] / one["requests_per_s"]
                  for one, two in zip(by_n[1], by_n[2], strict=True) if one["requests_per_s"] > 0]
        if ratios:
            out["ratio"] = round(float(np.median(ratios)), 3)
            out["rounds_ratio"] = [round(x, 3) for x in ratios]
            out["diagnosis"] = pool_diagnosis(out["1"], out["2"])
    return out


def pool_diagnosis(one: dict[str, Any], two: dict[str, Any]) -> dict[str, Any]:
    """Where the 2-worker throughput went: cores granted to the workers, requests per worker-core
    second (the pool's efficiency, independent of how much CPU the machine could give), and the
    cores taken by the hub + clients, by other jobs and by the hypervisor (steal)."""
    c1, c2 = worker_cores(one), worker_cores(two)
    e1 = one["requests_per_s"] / c1 if c1 > 0 else float("nan")
    e2 = two["requests_per_s"] / c2 if c2 > 0 else float("nan")
    others = max(one["cpu"]["other_jobs_cores"], two["cpu"]["other_jobs_cores"])
    steal = max(one["cpu"].get("steal_cores", 0.0), two["cpu"].get("steal_cores", 0.0))
    hub = two["cpu"]["hub_and_clients_cores"]
    return {"worker_cores": [round(c1, 3), round(c2, 3)],
            "requests_per_worker_core_s": [round(e1, 2), round(e2, 2)],
            "per_core_efficiency_2_over_1": round(e2 / e1, 3) if e1 > 0 else float("nan"),
            "hub_and_clients_cores_at_2": hub, "other_jobs_cores_max": others, "steal_cores_max": steal,
            "cores_left_for_2_workers": round(cpu_count() - hub - max(others, 0.0), 3),
            "limited_by_other_jobs": bool(others > 0.3)}
