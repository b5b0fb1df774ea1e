"""The statistics of the report: binomial intervals, mean ± standard error, retrieval precision.

Proportions are fractions in [0, 1]; the callers turn them into percentages.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from typing import Any

Z95 = 1.959963984540054  # the standard normal's 97.5 % quantile: two-sided 95 % intervals


def wilson(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion k/n (default 95 %); (nan, nan) for n = 0."""
    if n <= 0:
        return math.nan, math.nan
    p = k / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    lo, hi = max(0.0, centre - half), min(1.0, centre + half)
    return (0.0 if k == 0 else lo), (1.0 if k == n else hi)  # exact at the ends (no rounding residue)


def mean_se(values: Sequence[float]) -> tuple[float, float]:
    """Mean and standard error of the mean (sample std / √n); se is nan for fewer than 2 values."""
    n = len(values)
    if n == 0:
        return math.nan, math.nan
    m = sum(values) / n
    if n < 2:
        return m, math.nan
    var = sum((v - m) ** 2 for v in values) / (n - 1)
    return m, math.sqrt(var / n)


def retrieval_precision(retrievals: Iterable[dict[str, Any]]) -> tuple[float | None, int]:
    """Mean over steps with a non-empty ABA set of |traj ∩ aba| / |aba| (by trajectory id), and that step count."""
    values = []
    for r in retrievals or ():
        aba = set(r.get("aba") or ())
        if not aba:
            continue
        values.append(len(set(r.get("traj") or ()) & aba) / len(aba))
    return (sum(values) / len(values) if values else None), len(values)
