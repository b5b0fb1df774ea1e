"""Names, summary statistics and the progress display shared by the parts of ``aba bench aba``."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

TASKS = ("sweep-trash", "object-in-cup")
#: the OOD condition of each task and the oracle's refined correspondence for its object
OOD_QUERY = {
    "sweep-trash": ("doritos", "match doritos with m&ms; align left and right edges"),
    "object-in-cup": ("pencil", "match pencil with pen; align left and right edges"),
}
BACKENDS = ("sim", "cv")
#: detector p50 in µs, matcher p50 in ms, pool requests/s with 2 workers over 1 worker
TARGETS = {"detector_p50_us": 1000.0, "matcher_p50_ms": 50.0, "pool_ratio": 1.8}

#: advances a progress bar by n steps
Advance = Callable[[int], None]


@dataclass(frozen=True)
class Settings:
    """What one benchmark run measures; counts are calls or requests, ``noise`` is in units of the
    bank's per-dimension std."""

    tasks: tuple[str, ...] = TASKS
    backends: tuple[str, ...] = BACKENDS
    checkpoints: Path = Path("checkpoints")
    detector_queries: int = 2000  # in-process detector calls per task
    detector_service_queries: int = 300  # detector round trips over Zenoh per task
    noise: float = 0.5
    queries: int = 100  # in-process matcher queries per task and backend
    service_queries: int = 60  # matcher round trips over Zenoh per task and backend
    seeds: int = 10  # OOD episodes simulated per task for the query observations
    stride: int = 4  # one observation every this many control steps
    max_per_seed: int | None = None
    pool_task: str = "object-in-cup"
    pool_backends: tuple[str, ...] = BACKENDS
    pool_requests: int = 600  # requests per pool measurement
    pool_threads: int = 4  # client threads driving the pool
    pool_workers: tuple[int, ...] = (1, 2)
    pool_repeats: int = 8  # interleaved rounds
    top_m: int = 5
    services: bool = True  # also through the launched services (else in-process only)

    def check(self) -> None:
        """Raise ``CatalogError`` for an unknown task, ``ValueError`` for an unknown backend."""
        from aba_domain.catalog import check_task

        for t in [*self.tasks, self.pool_task]:
            check_task(t)
        bad = [b for b in [*self.backends, *self.pool_backends] if b not in BACKENDS]
        if bad:
            raise ValueError(f"unknown backend(s) {bad}; valid: {', '.join(BACKENDS)}")

    @property
    def pool_measured(self) -> bool:
        """Whether the run measures the matcher pool."""
        return self.services and bool(self.pool_workers)

    @property
    def query_tasks(self) -> list[str]:
        """The tasks whose OOD observations are needed (the benchmarked ones and the pool's)."""
        return list(dict.fromkeys([*self.tasks, *([self.pool_task] if self.pool_measured else [])]))

    def report(self) -> dict[str, Any]:
        """The report's ``settings`` section."""
        return {"tasks": list(self.tasks), "backends": list(self.backends), "checkpoints": str(self.checkpoints),
                "detector_queries": self.detector_queries, "detector_service_queries": self.detector_service_queries,
                "detector_noise": self.noise, "matcher_queries": self.queries,
                "matcher_service_queries": self.service_queries, "obs_seeds": self.seeds, "obs_stride": self.stride,
                "top_m": self.top_m, "pool_task": self.pool_task, "pool_backends": list(self.pool_backends),
                "pool_requests": self.pool_requests, "pool_threads": self.pool_threads,
                "pool_workers": list(self.pool_workers), "pool_repeats": self.pool_repeats,
                "services": self.services}


def no_progress(n: int = 1) -> None:
    """An ``Advance`` that shows nothing."""


def stats(values: Sequence[float], digits: int = 3) -> dict[str, float | int]:
    """n, p50, p99, mean, min and max of ``values`` (in their own unit), rounded; ``{"n": 0}`` when empty."""
    a = np.asarray(values, dtype=np.float64)
    if a.size == 0:
        return {"n": 0}
    return {"n": int(a.size), "p50": round(float(np.percentile(a, 50)), digits),
            "p99": round(float(np.percentile(a, 99)), digits), "mean": round(float(a.mean()), digits),
            "min": round(float(a.min()), digits), "max": round(float(a.max()), digits)}


def step_stats(parts: dict[str, list[float]]) -> dict[str, dict[str, float]]:
    """Median and p99 of each matcher step's times (ms, ``MatchResult.timings_ms``)."""
    return {k: {"p50": round(float(np.median(v)), 3), "p99": round(float(np.percentile(v, 99)), 3)}
            for k, v in parts.items()}


class Phases:
    """A rich progress bar on stderr, one row per phase (or nothing when disabled)."""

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
        """A line above the bar."""
        if self._bar is not None:
            self._bar.console.print(text, markup=False)

    def phase(self, name: str, total: int) -> Advance:
        """A new row of ``total`` steps; returns its ``Advance``."""
        if self._bar is None:
            return no_progress
        job = self._bar.add_task(name, total=total)
        return lambda n=1: self._bar.advance(job, n)  # type: ignore[union-attr]
