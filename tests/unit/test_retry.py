"""The retry and deadline arithmetic of aba_runtime.retry, and the service's admission bound, on a
fake clock (no waiting, no Zenoh)."""

from __future__ import annotations

import pytest

from aba_runtime.retry import RETRY_CODES, Deadline, Retrier, RetryPolicy, ServiceError
from aba_runtime.service import MAX_QUEUED_LIMIT, Service
from aba_runtime.transport import TransportConfig


class FakeClock:
    """A monotonic clock that moves only when something sleeps (or an attempt takes time)."""

    def __init__(self) -> None:
        self.now = 100.0
        self.slept: list[float] = []

    def __call__(self) -> float:
        return self.now

    def sleep(self, s: float) -> None:
        assert s >= 0
        self.slept.append(s)
        self.now += s


def _failing(codes: list[str], clock: FakeClock, per_attempt_s: float = 0.0, result: str = "ok"):
    """An attempt that raises ServiceError with each of ``codes`` in turn, then returns ``result``."""
    calls = []

    def attempt() -> str:
        calls.append(clock())
        clock.now += per_attempt_s
        if len(calls) <= len(codes):
            raise ServiceError(f"boom {len(calls)}", codes[len(calls) - 1])
        return result

    return attempt, calls


def test_policy_validates_and_backs_off_doubling_to_its_cap() -> None:
    p = RetryPolicy(retry_deadline_s=10, retry_backoff_s=0.25, retry_max_backoff_s=1.0)
    assert [p.backoff(n) for n in range(1, 6)] == [0.25, 0.5, 1.0, 1.0, 1.0]
    assert p.backoff(10_000) == 1.0  # no overflow
    with pytest.raises(ValueError, match="retry_max_backoff_s"):
        RetryPolicy(retry_backoff_s=2.0, retry_max_backoff_s=1.0)
    with pytest.raises(ValueError, match=r"RetryPolicy\.retry_deadline_s must be >= 0"):
        RetryPolicy(retry_deadline_s=-1)
    with pytest.raises(ValueError, match="retry_deadline_s must be <= 3600"):
        RetryPolicy(retry_deadline_s=1e6)


def test_retryable_codes() -> None:
    assert {"unavailable", "timeout", "busy"} == RETRY_CODES
    assert ServiceError("x", "busy").retryable and not ServiceError("x", "bad-request").retryable


def test_retries_until_an_answer_counting_retries_and_recovery_time() -> None:
    clock = FakeClock()
    r = Retrier(RetryPolicy(retry_deadline_s=30, retry_backoff_s=0.5, retry_max_backoff_s=2.0), clock, clock.sleep)
    attempt, calls = _failing(["unavailable", "unavailable", "busy", "timeout"], clock)
    assert r.call("policy/act", attempt) == "ok"
    assert len(calls) == 5
    assert clock.slept == [0.5, 1.0, 2.0, 2.0]
    assert r.snapshot() == {"policy/act": 4}
    assert r.recovery_s == pytest.approx(5.5)
    # an answer at the first try costs nothing and counts nothing
    assert r.call("detector/score", lambda: 7) == 7
    assert r.snapshot() == {"policy/act": 4} and r.recovery_s == pytest.approx(5.5)


def test_a_refusal_is_the_answer_and_is_not_retried() -> None:
    clock = FakeClock()
    r = Retrier(RetryPolicy(), clock, clock.sleep)
    attempt, calls = _failing(["bad-description"], clock)
    with pytest.raises(ServiceError, match="boom 1") as info:
        r.call("matcher/match", attempt)
    assert info.value.code == "bad-description" and len(calls) == 1 and clock.slept == [] and r.snapshot() == {}


def test_gives_up_at_the_deadline_with_the_last_error_and_its_code() -> None:
    clock = FakeClock()
    policy = RetryPolicy(retry_deadline_s=10, retry_backoff_s=1.0, retry_max_backoff_s=4.0)
    r = Retrier(policy, clock, clock.sleep)
    attempt, calls = _failing(["unavailable"] * 1000, clock, per_attempt_s=0.5)
    with pytest.raises(ServiceError, match=r"boom \d+ \(gave up after \d+ retries over 1\d\.\d s, --retry-deadline 10\)") as info:
        r.call("expert/feedback", attempt)
    assert info.value.code == "unavailable"
    # never waits past the deadline: the waits are cut to the time left, and the last attempt
    # starts no later than the deadline after the first failure
    first_failure = calls[0] + 0.5
    assert calls[-1] <= first_failure + policy.retry_deadline_s
    assert sum(clock.slept) <= policy.retry_deadline_s
    assert len(calls) == r.snapshot()["expert/feedback"] + 1 < 20
    assert r.recovery_s >= policy.retry_deadline_s


def test_the_deadline_counts_from_the_first_failure_not_from_a_slow_first_answer() -> None:
    clock = FakeClock()
    r = Retrier(RetryPolicy(retry_deadline_s=5, retry_backoff_s=1.0, retry_max_backoff_s=1.0), clock, clock.sleep)
    attempt, calls = _failing(["timeout"], clock, per_attempt_s=30.0)  # the first attempt waited 30 s
    assert r.call("policy/encode", attempt) == "ok"  # retried 1 s after its failure, 31 s after it was sent
    assert len(calls) == 2 and clock.slept == [1.0]


def test_zero_deadline_means_no_retry() -> None:
    clock = FakeClock()
    d = Deadline(RetryPolicy(retry_deadline_s=0, retry_backoff_s=0, retry_max_backoff_s=0), clock)
    with pytest.raises(ServiceError, match="gave up after 0 retries"):
        d.next_wait(ServiceError("gone", "unavailable"))


class _Svc(Service):
    name = "t"


def test_service_admits_workers_plus_max_queued_then_says_busy() -> None:
    svc = _Svc(TransportConfig(), workers=2, max_queued=3)
    try:
        assert [svc._admit() for _ in range(6)] == [True] * 5 + [False]
        assert svc._queries_pending == 5
        svc._release()
        assert svc._admit() and not svc._admit()
        for _ in range(5):
            svc._release()
        assert svc._queries_pending == 0
        svc.set_max_queued(0)
        assert [svc._admit() for _ in range(3)] == [True, True, False]
        with pytest.raises(ValueError, match="max queued"):
            svc.set_max_queued(-1)
        with pytest.raises(ValueError, match="max queued"):
            svc.set_max_queued(MAX_QUEUED_LIMIT + 1)
    finally:
        svc._pool.shutdown()
