"""Caller-side clients of the services, for controllers, tools and tests.

They hide key names and the msgpack envelope: a method takes and returns message objects, and a
refused query raises :class:`ServiceError` with the service's ``ErrorReply`` reason. Given a
:class:`~aba_runtime.retry.Retrier`, the queries that are safe to repeat are retried on a
restarted or another instance within its deadline (``aba_runtime.retry``); the sim's actions are
never repeated: a sim that dies mid-episode ends it (``SimLost``). The matcher workers are
reached through their pool, ``aba_runtime.pool``.
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable
from typing import TypeVar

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
    Message,
    Observation,
    OODVerdict,
    ProtocolError,
    ResetRequest,
    decode,
    prepare,
)
from aba_proto.timing import unpack_service_time
from aba_runtime.retry import Retrier, RetryPolicy, ServiceError
from aba_runtime.transport import LINK_LOST, encoding, has_router, session_user

__all__ = ["DetectorClient", "ExpertClient", "PolicyClient", "Retrier", "RetryPolicy", "ServiceError", "SimClient",
           "SimLost", "query", "take_service_s"]


class SimLost(ServiceError):
    """The sim went away (its liveliness token ended) during an episode: the episode cannot go on."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason, "sim-lost")


T = TypeVar("T")


def _retried(retrier: Retrier | None, what: str, attempt: Callable[[], T]) -> T:
    return attempt() if retrier is None else retrier.call(what, attempt)


_TIMING = threading.local()  # the server timing of this thread's last answered call (see take_service_s)


def take_service_s() -> float | None:
    """The server timing (:mod:`aba_proto.timing`, seconds) of this thread's last call — a
    :func:`query` answered, or the steps of :meth:`SimClient.execute`'s chunk summed — and forget
    it; None where that call failed or carried none, or nothing was called since the last take.
    Round trip minus this = what the transport cost the call."""
    value = getattr(_TIMING, "service_s", None)
    _TIMING.service_s = None
    return value


def _attachment_s(sample: zenoh.Sample) -> float | None:
    att = sample.attachment
    return unpack_service_time(att.to_bytes() if att is not None else None)


def query(session: zenoh.Session, key: str, request: Message | None, expect: type[Message], timeout: float = 10.0) -> Message:
    """One request → one reply of type ``expect`` from the first answering queryable on ``key``
    (its server timing kept for :func:`take_service_s`)."""
    payload = request.encode() if request is not None else None
    enc = encoding(type(request)) if request is not None else None
    _TIMING.service_s = None  # a query that fails leaves none
    t0 = time.monotonic()
    for reply in session.get(key, payload=payload, encoding=enc, timeout=timeout):
        if reply.ok is not None:
            _TIMING.service_s = _attachment_s(reply.ok)
            return decode(reply.ok.payload.to_bytes(), expect)
        raw = reply.err.payload.to_bytes()
        try:
            err = decode(raw, ErrorReply)
        except ProtocolError:
            raise ServiceError(f"{key}: {raw[:200]!r}", "timeout" if b"Timeout" in raw else "error") from None
        raise ServiceError(f"{key}: {err.reason}", err.code)
    if time.monotonic() - t0 >= 0.95 * timeout:  # Zenoh ends a query that timed out without a reply
        raise ServiceError(f"{key}: no reply within {timeout:g} s", "timeout")
    raise ServiceError(f"{key}: no service answered{_role_hint(session)}", "unavailable")


def _role_hint(session: zenoh.Session) -> str:
    """Under access control the router drops a query its role may not make, and it reads as no answer."""
    user = session_user(session)
    if user is None:
        return ""
    return (f" (this session is connected as {user!r}: under access control that role may not be allowed to "
            f"query this key; rollouts need 'brain', see deploy/zenohd.json5)")


_LOST = object()  # put on the observation queue when the sim's liveliness token ends


class SimClient:
    """Drives the sim service: reset an episode, execute action chunks, collect observations.

    The reset is retried with ``retrier`` (a reset of the same episode id and seed is the same
    reset): the next episode starts once a restarted sim is back. An action chunk is sent once,
    never again: the sim executes a chunk only when its ``start_step`` is the current step, and a
    sim that goes away mid-episode (its liveliness token ends) ends the episode at once with
    :class:`SimLost`, so no control step is executed twice or lost unnoticed."""

    def __init__(self, session: zenoh.Session, keys: Keys, timeout: float = 30.0, retrier: Retrier | None = None) -> None:
        prepare(Observation, EpisodeSummary, ErrorReply)  # the decoders built before the first episode
        self.session, self.keys, self.timeout, self.retrier = session, keys, timeout, retrier
        self._obs: queue.Queue[Observation | object] = queue.Queue()
        self._summaries: queue.Queue[EpisodeSummary] = queue.Queue()
        self._episode = ""
        self._step_s: dict[int, float | None] = {}  # step → its server timing, until its chunk is returned
        self._lost: str | None = None  # why the sim of the episode in progress went away
        self._live: set[str] = set()
        self._subs = [
            session.declare_subscriber(keys.sim_obs, lambda s: self._on(s, Observation, self._obs)),
            session.declare_subscriber(keys.sim_episode, lambda s: self._on(s, EpisodeSummary, self._summaries)),
            session.liveliness().declare_subscriber(keys.alive_of("sim"), self._on_alive, history=True),
        ]

    def _on(self, sample: zenoh.Sample, cls: type[Message], q: queue.Queue) -> None:
        try:
            msg = decode(sample.payload.to_bytes(), cls)
        except ProtocolError:
            return
        if msg.episode_id == self._episode:
            if cls is Observation:  # its step's server timing, before the observation can be taken
                self._step_s[msg.step] = _attachment_s(sample)  # type: ignore[attr-defined]
            q.put(msg)

    def _on_alive(self, sample: zenoh.Sample) -> None:
        parsed = self.keys.parse_alive(str(sample.key_expr))
        if parsed is None:
            return
        if sample.kind == zenoh.SampleKind.PUT:
            self._live.add(parsed[1])
        else:
            self._live.discard(parsed[1])
            if self._episode and self._lost is None:
                where = f"during episode {self._episode}"
                if not has_router(self.session):  # this process's own link went, the sim's token with it
                    self._lost = (f"sim lost: {LINK_LOST}; "
                                  f"{parsed[1]}'s liveliness token went with it {where}")
                else:
                    self._lost = f"sim lost: {parsed[1]} went away (its liveliness token ended) {where}"
                self._obs.put(_LOST)

    def reset(self, episode_id: str, task: str, condition: str, seed: int) -> Observation:
        self._episode, self._lost = episode_id, None
        self._step_s.clear()
        for q in (self._obs, self._summaries):
            while not q.empty():
                q.get_nowait()

        def attempt() -> Observation:
            self._lost = None  # a reset answered by a restarted sim starts the episode over
            return query(self.session, self.keys.sim_reset, ResetRequest(episode_id, task, condition, seed),  # type: ignore[return-value]
                         Observation, timeout=self.timeout)

        first = _retried(self.retrier, "sim/reset", attempt)
        self._drain_until(first.step)
        return first

    def _drain_until(self, step: int) -> None:
        """Drop the published copies of observations up to ``step`` (the reset reply already has it)."""
        deadline = time.monotonic() + 2.0
        while time.monotonic() < deadline:
            try:
                got = self._obs.get(timeout=0.05)
            except queue.Empty:
                continue
            if got is _LOST:
                self._obs.put(got)
                return
            if got.step >= step:  # type: ignore[union-attr]
                return

    def execute(self, chunk: ActionChunk) -> list[Observation]:
        """Send a chunk and wait for its observations (fewer when the episode ends inside it);
        :class:`SimLost` when the sim goes away meanwhile."""
        if self._lost is not None:
            raise SimLost(self._lost)
        self.session.put(self.keys.sim_action, chunk.encode(), encoding=encoding(ActionChunk))
        return self.collect(chunk.start_step, chunk.n_execute)

    def collect(self, start_step: int, n: int) -> list[Observation]:
        """The observations of the ``n`` steps after ``start_step`` (fewer when the episode ends
        among them), as the sim publishes them; :class:`SimLost` when the sim goes away meanwhile."""
        out: list[Observation] = []
        deadline = time.monotonic() + self.timeout
        while len(out) < n:
            left = deadline - time.monotonic()
            if left <= 0:
                raise ServiceError(f"sim: no observation for step {start_step + len(out) + 1} within {self.timeout:.0f} s",
                                   "timeout")
            try:
                obs = self._obs.get(timeout=left)
            except queue.Empty:
                continue
            if obs is _LOST:
                raise SimLost(f"{self._lost}, after step {start_step + len(out)}")
            assert isinstance(obs, Observation)
            if obs.step <= start_step:
                continue
            out.append(obs)
            if obs.done:
                break
        steps = [self._step_s.pop(o.step, None) for o in out]
        _TIMING.service_s = None if None in steps else float(sum(steps))  # type: ignore[arg-type]
        return out

    def summary(self, timeout: float = 5.0) -> EpisodeSummary:
        try:
            return self._summaries.get(timeout=timeout)
        except queue.Empty:
            if self._lost is not None:
                raise SimLost(self._lost) from None
            raise ServiceError("sim: no episode summary", "timeout") from None

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()


class PolicyClient:
    """The policy service's embedding and action APIs (see services/policy/service.py); each
    query is retried with ``retrier`` (they are pure functions of the request)."""

    def __init__(self, session: zenoh.Session, keys: Keys, task: str, timeout: float = 30.0,
                 retrier: Retrier | None = None) -> None:
        prepare(EncodeReply, ActReply, ErrorReply)
        self.session, self.keys, self.task, self.timeout, self.retrier = session, keys, task, timeout, retrier
        self._n = 0

    def _rid(self) -> str:
        self._n += 1
        return f"{id(self):x}-{self._n}"

    def _query(self, what: str, key: str, req: Message, expect: type[Message]) -> Message:
        return _retried(self.retrier, what, lambda: query(self.session, key, req, expect, self.timeout))

    def encode(self, images: dict[str, np.ndarray], proprio: np.ndarray) -> np.ndarray:
        """(B, H, W, 3) per camera, (B, 10) → z (B, D)."""
        req = EncodeRequest(self._rid(), self.task, images=images, proprio=np.asarray(proprio, np.float32))
        return self._query("policy/encode", self.keys.policy_encode, req, EncodeReply).z  # type: ignore[attr-defined]

    def act(self, images: dict[str, np.ndarray], proprio: np.ndarray, seed: int = 0) -> ActReply:
        """One history (To, H, W, 3) per camera, (To, 10) → plan (1, Tp, 10) and its z (1, To, D)."""
        req = ActRequest(self._rid(), self.task, images=images, proprio=np.asarray(proprio, np.float32), seed=seed)
        return self._query("policy/act", self.keys.policy_act, req, ActReply)  # type: ignore[return-value]

    def act_from_embeddings(self, z: np.ndarray, seed: int = 0, shared_noise: bool = False) -> ActReply:
        """(B, To, D) → plans (B, Tp, 10), one batched forward pass."""
        req = ActFromEmbeddingsRequest(self._rid(), self.task, z=np.asarray(z, np.float32), seed=seed,
                                       shared_noise=shared_noise)
        return self._query("policy/act_from_embeddings", self.keys.policy_act_from_embeddings, req,  # type: ignore[return-value]
                           ActReply)


class DetectorClient:
    """The OOD detector: one verdict per control step (retried with ``retrier``)."""

    def __init__(self, session: zenoh.Session, keys: Keys, task: str, timeout: float = 10.0,
                 retrier: Retrier | None = None) -> None:
        prepare(OODVerdict, ErrorReply)
        self.session, self.keys, self.task, self.timeout, self.retrier = session, keys, task, timeout, retrier

    def score(self, episode_id: str, step: int, z: np.ndarray) -> OODVerdict:
        msg = Embedding(episode_id, step, z=np.asarray(z, np.float32).reshape(-1), task=self.task)
        return _retried(self.retrier, "detector/score",  # type: ignore[return-value]
                        lambda: query(self.session, self.keys.detector_score, msg, OODVerdict, self.timeout))


class ExpertClient:
    """The expert gateway: ask for (refined) correspondence text (retried with ``retrier``: the
    same question again, e.g. to a restarted gateway)."""

    def __init__(self, session: zenoh.Session, keys: Keys, timeout: float = 120.0, retrier: Retrier | None = None) -> None:
        prepare(FeedbackReply, ErrorReply)
        self.session, self.keys, self.timeout, self.retrier = session, keys, timeout, retrier

    def ask(self, request: FeedbackRequest) -> FeedbackReply:
        return _retried(self.retrier, "expert/feedback",  # type: ignore[return-value]
                        lambda: query(self.session, self.keys.expert_feedback, request, FeedbackReply, self.timeout))
