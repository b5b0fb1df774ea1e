"""Per-stage timing of the episode loop: the clients wrapped so that every call is timed in the
controller, and the calls grouped into chunks.

Stages (what the controller waits for, ms): ``encode`` (policy/encode), ``detect``
(detector/score), ``match`` (matcher), ``expert`` (the expert's answer), ``act``
(policy/act_from_embeddings, or policy/act for vanilla, which encodes too), ``sim`` (the chunk's
control steps: physics and rendering, one observation per step). A chunk is the calls from one
plan to the end of its execution; ``steps`` is how many control steps it executed.

Beside each stage's time, its server timing (:mod:`aba_proto.timing`: what the service itself
spent, summed over the stage's calls; for ``sim``, over the chunk's steps) where the calls
carried one; the in-process twin's calls carry none. A stage's time minus its service time is
what the transport cost it (:attr:`Chunk.transport_ms`).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from aba.loop.rollout import ClientFactory, EpisodeClients
from aba_runtime.clients import take_service_s

STAGES = ("encode", "detect", "match", "expert", "act", "sim")
_METHODS = {"encode": "encode", "score": "detect", "match": "match", "ask": "expert", "act": "act",
            "act_from_embeddings": "act", "execute": "sim"}


@dataclass
class Chunk:
    """One chunk's stage times (ms), its control steps and whether it was OOD (intervened)."""

    ms: dict[str, float] = field(default_factory=dict)
    steps: int = 0
    ood: bool = False
    #: per stage, the services' own time (ms) summed over the stage's calls that carried a server timing
    service_ms: dict[str, float] = field(default_factory=dict)
    #: stages with a call that carried no server timing
    untimed: list[str] = field(default_factory=list)
    #: calls the chunk made, one after another (each waits for the one before)
    calls: int = 0

    @property
    def total_ms(self) -> float:
        return float(sum(self.ms.values()))

    @property
    def transport_ms(self) -> float | None:
        """The chunk's round trips minus the services' own time (ms); None unless every stage
        carried server timings (the in-process twin's never do)."""
        if self.untimed:
            return None
        return float(sum(self.ms[s] - self.service_ms[s] for s in self.ms))


class ChunkLog:
    """The chunks of the episodes run so far (see the module docstring)."""

    def __init__(self) -> None:
        self.chunks: list[Chunk] = []
        self._open = Chunk()

    def record(self, stage: str, ms: float, result: Any, service_ms: float | None = None) -> None:
        self._open.ms[stage] = self._open.ms.get(stage, 0.0) + ms
        self._open.calls += 1
        if service_ms is None:
            if stage not in self._open.untimed:
                self._open.untimed.append(stage)
        else:
            self._open.service_ms[stage] = self._open.service_ms.get(stage, 0.0) + service_ms
        if stage == "match":
            self._open.ood = True
        if stage == "sim":  # the execution closes the chunk
            self._open.steps = len(result)
            self.chunks.append(self._open)
            self._open = Chunk()

    def wrap(self, obj: Any) -> Any:
        """``obj`` with its loop methods timed into this log (other attributes pass through)."""
        return _Timed(obj, self)

    def factory(self, inner: ClientFactory) -> ClientFactory:
        """``inner``'s clients, timed."""

        def make(task: str, intervenes: bool, wants_expert: bool) -> EpisodeClients:
            c = inner(task, intervenes, wants_expert)
            return EpisodeClients(sim=self.wrap(c.sim), policy=self.wrap(c.policy), detector=self.wrap(c.detector),
                                  expert=self.wrap(c.expert) if c.expert is not None else None)

        return make

    def summary(self) -> dict[str, Any]:
        """p50/p99 per stage and in total, per chunk and per control step, for nominal and OOD
        chunks; the control rate (steps per second of chunk time)."""
        out: dict[str, Any] = {}
        for kind, chunks in (("nominal", [c for c in self.chunks if not c.ood]),
                             ("ood", [c for c in self.chunks if c.ood])):
            if not chunks:
                continue
            steps = sum(c.steps for c in chunks)
            total = sum(c.total_ms for c in chunks)
            out[kind] = {"chunks": len(chunks), "steps": steps,
                         "control_hz": round(1e3 * steps / total, 2) if total > 0 else None,
                         "per_chunk_ms": {**{s: _pcts([c.ms.get(s, 0.0) for c in chunks]) for s in STAGES
                                             if any(s in c.ms for c in chunks)},
                                          "total": _pcts([c.total_ms for c in chunks])},
                         "per_step_ms": _pcts([c.total_ms / max(c.steps, 1) for c in chunks])}
        return out


def pct(values: Any, q: float) -> float:
    """The ``q``-th percentile of ``values``, rounded to 3 decimals."""
    return round(float(np.percentile(np.asarray(values, dtype=np.float64), q)), 3)


def _pcts(values: list[float]) -> dict[str, float]:
    return {"p50": pct(values, 50), "p99": pct(values, 99), "mean": round(float(np.mean(values)), 3)}


class _Timed:
    def __init__(self, inner: Any, log: ChunkLog) -> None:
        self._inner, self._log = inner, log

    def __getattr__(self, name: str) -> Any:
        attr = getattr(self._inner, name)
        stage = _METHODS.get(name)
        if stage is None or not callable(attr):
            return attr
        return _timed_call(attr, stage, self._log)


def _timed_call(fn: Callable[..., Any], stage: str, log: ChunkLog) -> Callable[..., Any]:
    def call(*args: Any, **kwargs: Any) -> Any:
        take_service_s()  # forget an earlier call's server timing
        t0 = time.perf_counter()
        result = fn(*args, **kwargs)
        ms = (time.perf_counter() - t0) * 1e3
        service_s = take_service_s()
        log.record(stage, ms, result, None if service_s is None else service_s * 1e3)
        return result

    return call
