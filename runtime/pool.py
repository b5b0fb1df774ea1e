"""The matcher pool: a caller's view of the interchangeable matcher workers.

A Zenoh ``get`` goes to whichever queryable answers first, so it does not spread load: the pool
tracks the live workers (their liveliness tokens ``alive/matcher/<id>``), sends each
``MatchRequest`` to one of them by :class:`LeastLoaded`, and moves a request that a worker does
not answer to another within the retry policy's deadline (``aba_runtime.retry``), passing over a
worker that timed out for a while (ejection). The per-service clients are in
``aba_runtime.clients``.
"""

from __future__ import annotations

import collections
import contextlib
import logging
import threading
import time
from collections.abc import Callable, Iterable

import zenoh

from aba_proto import ErrorReply, Keys, MatchReply, MatchRequest, prepare
from aba_runtime.clients import query
from aba_runtime.retry import Deadline, RetryPolicy, ServiceError

__all__ = ["LeastLoaded", "MatcherPool"]

log = logging.getLogger(__name__)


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
