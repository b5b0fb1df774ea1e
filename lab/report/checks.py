"""The targets the report checks.

Per ABA method: at least every baseline on every condition group, at least Vanilla on every
condition, at least :data:`ABA_OOD_TARGET` success on every OOD condition, feedback requests at
most :data:`FEEDBACK_MAX_FRACTION` of the control steps on every condition. Of the policy itself:
Vanilla at least :data:`VANILLA_ID_TARGET` on every ID condition over at least
:data:`VANILLA_ID_MIN_ROLLOUTS` rollouts, with the lower Wilson bound at least
:data:`VANILLA_ID_LOWER_BOUND`. A missed target names the cell, its count and its interval."""

from __future__ import annotations

from dataclasses import dataclass

from aba_domain.methods import ABA_METHODS, BASELINES, VANILLA
from aba_lab.report.records import Data
from aba_lab.report.stats import wilson
from aba_lab.report.text import fmt_rate, label, pct_sign

ABA_OOD_TARGET = 0.90  # ABA's task success on every OOD condition (fraction)
FEEDBACK_MAX_FRACTION = 0.05  # feedback requests per control step, at most
VANILLA_ID_TARGET = 0.90  # the policy's own success on every ID condition (fraction) ...
VANILLA_ID_LOWER_BOUND = 0.80  # ... with the lower Wilson 95 % bound at least this ...
VANILLA_ID_MIN_ROLLOUTS = 50  # ... over at least this many rollouts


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


def _at_least_vanilla(d: Data, a: str) -> Check:
    bad, compared = [], 0
    for t in d.tasks:
        for c in d.conditions[t]:
            ka, na = d.rate(d.cells.get((t, c, a), []))
            kv, nv = d.rate(d.cells.get((t, c, VANILLA), []))
            if na == 0 or nv == 0:
                continue
            compared += 1
            if ka / na < kv / nv:
                overlap = wilson(ka, na)[1] >= wilson(kv, nv)[0]
                bad.append(f"{t} / {c}: {label(a)} {fmt_rate(ka, na, True)} < Vanilla {fmt_rate(kv, nv, True)}; "
                           + ("the intervals overlap" if overlap else "the intervals do not overlap"))
    return Check(f"{label(a)} ≥ Vanilla on every condition (task success)", None if compared == 0 else not bad, bad)


def vanilla_id_check(d: Data) -> Check:
    """Vanilla ≥ the target on every ID condition, over enough rollouts, with the lower bound too."""
    bad, seen = [], 0
    for t in d.tasks:
        for c in d.conditions[t]:
            if d.group_of[(t, c)] != "ID":
                continue
            k, n = d.rate(d.cells.get((t, c, VANILLA), []))
            if n == 0:
                continue
            seen += 1
            lo, _ = wilson(k, n)
            short = [why for cond, why in (
                (n < VANILLA_ID_MIN_ROLLOUTS, f"only {n} rollouts"),
                (k / n < VANILLA_ID_TARGET, f"{100 * (VANILLA_ID_TARGET - k / n):.0f} points under the target"),
                (lo < VANILLA_ID_LOWER_BOUND, f"lower bound {100 * lo:.0f} % < {100 * VANILLA_ID_LOWER_BOUND:.0f} %"),
            ) if cond]
            if short:
                bad.append(f"{t} / {c}: {fmt_rate(k, n, True)}: {'; '.join(short)}")
    return Check(f"Vanilla ≥ {100 * VANILLA_ID_TARGET:.0f} % on every ID condition over ≥ {VANILLA_ID_MIN_ROLLOUTS} "
                 f"rollouts, lower Wilson bound ≥ {100 * VANILLA_ID_LOWER_BOUND:.0f} %", None if seen == 0 else not bad,
                 bad)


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
                bad.append(f"{t} / {c}: {fmt_rate(k, n, True)}, {100 * (ABA_OOD_TARGET - k / n):.0f} points under")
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
    """The policy's ID check (when Vanilla ran), then the four checks of every ABA method in the
    records, in registry order."""
    policy = [vanilla_id_check(d)] if VANILLA in d.variants else []
    return policy + [check(d, a) for a in ABA_METHODS if a in d.variants
                     for check in (_at_least_baselines, _at_least_vanilla, _ood_target, _feedback_budget)]
