"""The detector and the matcher called directly in this process, with the shipped checkpoints.

* Detector: ``OODDetector.score`` on one embedding per call (``queries.detector_inputs``),
  latency and process CPU in µs; also with BLAS limited to one thread for comparison.
* Matcher: one OOD query at the **full candidate count** (λ_q off: one candidate per ID
  trajectory), latency and CPU in ms and the median / p99 of each step (``MatchResult.timings_ms``).
  The candidates' plans come from the plan bank through ``TaskSide.plans_of``, passed exactly as
  the matcher worker passes them, so K-means runs per query as it does in the service.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from aba_lab.bench.aba.common import Advance, no_progress, stats, step_stats
from aba_lab.bench.aba.queries import detector_inputs


def bench_detector_inprocess(ckpt_dir: Path, queries: int, noise: float, warmup: int = 20,
                             advance: Advance = no_progress) -> dict[str, Any]:
    """``queries`` timed detector calls (after ``warmup``) on the checkpoint in ``ckpt_dir``."""
    from threadpoolctl import threadpool_limits

    from services.detector.scoring import load_detector

    det, bank = load_detector(ckpt_dir)
    zs = detector_inputs(bank.z, queries + warmup, noise)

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
            "latency_us": stats(lat, 1), "cpu_us_p50": round(float(np.median(cpu)), 1),
            "blas_1_thread": {"latency_us": stats(lat1, 1), "cpu_us_p50": round(float(np.median(cpu1)), 1)}}


def bench_matcher_inprocess(side: Any, task: str, text: str, observations: list[dict[str, Any]], backend: str,
                            queries: int, top_m: int = 5, warmup: int = 2,
                            advance: Advance = no_progress) -> dict[str, Any]:
    """``queries`` timed matches (after ``warmup``) of ``side`` (a ``TaskSide``), cycling through
    ``observations``."""
    matcher = side.matcher(backend)
    lat, cpu, n_cand, entropies = [], [], [], []
    parts: dict[str, list[float]] = {}
    for i in range(warmup + queries):
        obs = observations[i % len(observations)]
        seg = obs["segmentation"] if backend == "sim" else None
        t, c = time.perf_counter(), time.process_time()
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
            "latency_ms": stats(lat), "cpu_ms_p50": round(float(np.median(cpu)), 3),
            # process CPU / wall over the queries: above 1 would mean the matching uses more than one thread
            "cpu_per_wall": round(float(np.sum(cpu) / max(np.sum(lat), 1e-9)), 3),
            "entropy_mean": round(float(np.nanmean(entropies)), 3), "steps_ms": step_stats(parts)}
