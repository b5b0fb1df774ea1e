"""Load: several controllers planning chunks on one system at once.

One system has one sim, which runs one episode at a time, so the load controllers do not step
it: :func:`record_observations` first runs one real episode and keeps the observations each of
its chunks started from; then each of ``controllers`` threads (a Zenoh session each, as separate
robots would have) plans chunks from those observations in a loop for ``seconds`` — the real
per-chunk path of :func:`aba.loop.rollout.open_chunks`: encode, OOD verdict, and on OOD chunks the
match (expert asked once per controller, the description kept) and ``act_from_embeddings`` —
with the same retry policy as an episode, so a ``busy`` reply is retried, not dropped.
Per level: chunks planned, chunk latency p50/p99 (ms), per-controller chunk rate, retries by key
and errors.
"""

from __future__ import annotations

import threading
import time
from collections import Counter, deque
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field

import numpy as np

from aba.loop.episode import AbaConfig
from aba.loop.rollout import open_chunks, run_episode
from aba_domain import methods
from aba_proto import Keys, Observation
from aba_runtime.clients import ServiceError
from aba_runtime.pool import MatcherPool
from aba_runtime.retry import Retrier, RetryPolicy
from aba_runtime.transport import client_config, open_session


@dataclass
class LoadLevel:
    controllers: int
    seconds: float
    chunks: int = 0
    ood_chunks: int = 0
    errors: int = 0
    latency_ms_p50: float = float("nan")
    latency_ms_p99: float = float("nan")
    latency_ms_max: float = float("nan")
    chunks_per_s_per_controller: float = 0.0
    retries: dict[str, int] = field(default_factory=dict)
    error_reasons: list[str] = field(default_factory=list)


def record_observations(endpoint: str, keys: Keys, task: str, condition: str, method: str, seed: int,
                        retry: RetryPolicy, horizon: int = 2, timeout: float = 120.0) -> list[list[Observation]]:
    """Run one episode; the observation history (``horizon`` observations, oldest first) each of
    its chunks was planned from."""
    seen: list[Observation] = []
    session = open_session(client_config(endpoint))
    try:
        run_episode(session, keys, task, condition, seed, method, timeout=timeout, retry=retry,
                    on_obs=seen.append)
    finally:
        session.close()
    starts: list[list[Observation]] = []
    hist: deque[Observation] = deque(maxlen=horizon)
    for i, obs in enumerate(seen):
        hist.append(obs)
        if i == 0 or i % 4 == 0:  # chunks start every 4 (on ẑ) or 8 steps: every 4th is a plausible start
            starts.append(list(hist) if len(hist) == horizon else [obs] * horizon)
    return starts


def _controller(endpoint: str, keys: Keys, task: str, method: str, histories: Sequence[list[Observation]],
                seconds: float, retry: RetryPolicy, out: dict, start: threading.Barrier, timeout: float) -> None:
    session = open_session(client_config(endpoint))
    pool = MatcherPool(session, keys, timeout=timeout, retry=retry)
    retrier = Retrier(retry)
    lat: list[float] = []
    ood = errors = 0
    reasons: list[str] = []
    loop = None
    try:
        pool.wait_for(1, timeout=60)
        loop = open_chunks(session, keys, task, "load", 0, methods.get(method), AbaConfig(), pool, timeout, retrier)
        start.wait(timeout=180)  # the clock starts once every controller is connected and ready
        until = time.monotonic() + seconds
        i = 0
        while time.monotonic() < until:
            hist = histories[i % len(histories)]
            i += 1
            t = time.perf_counter()
            try:
                _, info = loop.plan(hist[-1], deque(hist), noise_seed=i)
            except ServiceError as exc:
                errors += 1
                if len(reasons) < 5:
                    reasons.append(str(exc)[:200])
                continue
            lat.append((time.perf_counter() - t) * 1e3)
            ood += int(info.ood)
        if loop.inter is not None:
            loop.inter.finish()
        loop.sim.close()
    finally:
        pool.close()
        session.close()
        matcher = loop.rec.matcher_retries if loop is not None else 0
        out.update(lat=lat, ood=ood, errors=errors, reasons=reasons,
                   retries={**retrier.snapshot(), **({"matcher/match": matcher} if matcher else {})})


def run_load(endpoint: str, keys: Keys, task: str, method: str, histories: Sequence[list[Observation]],
             levels: Sequence[int], seconds: float, retry: RetryPolicy, timeout: float = 120.0) -> list[LoadLevel]:
    """For each number of controllers in ``levels``: that many controllers plan chunks at once for
    ``seconds`` (see the module docstring)."""
    results = []
    for k in levels:
        outs: list[dict] = [{} for _ in range(k)]
        barrier = threading.Barrier(k + 1)
        threads = []
        for j in range(k):
            threads.append(threading.Thread(target=_controller, daemon=True, name=f"load-{k}-{j}", args=(
                endpoint, keys, task, method, histories[j % len(histories):] + histories[:j % len(histories)],
                seconds, retry, outs[j], barrier, timeout)))
        for t in threads:
            t.start()
        barrier.wait(timeout=180)
        t0 = time.monotonic()
        results.append(_level(k, seconds, threads, outs, t0 + seconds + timeout + 30))
    return results


def _level(k: int, seconds: float, threads: list[threading.Thread], outs: list[dict], join_by: float) -> LoadLevel:
    for t in threads:
        t.join(max(0.0, join_by - time.monotonic()))
    lat = np.array([x for o in outs for x in o.get("lat", [])], float)
    level = LoadLevel(k, seconds, chunks=int(lat.size), ood_chunks=sum(o.get("ood", 0) for o in outs),
                      errors=sum(o.get("errors", 0) for o in outs) + sum(1 for t in threads if t.is_alive()))
    if lat.size:
        level.latency_ms_p50 = round(float(np.percentile(lat, 50)), 1)
        level.latency_ms_p99 = round(float(np.percentile(lat, 99)), 1)
        level.latency_ms_max = round(float(lat.max()), 1)
    level.chunks_per_s_per_controller = round(lat.size / seconds / k, 2)
    retries: Counter[str] = Counter()
    for o in outs:
        retries.update(o.get("retries", {}))
        level.error_reasons += o.get("reasons", [])
    level.retries = dict(retries)
    return level


def level_json(levels: Sequence[LoadLevel]) -> list[dict]:
    return [asdict(x) for x in levels]
