"""Formatting shared by the sections: percentages, rates with intervals, Markdown tables, and the
methods' report labels and colours (from the method registry)."""

from __future__ import annotations

import math
from collections.abc import Sequence

from aba_domain.methods import METHODS
from aba_lab.report.stats import wilson


def label(name: str) -> str:
    """The method's report label; an unregistered name stands for itself."""
    return METHODS[name].label if name in METHODS else name


def colour(name: str) -> str | None:
    """The method's plot colour; ``None`` (matplotlib's cycle) for an unregistered name."""
    return METHODS[name].colour if name in METHODS else None


def pct(x: float | None, digits: int = 0) -> str:
    """A fraction as a bare percentage (``"80"``), ``"—"`` for none/nan."""
    return "—" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{100 * x:.{digits}f}"


def pct_sign(x: float | None) -> str:
    """A fraction as ``"80 %"``, ``"—"`` for none."""
    return "—" if x is None else f"{100 * x:.0f} %"


def fmt_rate(k: int, n: int, with_counts: bool = False) -> str:
    """``"80 % [49–94]"`` (Wilson 95 %), ``"—"`` for an empty cell; optionally with ``(k/n)``."""
    if n == 0:
        return "—"
    lo, hi = wilson(k, n)
    s = f"{100 * k / n:.0f} % [{100 * lo:.0f}–{100 * hi:.0f}]"
    return f"{s} ({k}/{n})" if with_counts else s


def signed(x: float | None, approx: bool = False) -> str:
    """Percentage points with their sign (``"+15"``, ``"≈ +76"``), ``"—"`` for none."""
    if x is None:
        return "—"
    return f"{'≈ ' if approx else ''}{x:+.0f}"


def md_table(header: Sequence[str], rows: Sequence[Sequence[str]], align: Sequence[str] | None = None) -> str:
    """A Markdown table; ``align`` per column ``l``/``r``/``c``, default the first left, the rest right."""
    align = align or ["l"] + ["r"] * (len(header) - 1)
    sep = ["---:" if a == "r" else (":---:" if a == "c" else "---") for a in align]
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(sep) + "|"]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)
