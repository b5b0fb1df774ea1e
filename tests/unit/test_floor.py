"""The floor's bookkeeping (aba.app.bench_stack.floor; the helper processes and Zenoh are run by
tests/integration/test_bench_stack.py): the working relays' own times read back from a payload,
and an exchange's own time left out of its measured time."""

from __future__ import annotations

import struct

import pytest

from aba.app.bench_stack import floor
from aba.app.bench_stack.floor import _timed, own_ms


def test_own_ms_sums_one_time_per_working_relay() -> None:
    appended = struct.pack("<4q", 6000, 1000, 18000, 28000)  # µs, as four relays append them
    assert own_ms(appended, 4) == pytest.approx(53.0)
    assert own_ms(appended[:-8], 4) is None  # one relay's time missing: not a measurement
    assert own_ms(appended + b"\0" * 8, 4) is None
    assert own_ms(b"", 0) == 0.0  # the plain chain: nothing appended, nothing left out


def test_timed_leaves_an_exchanges_own_time_out(monkeypatch: pytest.MonkeyPatch) -> None:
    now = [100.0]  # a clock of our own (s): no time of this machine's is asserted
    monkeypatch.setattr(floor.time, "perf_counter", lambda: now[0])

    def exchange() -> float:
        now[0] += 0.020 + 0.001 * len(now)  # 21, 22, 23 … ms, of which 15 are the exchange's own
        now.append(0.0)
        return 15.0

    out = _timed(exchange, n=5, gaps=(0.0,), warmup=1, what="a fake exchange")
    assert list(out) == ["gap_0ms"] and out["gap_0ms"]["n"] == 5
    assert out["gap_0ms"]["p50"] == pytest.approx(9.0)  # the warm-up's 21 - 15 dropped: 7, 8, 9, 10, 11


def test_timed_says_when_an_exchange_got_no_answer() -> None:
    with pytest.raises(RuntimeError, match="a silent relay did not answer"):
        _timed(lambda: None, n=3, gaps=(0.0,), warmup=0, what="a silent relay")
