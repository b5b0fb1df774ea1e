"""The targets the report checks, per ABA method: at least every baseline on every condition group,
at least :data:`ABA_OOD_TARGET` success on every OOD condition, feedback requests at most
:data:`FEEDBACK_MAX_FRACTION` of the control steps on every condition."""

from __future__ import annotations

from dataclasses import dataclass

from aba.domain.methods import ABA_METHODS, BASELINES

from .records import Data
from .stats import wilson
from .text import fmt_rate, label, pct_sign

ABA_OOD_TARGET = 0.80  # ABA's task success on every OOD condition (fraction)
FEEDBACK_MAX_FRACTION = 0.10  # feedback requests per control step, at most


@dataclass
class Check:
    """One target: its statement, whether it is met, and the cells where it is not."""

    name: str
    ok: bool | None  # None: not evaluated (no data)
    details: list[str]


def _at_least_baselines(d: Data, a: str) -> Check:
    bad, compared = [], 0
    for t in d.tasks:
        for g in d.groups:
            ra = d.group_rate(t, g, a)
            if ra is None:
                continue
            for b in BASELINES:
                rb = d.group_rate(t, g, b)
                if rb is None:
                    continue
                compared += 1
                if ra < rb:
                    ka, na = d.rate(d.group_cells.get((t, g, a), []))
                    kb, nb = d.rate(d.group_cells.get((t, g, b), []))
                    (_, hi_a), (lo_b, _) = wilson(ka, na), wilson(kb, nb)
                    why = ("the 95 % intervals overlap: not a significant difference at these counts"
                           if hi_a >= lo_b else "the 95 % intervals do not overlap")
                    bad.append(f"{t} / {g}: {label(a)} {pct_sign(ra)} ({ka}/{na}) < {label(b)} {pct_sign(rb)} "
                               f"({kb}/{nb}); {why}")
    return Check(f"{label(a)} ≥ every baseline on every condition group (task success)",
                 None if compared == 0 else not bad, bad)


def _ood_target(d: Data, a: str) -> Check:
    bad, seen = [], 0
    for t in d.tasks:
        for c in d.conditions[t]:
            if d.group_of[(t, c)] == "ID":
                continue
            k, n = d.rate(d.cells.get((t, c, a), []))
            if n == 0:
                continue
            seen += 1
            if k / n < ABA_OOD_TARGET:
                bad.append(f"{t} / {c}: {fmt_rate(k, n, True)}")
    return Check(f"{label(a)} ≥ {100 * ABA_OOD_TARGET:.0f} % task success on every OOD condition",
                 None if seen == 0 else not bad, bad)


def _feedback_budget(d: Data, a: str) -> Check:
    bad, seen = [], 0
    for t in d.tasks:
        for c in d.conditions[t]:
            rs = d.cells.get((t, c, a), [])
            steps = sum(r.steps for r in rs)
            if not steps:
                continue
            seen += 1
            frac = sum(r.feedback for r in rs) / steps
            if frac > FEEDBACK_MAX_FRACTION:
                bad.append(f"{t} / {c}: {100 * frac:.1f} % of steps ({sum(r.feedback for r in rs)} requests "
                           f"in {steps} steps)")
    return Check(f"{label(a)}: feedback requests ≤ {100 * FEEDBACK_MAX_FRACTION:.0f} % of control steps on "
                 "every condition", None if seen == 0 else not bad, bad)


def compute_checks(d: Data) -> list[Check]:
    """The three checks of every ABA method in the records, in registry order."""
    return [check(d, a) for a in ABA_METHODS if a in d.variants
            for check in (_at_least_baselines, _ood_target, _feedback_budget)]
