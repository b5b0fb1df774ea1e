"""Caller-side clients of the services, for controllers, tools and tests.

They hide key names and the msgpack envelope: a method takes and returns message objects, and a
refused query raises :class:`ServiceError` with the service's ``ErrorReply`` reason.
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Iterable

import numpy as np
import zenoh

from aba_proto import (
    ActFromEmbeddingsRequest,
    ActionChunk,
    ActReply,
    ActRequest,
    Embedding,
    EncodeReply,
    EncodeRequest,
    EpisodeSummary,
    ErrorReply,
    FeedbackReply,
    FeedbackRequest,
    Keys,
    MatchReply,
    MatchRequest,
    Message,
    Observation,
    OODVerdict,
    ProtocolError,
    ResetRequest,
    decode,
)


class ServiceError(RuntimeError):
    """A query was refused (ErrorReply), timed out, or had no answerer."""

    def __init__(self, reason: str, code: str = "error") -> None:
        super().__init__(reason)
        self.code = code


def query(session: zenoh.Session, key: str, request: Message | None, expect: type[Message], timeout: float = 10.0) -> Message:
    """One request → one reply of type ``expect`` from the first answering queryable on ``key``."""
    payload = request.encode() if request is not None else None
    for reply in session.get(key, payload=payload, timeout=timeout):
        if reply.ok is not None:
            return decode(reply.ok.payload.to_bytes(), expect)
        raw = reply.err.payload.to_bytes()
        try:
            err = decode(raw, ErrorReply)
        except ProtocolError:
            raise ServiceError(f"{key}: {raw[:200]!r}", "timeout" if b"Timeout" in raw else "error") from None
        raise ServiceError(f"{key}: {err.reason}", err.code)
    raise ServiceError(f"{key}: no service answered", "unavailable")


class SimClient:
    """Drives the sim service: reset an episode, execute action chunks, collect observations."""

    def __init__(self, session: zenoh.Session, keys: Keys, timeout: float = 30.0) -> None:
        self.session, self.keys, self.timeout = session, keys, timeout
        self._obs: queue.Queue[Observation] = queue.Queue()
        self._summaries: queue.Queue[EpisodeSummary] = queue.Queue()
        self._episode = ""
        self._subs = [
            session.declare_subscriber(keys.sim_obs, lambda s: self._on(s, Observation, self._obs)),
            session.declare_subscriber(keys.sim_episode, lambda s: self._on(s, EpisodeSummary, self._summaries)),
        ]

    def _on(self, sample: zenoh.Sample, cls: type[Message], q: queue.Queue) -> None:
        try:
            msg = decode(sample.payload.to_bytes(), cls)
        except ProtocolError:
            return
        if msg.episode_id == self._episode:
            q.put(msg)

    def reset(self, episode_id: str, task: str, condition: str, seed: int) -> Observation:
        self._episode = episode_id
        for q in (self._obs, self._summaries):
            while not q.empty():
                q.get_nowait()
        first = query(self.session, self.keys.sim_reset, ResetRequest(episode_id, task, condition, seed), Observation,
                      timeout=self.timeout)
        self._drain_until(first.step)
        return first  # type: ignore[return-value]

    def _drain_until(self, step: int) -> None:
        """Drop the published copies of observations up to ``step`` (the reset reply already has it)."""
        deadline = time.monotonic() + 2.0
        while time.monotonic() < deadline:
            try:
                if self._obs.get(timeout=0.05).step >= step:
                    return
            except queue.Empty:
                continue

    def execute(self, chunk: ActionChunk) -> list[Observation]:
        """Send a chunk and wait for its observations (fewer when the episode ends inside it)."""
        self.session.put(self.keys.sim_action, chunk.encode())
        out: list[Observation] = []
        deadline = time.monotonic() + self.timeout
        while len(out) < chunk.n_execute:
            left = deadline - time.monotonic()
            if left <= 0:
                raise ServiceError(f"sim: no observation for step {chunk.start_step + len(out) + 1} within {self.timeout:.0f} s",
                                   "timeout")
            try:
                obs = self._obs.get(timeout=left)
            except queue.Empty:
                continue
            if obs.step <= chunk.start_step:
                continue
            out.append(obs)
            if obs.done:
                break
        return out

    def summary(self, timeout: float = 5.0) -> EpisodeSummary:
        try:
            return self._summaries.get(timeout=timeout)
        except queue.Empty:
            raise ServiceError("sim: no episode summary", "timeout") from None

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()


class PolicyClient:
    """The policy service's embedding and action APIs (see services/policy/service.py)."""

    def __init__(self, session: zenoh.Session, keys: Keys, task: str, timeout: float = 30.0) -> None:
        self.session, self.keys, self.task, self.timeout = session, keys, task, timeout
        self._n = 0

    def _rid(self) -> str:
        self._n += 1
        return f"{id(self):x}-{self._n}"

    def encode(self, images: dict[str, np.ndarray], proprio: np.ndarray) -> np.ndarray:
        """(B, H, W, 3) per camera, (B, 10) → z (B, D)."""
        req = EncodeRequest(self._rid(), self.task, images=images, proprio=np.asarray(proprio, np.float32))
        return query(self.session, self.keys.policy_encode, req, EncodeReply, self.timeout).z  # type: ignore[attr-defined]

    def act(self, images: dict[str, np.ndarray], proprio: np.ndarray, seed: int = 0) -> ActReply:
        """One history (To, H, W, 3) per camera, (To, 10) → plan (1, Tp, 10) and its z (1, To, D)."""
        req = ActRequest(self._rid(), self.task, images=images, proprio=np.asarray(proprio, np.float32), seed=seed)
        return query(self.session, self.keys.policy_act, req, ActReply, self.timeout)  # type: ignore[return-value]

    def act_from_embeddings(self, z: np.ndarray, seed: int = 0, shared_noise: bool = False) -> ActReply:
        """(B, To, D) → plans (B, Tp, 10), one batched forward pass."""
        req = ActFromEmbeddingsRequest(self._rid(), self.task, z=np.asarray(z, np.float32), seed=seed,
                                       shared_noise=shared_noise)
        return query(self.session, self.keys.policy_act_from_embeddings, req, ActReply, self.timeout)  # type: ignore[return-value]


class DetectorClient:
    """The OOD detector: one verdict per control step."""

    def __init__(self, session: zenoh.Session, keys: Keys, task: str, timeout: float = 10.0) -> None:
        self.session, self.keys, self.task, self.timeout = session, keys, task, timeout

    def score(self, episode_id: str, step: int, z: np.ndarray) -> OODVerdict:
        msg = Embedding(episode_id, step, z=np.asarray(z, np.float32).reshape(-1), task=self.task)
        return query(self.session, self.keys.detector_score, msg, OODVerdict, self.timeout)  # type: ignore[return-value]


class ExpertClient:
    """The expert gateway: ask for (refined) correspondence text."""

    def __init__(self, session: zenoh.Session, keys: Keys, timeout: float = 120.0) -> None:
        self.session, self.keys, self.timeout = session, keys, timeout

    def ask(self, request: FeedbackRequest) -> FeedbackReply:
        return query(self.session, self.keys.expert_feedback, request, FeedbackReply, self.timeout)  # type: ignore[return-value]


class LeastLoaded:
    """The pool's dispatch rule: the worker (not in ``avoid``, unless all are) with the fewest
    requests in flight; ties go round-robin, so a lone caller still spreads its requests over
    every worker. A pick counts as in flight at once, so concurrent callers spread too (the
    caller holds the pool's lock around :meth:`pick` and decrements ``inflight`` on the answer)."""

    def __init__(self) -> None:
        self.inflight: dict[str, int] = {}
        self._next = 0

    def pick(self, live: Iterable[str], avoid: set[str]) -> str | None:
        ids = sorted(live)
        fresh = [w for w in ids if w not in avoid] or ids
        if not fresh:
            return None
        self._next += 1
        least = min(self.inflight.get(w, 0) for w in fresh)
        idle = [w for w in fresh if self.inflight.get(w, 0) == least]
        worker = idle[self._next % len(idle)]
        self.inflight[worker] = least + 1
        return worker


class MatcherPool:
    """Spreads MatchRequests over the live matcher workers (a Zenoh ``get`` is not load-balanced).

    Workers are found through their liveliness tokens ``alive/matcher/<id>`` (a liveliness
    subscriber with history sees the ones already up, later joins, and leaves when a worker's
    session ends). Each request goes to the live worker with the fewest requests in flight (ties
    round-robin), so a slow or busy worker is not handed more than its share; when that worker
    does not answer (it died, its session closed, or the query timed out) the request is sent to
    another live worker, up to ``attempts`` times, so a worker dying mid-request loses nothing. A
    worker's *refusal* (bad request, unparseable description) is not retried: it raises.
    Thread-safe: several threads may call :meth:`match` at once (the pool benchmark does).
    """

    RETRY_CODES = ("unavailable", "timeout")

    def __init__(self, session: zenoh.Session, keys: Keys, timeout: float = 15.0, attempts: int = 4,
                 only: Iterable[str] | None = None) -> None:
        """``only``: use just these worker ids (others are ignored even when live), e.g. to
        measure one worker of a running pool."""
        self.session, self.keys, self.timeout, self.attempts = session, keys, timeout, attempts
        self.only = None if only is None else frozenset(only)
        self._live: dict[str, None] = {}
        self._cond = threading.Condition()
        self._dispatch = LeastLoaded()
        self.inflight = self._dispatch.inflight  # requests sent to a worker and not yet answered
        self.retries = 0
        self.served: dict[str, int] = {}
        self._sub = session.liveliness().declare_subscriber(keys.alive_of("matcher"), self._on_alive, history=True)

    def _on_alive(self, sample: zenoh.Sample) -> None:
        parsed = self.keys.parse_alive(str(sample.key_expr))
        if parsed is None or (self.only is not None and parsed[1] not in self.only):
            return
        with self._cond:
            if sample.kind == zenoh.SampleKind.PUT:
                self._live[parsed[1]] = None
            else:
                self._live.pop(parsed[1], None)
            self._cond.notify_all()

    def workers(self) -> list[str]:
        with self._cond:
            return sorted(self._live)

    def wait_for(self, n: int = 1, timeout: float = 30.0) -> list[str]:
        """Block until at least ``n`` workers are live (ServiceError after ``timeout``)."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while len(self._live) < n:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise ServiceError(f"only {len(self._live)} of {n} matcher workers live after {timeout:.0f} s",
                                       "unavailable")
                self._cond.wait(min(left, 0.5))
            return sorted(self._live)

    def _pick(self, avoid: set[str]) -> str | None:
        with self._cond:
            return self._dispatch.pick(self._live, avoid)

    def match(self, request: MatchRequest) -> MatchReply:
        tried: set[str] = set()
        last: ServiceError | None = None
        for _attempt in range(self.attempts):
            worker = self._pick(tried)
            if worker is None:
                try:
                    self.wait_for(1, timeout=self.timeout)
                except ServiceError as exc:
                    raise ServiceError(f"no matcher worker is live: {exc}", "unavailable") from None
                continue
            try:
                reply = query(self.session, self.keys.matcher_match(worker), request, MatchReply, self.timeout)
            except ServiceError as exc:
                if exc.code not in self.RETRY_CODES:
                    raise
                last, _ = exc, tried.add(worker)
                with self._cond:
                    self.retries += 1
                continue
            finally:
                with self._cond:
                    self.inflight[worker] -= 1
            with self._cond:
                self.served[worker] = self.served.get(worker, 0) + 1
            return reply  # type: ignore[return-value]
        raise ServiceError(f"no matcher worker answered after {self.attempts} attempts ({last})", "unavailable")

    def close(self) -> None:
        self._sub.undeclare()
