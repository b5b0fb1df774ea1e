"""``run_benchmark``: the whole ``aba bench aba`` run and its JSON-able report.

With the shipped checkpoints only (``checkpoints/<task>/``: embedding bank, plan bank, mask
indexes, OOD calibration; no dataset) it measures, per task:

1. the detector, in-process and through the detector service — target p50 ≤ 1 ms (1000 µs);
2. the matcher at the full candidate count, backends ``sim`` and ``cv``, in-process and through
   one worker — target p50 ≤ 50 ms;
3. the matcher pool's requests/s with 2 workers over 1 worker — target ratio ≥ 1.8.

The report also says where it ran (``machine``), the load and the other jobs before and after,
and a ``targets`` section with pass / fail per target.
"""

from __future__ import annotations

import shlex
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from aba_lab.bench.aba.common import BACKENDS, OOD_QUERY, TARGETS, TASKS, Phases, Settings
from aba_lab.bench.aba.inprocess import bench_detector_inprocess, bench_matcher_inprocess
from aba_lab.bench.aba.machine import activity, busy_processes, loadavg, machine_info
from aba_lab.bench.aba.queries import distinct_by_proprio, ood_observations
from aba_lab.bench.aba.system import run_through_services


def run_benchmark(tasks: Sequence[str] = TASKS, backends: Sequence[str] = BACKENDS,
                  checkpoints: str | Path = "checkpoints", detector_queries: int = 2000,
                  detector_service_queries: int = 300, noise: float = 0.5, queries: int = 100,
                  service_queries: int = 60, seeds: int = 10, stride: int = 4, max_per_seed: int | None = None,
                  pool_task: str = "object-in-cup", pool_backends: Sequence[str] = BACKENDS,
                  pool_requests: int = 600, pool_threads: int = 4, pool_workers: Sequence[int] = (1, 2),
                  pool_repeats: int = 8, top_m: int = 5, services: bool = True, progress: bool = True,
                  command_line: str = "", quiet: dict[str, Any] | None = None) -> dict[str, Any]:
    """The ABA core benchmark (``Settings`` explains the counts; ``services=False``: in-process
    only); ``quiet`` is what ``wait_until_quiet`` saw, kept in the report. Progress goes to stderr
    when ``progress``. Returns the report."""
    from aba_domain.catalog import default_catalog

    s = Settings(tuple(tasks), tuple(backends), Path(checkpoints), detector_queries, detector_service_queries, noise,
                 queries, service_queries, seeds, stride, max_per_seed, pool_task, tuple(pool_backends),
                 pool_requests, pool_threads, tuple(pool_workers), pool_repeats, top_m, services)
    s.check()
    t_start = time.perf_counter()
    rep = _header(s, command_line, quiet)
    cat = default_catalog()
    with Phases(progress) as ph:
        obs = query_observations(rep, s, cat, ph)
        run_in_process(rep, s, obs, cat, ph)
        if s.services:
            run_through_services(rep, s, obs, ph)
    rep["load_after"] = loadavg()
    rep["busy_after"] = busy_processes()
    rep["others_after"] = activity(2.0)
    rep["duration_s"] = round(time.perf_counter() - t_start, 1)
    rep["targets"] = targets(rep)
    return rep


def _header(s: Settings, command_line: str, quiet: dict[str, Any] | None) -> dict[str, Any]:
    """The report's first sections: how, when and where it ran, and the machine before the run."""
    rep: dict[str, Any] = {
        "benchmark": "aba bench aba", "command": command_line or shlex.join(["python", *sys.argv]),
        "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "machine": machine_info(),
        "load_before": loadavg(), "busy_before": busy_processes(), "others_before": activity(2.0),
        "settings": s.report(),
    }
    if quiet is not None:
        rep["wait_for_quiet"] = quiet
    return rep


def query_observations(rep: dict[str, Any], s: Settings, cat: Any, ph: Phases) -> dict[str, list[dict[str, Any]]]:
    """The matcher's OOD query observations per task (``queries``), described in ``rep["queries"]``."""
    from services.matcher.matching import MatcherConfig

    mode_cache = MatcherConfig().mode_cache
    obs: dict[str, list[dict[str, Any]]] = {}
    rep["queries"] = {}
    for task in s.query_tasks:
        cond, text = OOD_QUERY[task]
        ph.log(f"simulating {task}/{cond} ({s.seeds} seeds) for OOD queries")
        obs[task] = distinct_by_proprio(ood_observations(task, cond, s.seeds, s.stride, s.max_per_seed, cat))
        rep["queries"][task] = {
            "condition": cond, "correspondence": text, "observations": len(obs[task]), "mode_cache": mode_cache,
            # a worker cycles through its share of the observations: at most mode_cache of them
            # and its answers could come from the cache
            "cache_hits_possible": len(obs[task]) // max(1, max(s.pool_workers or (1,))) <= mode_cache,
            "seeds": sorted({o["seed"] for o in obs[task]}), "steps": sorted({o["step"] for o in obs[task]})}
    return obs


def run_in_process(rep: dict[str, Any], s: Settings, obs: dict[str, list[dict[str, Any]]], cat: Any,
                   ph: Phases) -> None:
    """``rep["detector"][task]["inprocess"]`` and ``rep["matcher"][task]`` (``id_rows``, ``inprocess``)."""
    from services.matcher.id_side import TaskSide
    from services.matcher.matching import MatcherConfig

    rep["detector"] = {t: {} for t in s.tasks}
    rep["matcher"] = {t: {} for t in s.tasks}
    for task in s.tasks:
        adv = ph.phase(f"detector {task} in-process", s.detector_queries)
        rep["detector"][task]["inprocess"] = bench_detector_inprocess(s.checkpoints / task, s.detector_queries,
                                                                      s.noise, advance=adv)
    for task in s.tasks:
        text = OOD_QUERY[task][1]
        side = TaskSide(task, s.checkpoints / task, Path("data"), cat.labels(), MatcherConfig(lambda_q=None), cat)
        rep["matcher"][task]["id_rows"] = len(side.bank)
        rep["matcher"][task]["inprocess"] = {}
        for backend in s.backends:
            adv = ph.phase(f"matcher {task} {backend} in-process", s.queries)
            rep["matcher"][task]["inprocess"][backend] = bench_matcher_inprocess(
                side, task, text, obs[task], backend, s.queries, s.top_m, advance=adv)
        del side


def targets(rep: dict[str, Any]) -> dict[str, Any]:
    """Per measured target: its value, the target (``"<= 1000"``) and whether it passes; ``all_pass``."""
    out: dict[str, Any] = {}

    def add(name: str, value: float, limit: float, op: str) -> None:
        ok = value <= limit if op == "<=" else value >= limit
        out[name] = {"value": value, "target": f"{op} {limit:g}", "pass": bool(np.isfinite(value) and ok)}

    for task, d in rep.get("detector", {}).items():
        for part, key in (("inprocess", "latency_us"), ("service", "round_trip_us")):
            if part in d:
                add(f"detector/{task}/{part}_p50_us", d[part][key]["p50"], TARGETS["detector_p50_us"], "<=")
    for task, d in rep.get("matcher", {}).items():
        for part, key in (("inprocess", "latency_ms"), ("service", "round_trip_ms")):
            for backend, b in d.get(part, {}).items():
                add(f"matcher/{task}/{backend}/{part}_p50_ms", b[key]["p50"], TARGETS["matcher_p50_ms"], "<=")
    for backend, p in rep.get("pool", {}).get("backends", {}).items():
        if "ratio" in p:
            add(f"pool/{backend}/ratio_2_over_1", p["ratio"], TARGETS["pool_ratio"], ">=")
    out["all_pass"] = all(v["pass"] for v in out.values())
    return out
