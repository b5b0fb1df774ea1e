"""The CSV tables: one row per table cell, rates in % with Wilson 95 % intervals.

Each ``*_rows`` function returns the rows of one CSV (dicts keyed by its :data:`CSV_FIELDS`);
:func:`write_tables` writes them all. Floats are rounded to 4 decimals, nan is an empty field.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

from aba_domain.methods import ABA_METHODS, SHADOW_BASELINES
from aba_lab.report.paper import PAPER
from aba_lab.report.records import Data, Rollout
from aba_lab.report.stats import mean_se, wilson

RATE_FIELDS = ("n", "successes", "rate_pct", "ci_low_pct", "ci_high_pct")
PRECISION_BINS = (0.0, 0.2, 0.4, 0.6, 0.8, 1.0)  # retrieval precision bins; the last one is closed


def write_csv(path: Path, fields: Sequence[str], rows: Iterable[dict[str, Any]]) -> None:
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(fields))
        w.writeheader()
        for row in rows:
            w.writerow({k: (round(v, 4) if isinstance(v, float) and not math.isnan(v) else
                            ("" if isinstance(v, float) else v)) for k, v in row.items()})


def rate_row(k: int, n: int) -> dict[str, Any]:
    lo, hi = wilson(k, n)
    return {"n": n, "successes": k, "rate_pct": 100 * k / n if n else math.nan,
            "ci_low_pct": 100 * lo, "ci_high_pct": 100 * hi}


def success_rows(d: Data) -> list[dict[str, Any]]:
    rows = []
    for t in d.tasks:
        for c in d.conditions[t]:
            for v in d.variants:
                rs = d.cells.get((t, c, v))
                if rs:
                    rows.append({"task": t, "condition": c, "group": d.group_of[(t, c)], "variant": v,
                                 **rate_row(*d.rate(rs))})
    return rows


def subgoal_rows(d: Data) -> list[dict[str, Any]]:
    rows = []
    for t in d.tasks:
        for sg in d.subgoals[t]:
            for c in d.conditions[t]:
                for v in d.variants:
                    rs = d.cells.get((t, c, v))
                    if rs:
                        rows.append({"task": t, "subgoal": sg, "subgoal_name": d.subgoal_names[t].get(sg, ""),
                                     "condition": c, "group": d.group_of[(t, c)], "variant": v,
                                     **rate_row(*d.rate(rs, sg))})
    return rows


def group_rows(d: Data) -> list[dict[str, Any]]:
    rows = []
    for t in d.tasks:
        for g in d.groups:
            for v in d.variants:
                rs = d.group_cells.get((t, g, v))
                if rs:
                    conds = sorted({r.condition for r in rs}, key=d.conditions[t].index)
                    rows.append({"task": t, "group": g, "variant": v, "conditions": " ".join(conds),
                                 **rate_row(*d.rate(rs))})
    return rows


def feedback_rows(d: Data) -> list[dict[str, Any]]:
    """ABA's feedback requests per condition: per rollout (mean, se) and as % of control steps."""
    rows = []
    for t in d.tasks:
        for c in d.conditions[t]:
            for v in d.variants:
                if v not in ABA_METHODS:
                    continue
                rs = d.cells.get((t, c, v))
                if not rs:
                    continue
                m, se = mean_se([r.feedback for r in rs])
                requests, steps = sum(r.feedback for r in rs), sum(r.steps for r in rs)
                paper = PAPER["feedback"].get((t, c), (math.nan, math.nan))
                rows.append({"task": t, "condition": c, "group": d.group_of[(t, c)], "variant": v, "n": len(rs),
                             "requests_mean": m, "requests_se": se, "requests_total": requests, "steps_total": steps,
                             "pct_of_steps": 100 * requests / steps if steps else math.nan,
                             "paper_requests_mean": paper[0], "paper_requests_se": paper[1]})
    return rows


def retrieval_rows(d: Data) -> list[dict[str, Any]]:
    """One row per baseline rollout (those with no ABA set anywhere have an empty precision)."""
    rows = []
    for r in d.rolls:
        if r.variant not in SHADOW_BASELINES:
            continue
        rows.append({"key": r.raw.get("key", ""), "task": r.task, "condition": r.condition, "group": r.group,
                     "variant": r.variant, "seed": r.seed, "retrieval_steps": len(r.raw.get("retrievals") or []),
                     "steps_with_aba_set": r.precision_steps,
                     "precision": math.nan if r.precision is None else r.precision, "success": int(r.success)})
    return rows


def bin_index(p: float) -> int:
    """The :data:`PRECISION_BINS` bin of a precision in [0, 1]."""
    for i in range(len(PRECISION_BINS) - 1):
        if p < PRECISION_BINS[i + 1]:
            return i
    return len(PRECISION_BINS) - 2


def bin_label(i: int) -> str:
    lo, hi = PRECISION_BINS[i], PRECISION_BINS[i + 1]
    return f"[{lo:.1f}, {hi:.1f}{']' if i == len(PRECISION_BINS) - 2 else ')'}"


def retrieval_scopes(d: Data) -> list[tuple[str, Callable[[Rollout], bool]]]:
    """The rollout subsets of the retrieval analysis: all, per task, and the paper's scope."""
    scopes: list[tuple[str, Callable[[Rollout], bool]]] = [("all tasks and conditions", lambda r: True)]
    scopes += [(t, lambda r, t=t: r.task == t) for t in d.tasks]
    if "object-in-cup" in d.tasks:  # the paper's Fig. 6 uses only these
        scopes.append(("object-in-cup, ID + OOD background (the paper's scope)",
                       lambda r: r.task == "object-in-cup" and r.group in ("ID", "OOD background")))
    return scopes


def retrieval_bin_rows(d: Data) -> list[dict[str, Any]]:
    rows = []
    for scope, pred in retrieval_scopes(d):
        for v in d.variants:
            if v not in SHADOW_BASELINES:
                continue
            rs = [r for r in d.rolls if r.variant == v and r.precision is not None and pred(r)]
            for i in range(len(PRECISION_BINS) - 1):
                b = [r for r in rs if bin_index(r.precision) == i]
                rows.append({"scope": scope, "variant": v, "precision_bin": bin_label(i),
                             **rate_row(sum(r.success for r in b), len(b))})
    return rows


#: table name → (its CSV's columns, its rows); the CSV is ``<name>.csv``
CSV_FIELDS: dict[str, tuple[tuple[str, ...], Callable[[Data], list[dict[str, Any]]]]] = {
    "success": (("task", "condition", "group", "variant", *RATE_FIELDS), success_rows),
    "subgoals": (("task", "subgoal", "subgoal_name", "condition", "group", "variant", *RATE_FIELDS), subgoal_rows),
    "groups": (("task", "group", "variant", "conditions", *RATE_FIELDS), group_rows),
    "feedback": (("task", "condition", "group", "variant", "n", "requests_mean", "requests_se", "requests_total",
                  "steps_total", "pct_of_steps", "paper_requests_mean", "paper_requests_se"), feedback_rows),
    "retrieval": (("key", "task", "condition", "group", "variant", "seed", "retrieval_steps", "steps_with_aba_set",
                   "precision", "success"), retrieval_rows),
    "retrieval-bins": (("scope", "variant", "precision_bin", *RATE_FIELDS), retrieval_bin_rows),
}


def write_tables(d: Data, figures: Path) -> dict[str, list[dict[str, Any]]]:
    """Write every CSV into ``figures``; returns the rows by table name."""
    out = {}
    for name, (fields, rows_of) in CSV_FIELDS.items():
        out[name] = rows_of(d)
        write_csv(figures / f"{name}.csv", fields, out[name])
    return out
