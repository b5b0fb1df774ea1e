"""Caller-side clients of the services, for controllers, tools and tests.

They hide key names and the msgpack envelope: a method takes and returns message objects, and a
refused query raises :class:`ServiceError` with the service's ``ErrorReply`` reason. Given a
:class:`~aba_runtime.retry.Retrier`, the queries that are safe to repeat are retried on a
restarted or another instance within its deadline (``aba_runtime.retry``); the sim's actions are
never repeated: a sim that dies mid-episode ends it (``SimLost``).
"""

from __future__ import annotations

import collections
import contextlib
import logging
import queue
import threading
import time
from collections.abc import Callable, Iterable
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
    MatchReply,
    MatchRequest,
    Message,
    Observation,
    OODVerdict,
    ProtocolError,
    ResetRequest,
    decode,
    prepare,
)
from aba_proto.timing import unpack_service_time
from aba_runtime.retry import Deadline, Retrier, RetryPolicy, ServiceError
from aba_runtime.transport import LINK_LOST, has_router

__all__ = ["DetectorClient", "ExpertClient", "LeastLoaded", "MatcherPool",
           "PolicyClient", "Retrier", "RetryPolicy", "ServiceError", "SimClient", "SimLost", "query"]


class SimLost(ServiceError):
    """The sim went away (its liveliness token ended) during an episode: the episode cannot go on."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason, "sim-lost")


T = TypeVar("T")
log = logging.getLogger(__name__)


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
    _TIMING.service_s = None  # a query that fails leaves none
    t0 = time.monotonic()
    for reply in session.get(key, payload=payload, timeout=timeout):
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
    raise ServiceError(f"{key}: no service answered", "unavailable")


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
        self.session.put(self.keys.sim_action, chunk.encode())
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
    round-robin), so a slow or busy worker is not handed more than its share. When that worker
    does not answer (it died, its session closed, the query timed out) or says it is ``busy``, the
    request goes to another live worker (with a back-off once every worker was tried), until the
    ``retry`` policy's deadline after the first failure (and at most ``attempts`` sends, when
    given); with no worker live it waits for one, within the same deadline. So a worker dying
    mid-request loses nothing. A worker's *refusal* (bad request, unparseable description) is
    not retried: it raises. Thread-safe: several threads may call :meth:`match` at once (the
    pool benchmark does).

    A worker that did not answer in time (partitioned from the router, hung) is *ejected*: not
    picked for ``eject_s`` seconds (doubling while it keeps failing, at most 8×), unless no other
    worker is live; its token's return (a rejoin) or an answer ends the ejection. A partitioned
    worker's token can outlive the cut by a lease or more (the router notices silence only then),
    and without ejection every request would wait out a timeout there first.
    :meth:`accounting` counts every request and every send, per worker, to show that none was lost
    or answered twice.
    """

    def __init__(self, session: zenoh.Session, keys: Keys, timeout: float = 15.0, attempts: int | None = None,
                 only: Iterable[str] | None = None, retry: RetryPolicy | None = None,
                 sleep: Callable[[float], None] = time.sleep, eject_s: float = 30.0,
                 clock: Callable[[], float] = time.monotonic) -> None:
        """``timeout``: seconds per attempt; ``only``: use just these worker ids (others are
        ignored even when live), e.g. to measure one worker of a running pool; ``eject_s``: how
        long a worker that timed out is passed over (see the class docstring)."""
        prepare(MatchReply, ErrorReply)
        self.session, self.keys, self.timeout, self.attempts = session, keys, timeout, attempts
        self.retry = retry or RetryPolicy()
        self.only = None if only is None else frozenset(only)
        self._sleep, self._clock, self.eject_s = sleep, clock, eject_s
        self._live: dict[str, None] = {}
        self._ejected: dict[str, tuple[float, int]] = {}  # worker → (until, consecutive failures)
        self.requests = self.answered = self.failed = 0
        self.sent: dict[str, int] = {}
        self.unanswered: dict[str, int] = {}  # sends that timed out or found no answerer
        self.ejections: dict[str, int] = {}
        #: the latest liveliness changes (monotonic s, worker, "put" | "delete"), for diagnosis
        self.token_changes: collections.deque[tuple[float, str, str]] = collections.deque(maxlen=256)
        self._cond = threading.Condition()
        self._dispatch = LeastLoaded()
        self.inflight = self._dispatch.inflight  # requests sent to a worker and not yet answered
        self.retries = 0
        self.recovery_s = 0.0  # seconds from a request's first failure to its answer (or give-up), summed
        self.served: dict[str, int] = {}
        self._sub = session.liveliness().declare_subscriber(keys.alive_of("matcher"), self._on_alive, history=True)

    def _on_alive(self, sample: zenoh.Sample) -> None:
        parsed = self.keys.parse_alive(str(sample.key_expr))
        if parsed is None or (self.only is not None and parsed[1] not in self.only):
            return
        with self._cond:
            if sample.kind == zenoh.SampleKind.PUT:
                self._live[parsed[1]] = None
                self._ejected.pop(parsed[1], None)  # it (re)joined: give it requests again
            else:
                self._live.pop(parsed[1], None)
            self.token_changes.append((self._clock(), parsed[1], "put" if sample.kind == zenoh.SampleKind.PUT
                                       else "delete"))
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

    def ejected(self) -> list[str]:
        """The live workers passed over now (they timed out lately)."""
        with self._cond:
            now = self._clock()
            return sorted(w for w, (until, _) in self._ejected.items() if until > now and w in self._live)

    def _pick(self, avoid: set[str]) -> str | None:
        with self._cond:
            now = self._clock()
            usable = [w for w in self._live if self._ejected.get(w, (0.0, 0))[0] <= now]
            worker = self._dispatch.pick(usable or self._live, avoid)
            if worker is not None:
                self.sent[worker] = self.sent.get(worker, 0) + 1
            return worker

    def _eject(self, worker: str, exc: ServiceError) -> None:
        with self._cond:
            self.unanswered[worker] = self.unanswered.get(worker, 0) + 1
            failures = self._ejected.get(worker, (0.0, 0))[1] + 1
            seconds = self.eject_s * 2.0 ** min(failures - 1, 3)
            self._ejected[worker] = (self._clock() + seconds, failures)
            self.ejections[worker] = self.ejections.get(worker, 0) + 1
        log.warning("matcher worker %s did not answer (%s): passed over for %.0f s", worker, exc, seconds)

    def _send(self, worker: str, request: MatchRequest) -> MatchReply:
        try:
            reply = query(self.session, self.keys.matcher_match(worker), request, MatchReply, self.timeout)
        except ServiceError as exc:
            if exc.code in ("timeout", "unavailable") and self.eject_s > 0:
                self._eject(worker, exc)
            raise
        finally:
            with self._cond:
                self.inflight[worker] -= 1
        with self._cond:
            self.served[worker] = self.served.get(worker, 0) + 1
            self._ejected.pop(worker, None)
        return reply  # type: ignore[return-value]

    def accounting(self) -> dict:
        """Every request and send so far: ``requests`` (calls of :meth:`match`), ``answered`` and
        ``failed`` (each request ends one way, once), per worker ``sent``, ``answered_by`` (the
        sends it answered), ``unanswered`` (timed out or no answerer) and ``ejections``."""
        with self._cond:
            return {"requests": self.requests, "answered": self.answered, "failed": self.failed,
                    "in_progress": self.requests - self.answered - self.failed, "sent": dict(self.sent),
                    "answered_by": dict(self.served), "unanswered": dict(self.unanswered),
                    "ejections": dict(self.ejections), "retries": self.retries}

    def match(self, request: MatchRequest) -> MatchReply:
        with self._cond:
            self.requests += 1
        try:
            reply = self._match(request)
        except BaseException:
            with self._cond:
                self.failed += 1
            raise
        with self._cond:
            self.answered += 1
        return reply

    def _match(self, request: MatchRequest) -> MatchReply:
        tried: set[str] = set()
        deadline = Deadline(self.retry)
        sent = 0
        try:
            while True:
                worker = self._pick(tried)
                if worker is None:
                    err = ServiceError("no matcher worker is live", "unavailable")
                else:
                    sent += 1
                    try:
                        return self._send(worker, request)
                    except ServiceError as exc:
                        if not exc.retryable:
                            raise
                        err = exc
                if self.attempts is not None and sent >= self.attempts:
                    raise ServiceError(f"no matcher worker answered after {sent} attempts ({err})", err.code)
                try:
                    wait = deadline.next_wait(err)
                except ServiceError as exc:
                    raise ServiceError(f"no matcher worker answered: {exc}", exc.code) from None
                with self._cond:
                    self.retries += 1
                if worker is None:  # none live: wait for one to (re)join
                    with contextlib.suppress(ServiceError):
                        self.wait_for(1, timeout=max(wait, self.retry.retry_deadline_s - deadline.elapsed))
                    continue
                fresh = worker not in tried
                tried.add(worker)
                if not fresh or set(self.workers()) <= tried:
                    self._sleep(wait)  # every live worker failed once: back off before going round again
                    tried.clear()
        finally:
            if deadline.retries:
                with self._cond:
                    self.recovery_s += deadline.elapsed

    def close(self) -> None:
        self._sub.undeclare()
