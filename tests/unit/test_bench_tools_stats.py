"""The interval `aba bench tools` puts around its median overhead."""

from __future__ import annotations

import math

from aba_lab.bench.tools import median_interval


def _coverage(n: int, k: int) -> float:
    return 1 - 2 * sum(math.comb(n, i) for i in range(k)) / 2 ** n


def test_the_median_interval_is_the_widest_order_statistic_pair_with_95_percent_coverage() -> None:
    assert median_interval([0.1] * 5) is None  # too few pairs to say anything
    assert median_interval([5, 1, 4, 2, 6, 3]) == (1, 6)  # n = 6: only the extremes cover ≥ 95 %
    assert median_interval(list(range(12))) == (2, 9)  # x_(3), x_(10)
    assert _coverage(12, 3) >= 0.95 > _coverage(12, 4)
    assert median_interval(list(range(20))) == (5, 14)  # x_(6), x_(15)
    assert _coverage(20, 6) >= 0.95 > _coverage(20, 7)
