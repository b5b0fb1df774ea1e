"""The rejection log stays bounded whatever senders send: reasons cut, distinct reasons capped in the
counts and in the log."""

from __future__ import annotations

import logging

import pytest

from aba_runtime.rejects import RejectLog


def test_each_distinct_reason_is_logged_once_and_always_counted(caplog: pytest.LogCaptureFixture) -> None:
    log = RejectLog(logging.getLogger("t"))
    with caplog.at_level(logging.WARNING):
        for _ in range(3):
            log.reject("k", "bad")
    assert log.counts == {"bad": 3}
    assert len(caplog.records) == 1


def test_distinct_reasons_beyond_the_cap_are_counted_together_and_no_longer_logged(
        caplog: pytest.LogCaptureFixture) -> None:
    log = RejectLog(logging.getLogger("t"), max_reasons=5, max_logged=8, reason_chars=20)
    with caplog.at_level(logging.WARNING):
        for i in range(1000):
            log.reject("k", f"reason {i} " + "x" * 1000)
    assert len(log.counts) == 6 and sum(log.counts.values()) == 1000
    assert log.counts[RejectLog.OTHER_REASONS] == 995
    assert all(len(r) <= 20 for r in log.counts if r != RejectLog.OTHER_REASONS)
    assert len(caplog.records) == 9  # 8 reasons, then one line saying the rest are only counted
    assert "only counted" in caplog.records[-1].getMessage()
