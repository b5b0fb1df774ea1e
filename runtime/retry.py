"""Errors of queries and their retry within a deadline.

A query that is safe to repeat (the policy's encode / act / act_from_embeddings, the detector's
score, a match, the expert's question, the sim's reset) fails over when its service died or is
busy: :class:`Retrier` sends it again, to a restarted or another instance, after a back-off
(``retry_backoff_s`` doubling to ``retry_max_backoff_s``), until ``retry_deadline_s`` after its
first failure. Only the codes of :data:`RETRY_CODES` are retried; a refusal (a bad request, an
unparseable description) is the answer and is raised at once. The clock and the sleep are passed
in, so the arithmetic is testable without waiting.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from typing import TypeVar

from aba_runtime.settings import setting, validate

log = logging.getLogger(__name__)
T = TypeVar("T")

#: the ``ServiceError.code`` values worth another try: no instance answered (it died, or is not
#: back yet), the query timed out, or the instance refused it for lack of room (``busy``)
RETRY_CODES = frozenset({"unavailable", "timeout", "busy"})


class ServiceError(RuntimeError):
    """A query was refused (ErrorReply), timed out, or had no answerer; ``code`` says which."""

    def __init__(self, reason: str, code: str = "error") -> None:
        super().__init__(reason)
        self.code = code

    @property
    def retryable(self) -> bool:
        """Would the same query, sent again, possibly succeed (see :data:`RETRY_CODES`)?"""
        return self.code in RETRY_CODES


@dataclass(frozen=True)
class RetryPolicy:
    """How long and how often a query safe to repeat is retried (seconds)."""

    retry_deadline_s: float = setting(60.0, "seconds a query safe to repeat (encode, act, score, match, the "
                                      "expert's question, the sim's reset) is retried on a restarted or another "
                                      "instance after its first failure, before the episode fails", min=0.0,
                                      max=3600, flag="--retry-deadline")
    retry_backoff_s: float = setting(0.2, "seconds before the first retry; doubles with each retry", min=0.0, max=60,
                                     flag="--retry-backoff")
    retry_max_backoff_s: float = setting(2.0, "the longest wait between two retries (s)", min=0.0, max=600,
                                         flag="--retry-max-backoff")

    def __post_init__(self) -> None:
        validate(self)
        if self.retry_max_backoff_s < self.retry_backoff_s:
            raise ValueError(f"RetryPolicy.retry_max_backoff_s ({self.retry_max_backoff_s}) must be >= "
                             f"retry_backoff_s ({self.retry_backoff_s})")

    def backoff(self, retry: int) -> float:
        """The wait (s) before retry number ``retry`` (≥ 1)."""
        return min(self.retry_max_backoff_s, self.retry_backoff_s * 2.0 ** min(max(retry, 1) - 1, 64))


class Deadline:
    """One query's retry budget: started at its first failure, :meth:`next_wait` says how long to
    wait before the next attempt, or raises the last error once the deadline has passed."""

    def __init__(self, policy: RetryPolicy, clock: Callable[[], float] = time.monotonic) -> None:
        self.policy, self.clock = policy, clock
        self.first_failure: float | None = None
        self.retries = 0

    def next_wait(self, exc: ServiceError) -> float:
        """Seconds to wait before retrying after ``exc``; raises a :class:`ServiceError` (same
        code) saying how long it tried when ``exc`` is not retryable or the deadline has passed."""
        if not exc.retryable:
            raise exc
        now = self.clock()
        if self.first_failure is None:
            self.first_failure = now
        left = self.first_failure + self.policy.retry_deadline_s - now
        if left <= 0:
            raise ServiceError(f"{exc} (gave up after {self.retries} retries over {now - self.first_failure:.1f} s, "
                               f"--retry-deadline {self.policy.retry_deadline_s:g})", exc.code) from exc
        self.retries += 1
        return min(self.policy.backoff(self.retries), left)

    @property
    def elapsed(self) -> float:
        """Seconds since the first failure (0 without one)."""
        return 0.0 if self.first_failure is None else self.clock() - self.first_failure


class Retrier:
    """Runs queries under a :class:`RetryPolicy` and counts what it did, per query name: the
    retries (:attr:`counts`) and the seconds spent recovering (:attr:`recovery_s`, first failure
    to answer or give-up). Thread-safe."""

    def __init__(self, policy: RetryPolicy | None = None, clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep) -> None:
        self.policy = policy or RetryPolicy()
        self.clock, self.sleep = clock, sleep
        self.counts: Counter[str] = Counter()
        self.recovery_s = 0.0
        self._lock = threading.Lock()

    def call(self, what: str, attempt: Callable[[], T]) -> T:
        """``attempt()`` until it returns, it raises a non-retryable error, or the deadline passes."""
        deadline = Deadline(self.policy, self.clock)
        try:
            while True:
                try:
                    result = attempt()
                except ServiceError as exc:
                    wait = deadline.next_wait(exc)  # raises when it is time to give up
                    with self._lock:
                        self.counts[what] += 1
                    if deadline.retries == 1:
                        log.warning("%s failed (%s); retrying for up to %.0f s", what, exc, self.policy.retry_deadline_s)
                    self.sleep(wait)
                    continue
                if deadline.retries:
                    log.warning("%s recovered after %d retries in %.1f s", what, deadline.retries, deadline.elapsed)
                return result
        finally:
            if deadline.retries:
                with self._lock:
                    self.recovery_s += deadline.elapsed

    def snapshot(self) -> dict[str, int]:
        """The retries so far, per query name."""
        with self._lock:
            return dict(self.counts)
