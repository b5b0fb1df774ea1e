"""``aba eval --report``: RESULTS.md, CSV tables and PNG plots, generated from the rollout records.

Input: the records of :mod:`aba.app.evaluate` (``records.jsonl``; one dict per rollout: the
:class:`aba.app.rollout.EpisodeRecord` fields plus ``key``, ``group``, ``variant``, ``worker``).
Every number in the report is computed from them; the only typed-in numbers are the paper's
real-robot results in :data:`PAPER`, shown next to the measured ones.

Output, one CSV + PNG per figure of the paper's evaluation (into ``figures``):

* ``success.csv`` — task success per task, condition and variant (the main table);
* ``subgoals.csv`` + ``subgoals-<task>.png`` — sub-goal success per condition and variant, a panel
  per sub-goal (and one for the task), grouped bars, Wilson 95 % intervals;
* ``groups.csv`` + ``groups.png`` — task success pooled per condition group (ID, OOD background,
  OOD object) per task and variant, Wilson 95 % intervals;
* ``feedback.csv`` + ``feedback.png`` — expert feedback requests per rollout (mean ± standard
  error) of the ABA variants per condition, and as % of control steps;
* ``retrieval.csv`` (one row per baseline rollout) + ``retrieval-bins.csv`` + ``retrieval.png`` —
  precision of each baseline's retrieved set against ABA's set for the same observation
  (``|traj ∩ aba| / |aba|`` by trajectory id per OOD step, averaged over the rollout's steps that
  have ABA's set) versus rollout success.

and ``results_md`` (RESULTS.md): provenance, the tables, the figures (relative links), checks
computed from the data, and a discussion generated from the measured numbers.

The report is robust to partial evaluations: a missing variant, condition or task, or records
without the baselines' shadow lists (``retrievals[].aba``), leave blanks and notes, not errors.
"""

from __future__ import annotations

import csv
import datetime
import math
import os
import platform
import re
import subprocess
import sys
from collections import defaultdict
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

VARIANTS = ("vanilla", "policy-embed", "dino-embed", "aba", "aba-cv")
BASELINES = ("vanilla", "policy-embed", "dino-embed")
SHADOW_BASELINES = ("policy-embed", "dino-embed")  # the baselines that record ABA's set (retrieval analysis)
ABA_VARIANTS = ("aba", "aba-cv")
GROUPS = ("ID", "OOD background", "OOD object")
TASK_ORDER = ("sweep-trash", "object-in-cup")
LABELS = {
    "vanilla": "Vanilla",
    "policy-embed": "PolicyEmbed",
    "dino-embed": "DINOEmbed (EfficientNet-Lite0 stand-in)",
    "aba": "ABA",
    "aba-cv": "ABA-cv",
}
DESCRIPTIONS = {
    "vanilla": "the diffusion policy, no intervention",
    "policy-embed": "intervention with ID observations retrieved by cosine similarity of the policy embedding E(o), no expert",
    "dino-embed": "intervention with ID observations retrieved by cosine similarity of frozen ImageNet "
                  "EfficientNet-Lite0 features — a stand-in for DINOv2, whose weights cannot be downloaded here; no expert",
    "aba": "Adapting by Analogy, segmentation of the OOD scene from the simulator",
    "aba-cv": "Adapting by Analogy, the OOD scene segmented from RGB alone (OpenCV)",
}
COLORS = {"vanilla": "#8c8c8c", "policy-embed": "#e0a040", "dino-embed": "#b070c0", "aba": "#2a7fd4", "aba-cv": "#50b0a0"}
Z95 = 1.959963984540054
PRECISION_BINS = (0.0, 0.2, 0.4, 0.6, 0.8, 1.0)
VANILLA_EASY = 0.5  # discussion: Vanilla "already succeeds" on a novel object at this rate or above
TOLERANCE_PTS = 15.0  # |measured − paper| within this many points counts as "agrees" in the discussion
ABA_OOD_TARGET = 0.80  # check: ABA success on every OOD condition
FEEDBACK_MAX_FRACTION = 0.10  # check: feedback requests ≤ 10 % of control steps

# The paper's real-robot numbers (Franka Research 3, 10 rollouts per condition and method), as
# summarised in ../shared/notes/method-notes.md ("Headline numbers to compare against") from the
# paper's Sec. 5 (../shared/seed/adapting-by-analogy.tex). Percentage points / rates in %.
PAPER: dict[str, Any] = {
    # ABA − Vanilla task success, averaged per condition group (points)
    "aba_over_vanilla": {
        ("sweep-trash", "ID"): 15.0, ("object-in-cup", "ID"): 25.0,
        ("sweep-trash", "OOD background"): 20.0, ("object-in-cup", "OOD background"): 90.0,
        ("sweep-trash", "OOD object"): 76.0, ("object-in-cup", "OOD object"): 76.0,
    },
    "approx": {("sweep-trash", "OOD object"), ("object-in-cup", "OOD object")},  # "≈ +76 on both tasks"
    # baselines' task success on OOD objects (%)
    "baseline_ood_object": {
        ("sweep-trash", "dino-embed"): 36.7, ("sweep-trash", "policy-embed"): 33.3,
        ("object-in-cup", "dino-embed"): 0.0, ("object-in-cup", "policy-embed"): 0.0,
    },
    # ABA's feedback requests per rollout, mean ± standard error
    "feedback": {
        ("sweep-trash", "paper"): (3.8, 1.66), ("sweep-trash", "paper-bg"): (4.5, 1.2),
        ("sweep-trash", "doritos"): (5.2, 1.16),
        ("object-in-cup", "pen"): (2.1, 0.7), ("object-in-cup", "marker"): (1.3, 1.0),
        ("object-in-cup", "pen-bg"): (4.3, 1.73), ("object-in-cup", "battery"): (3.4, 1.62),
    },
    "feedback_pct_steps": {("sweep-trash", "doritos"): 6.0},  # "≈ 6 % of the rollout" (80 steps)
    # the paper's Sec. 5.1: Vanilla "was robust to the novel background" on sweep-trash, "completely
    # degraded" on object-in-cup
    "vanilla_robust_to_background": {"sweep-trash": True, "object-in-cup": False},
}
CAVEATS = (
    "These are simulation results, not a reproduction of the paper's real-robot study. The robot is a "
    "simulated Franka Panda in MuJoCo (contact physics, no welds) rather than a Franka Research 3 with a UMI "
    "gripper; the demonstrations are scripted, not teleoperated, so the ID data are cleaner and less "
    "multi-modal than human demonstrations; the expert is an oracle that answers every feedback request "
    "from a fixed correspondence table (services/expert/correspondences.toml), instead of a human typing "
    "descriptions; DINOEmbed uses an "
    "ImageNet EfficientNet-Lite0 backbone as a stand-in for DINOv2 (no DINOv2 weights can be downloaded "
    "here), so its numbers say nothing about DINOv2's dense-correspondence ability; and segmentation comes "
    "either from the simulator (ABA: exact masks and labels, the role Grounded Segment Anything plays in the "
    "paper) or from RGB alone with OpenCV (ABA-cv), neither of which is the paper's open-vocabulary "
    "segmenter. The objects are composites of a few primitive shapes with flat colours, so an OOD object can "
    "be visually much closer to (or further from) its functional twin than a real object is."
)


# --------------------------------------------------------------------------------------------- statistics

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


# --------------------------------------------------------------------------------------------- records

@dataclass
class Rollout:
    task: str
    condition: str
    group: str
    variant: str
    seed: int
    success: bool
    subgoals: dict[str, bool]
    steps: int
    feedback: int
    precision: float | None
    precision_steps: int
    raw: dict[str, Any] = field(repr=False)


def _variant(rec: dict[str, Any]) -> str:
    if rec.get("variant"):
        return str(rec["variant"])
    method = str(rec.get("method", "?"))
    return "aba-cv" if method == "aba" and rec.get("backend") == "cv" else method


def _catalog_info() -> tuple[dict[str, list[str]], Any]:
    """Each task's conditions in catalogue order (for ordering), and the catalogue (for missing groups)."""
    try:
        from aba.domain.catalog import TASKS, load_catalog

        cat = load_catalog([])
        return {t: [c.name for c in cat.conditions_for(t)] for t in TASKS}, cat
    except Exception:  # the report never depends on the simulator package being importable
        return {}, None


def _group_of(rec: dict[str, Any], cat: Any) -> str:
    if rec.get("group"):
        return str(rec["group"])
    if cat is not None:
        try:
            from .evaluate import condition_group

            return condition_group(cat, rec["task"], rec["condition"])
        except Exception:
            pass
    return "unknown"


def _normalise(records: Sequence[dict[str, Any]], cat: Any) -> list[Rollout]:
    out = []
    for rec in records:
        prec, nprec = retrieval_precision(rec.get("retrievals") or [])
        out.append(Rollout(
            task=str(rec.get("task", "?")), condition=str(rec.get("condition", "?")), group=_group_of(rec, cat),
            variant=_variant(rec), seed=int(rec.get("seed", 0)), success=bool(rec.get("success", False)),
            subgoals={str(k): bool(v) for k, v in (rec.get("subgoals") or {}).items()},
            steps=int(rec.get("steps", 0) or 0), feedback=int(rec.get("feedback_requests", 0) or 0),
            precision=prec, precision_steps=nprec, raw=rec))
    return out


class Data:
    """The rollouts indexed for the tables: orders of tasks, conditions, variants, sub-goals."""

    def __init__(self, records: Sequence[dict[str, Any]]):
        catalog_order, cat = _catalog_info()
        self.rolls = _normalise(records, cat)
        tasks_seen = list(dict.fromkeys(r.task for r in self.rolls))
        self.tasks = [t for t in TASK_ORDER if t in tasks_seen] + [t for t in tasks_seen if t not in TASK_ORDER]
        seen_v = set(r.variant for r in self.rolls)
        self.variants = [v for v in VARIANTS if v in seen_v] + sorted(seen_v - set(VARIANTS))
        self.groups = [g for g in GROUPS if any(r.group == g for r in self.rolls)] + sorted(
            {r.group for r in self.rolls} - set(GROUPS))
        self.conditions: dict[str, list[str]] = {}
        self.group_of: dict[tuple[str, str], str] = {}
        self.subgoals: dict[str, list[str]] = {}
        self.subgoal_names: dict[str, dict[str, str]] = {}
        for t in self.tasks:
            rs = [r for r in self.rolls if r.task == t]
            for r in rs:
                self.group_of.setdefault((t, r.condition), r.group)
            appearance = list(dict.fromkeys(r.condition for r in rs))
            order = catalog_order.get(t, [])

            def key(c: str, order: list[str] = order, appearance: list[str] = appearance, t: str = t) -> tuple:
                g = self.group_of[(t, c)]
                return (self.groups.index(g), order.index(c) if c in order else len(order), appearance.index(c))

            self.conditions[t] = sorted(appearance, key=key)
            self.subgoals[t] = sorted({k for r in rs for k in r.subgoals})
            names: dict[str, str] = {}
            for r in rs:
                for k, v in (r.raw.get("subgoal_names") or {}).items():
                    names.setdefault(str(k), str(v))
            self.subgoal_names[t] = names
        self.cells: dict[tuple, list[Rollout]] = defaultdict(list)  # (task, condition, variant)
        self.group_cells: dict[tuple, list[Rollout]] = defaultdict(list)  # (task, group, variant)
        for r in self.rolls:
            self.cells[(r.task, r.condition, r.variant)].append(r)
            self.group_cells[(r.task, r.group, r.variant)].append(r)

    def rate(self, rolls: Sequence[Rollout], subgoal: str | None = None) -> tuple[int, int]:
        if subgoal is None:
            return sum(r.success for r in rolls), len(rolls)
        return sum(r.subgoals.get(subgoal, False) for r in rolls), len(rolls)

    def group_rate(self, task: str, group: str, variant: str) -> float | None:
        k, n = self.rate(self.group_cells.get((task, group, variant), []))
        return k / n if n else None

    def condition_rate(self, task: str, cond: str, variant: str) -> float | None:
        k, n = self.rate(self.cells.get((task, cond, variant), []))
        return k / n if n else None

    def sg_label(self, task: str, sg: str) -> str:
        name = self.subgoal_names[task].get(sg)
        return f"{sg} {name}" if name else sg


# --------------------------------------------------------------------------------------------- formatting

def _pct(x: float | None, digits: int = 0) -> str:
    return "—" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{100 * x:.{digits}f}"


def fmt_rate(k: int, n: int, with_counts: bool = False) -> str:
    """``"80 % [49–94]"`` (Wilson 95 %), ``"—"`` for an empty cell; optionally with ``(k/n)``."""
    if n == 0:
        return "—"
    lo, hi = wilson(k, n)
    s = f"{100 * k / n:.0f} % [{100 * lo:.0f}–{100 * hi:.0f}]"
    return f"{s} ({k}/{n})" if with_counts else s


def _signed(x: float | None, approx: bool = False) -> str:
    if x is None:
        return "—"
    return f"{'≈ ' if approx else ''}{x:+.0f}"


def _table(header: Sequence[str], rows: Sequence[Sequence[str]], align: Sequence[str] | None = None) -> str:
    align = align or ["l"] + ["r"] * (len(header) - 1)
    sep = ["---:" if a == "r" else (":---:" if a == "c" else "---") for a in align]
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(sep) + "|"]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def _write_csv(path: Path, fields: Sequence[str], rows: Iterable[dict[str, Any]]) -> None:
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(fields))
        w.writeheader()
        for row in rows:
            w.writerow({k: (round(v, 4) if isinstance(v, float) and not math.isnan(v) else
                            ("" if isinstance(v, float) else v)) for k, v in row.items()})


def _rate_row(k: int, n: int) -> dict[str, Any]:
    lo, hi = wilson(k, n)
    return {"n": n, "successes": k, "rate_pct": 100 * k / n if n else math.nan,
            "ci_low_pct": 100 * lo, "ci_high_pct": 100 * hi}


RATE_FIELDS = ("n", "successes", "rate_pct", "ci_low_pct", "ci_high_pct")


# --------------------------------------------------------------------------------------------- tables (CSV)

def success_rows(d: Data) -> list[dict[str, Any]]:
    rows = []
    for t in d.tasks:
        for c in d.conditions[t]:
            for v in d.variants:
                rs = d.cells.get((t, c, v))
                if rs:
                    rows.append({"task": t, "condition": c, "group": d.group_of[(t, c)], "variant": v,
                                 **_rate_row(*d.rate(rs))})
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
                                     **_rate_row(*d.rate(rs, sg))})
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
                                 **_rate_row(*d.rate(rs))})
    return rows


def feedback_rows(d: Data) -> list[dict[str, Any]]:
    rows = []
    for t in d.tasks:
        for c in d.conditions[t]:
            for v in d.variants:
                if v not in ABA_VARIANTS:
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


def _bin_index(p: float) -> int:
    for i in range(len(PRECISION_BINS) - 1):
        if p < PRECISION_BINS[i + 1]:
            return i
    return len(PRECISION_BINS) - 2


def _bin_label(i: int) -> str:
    lo, hi = PRECISION_BINS[i], PRECISION_BINS[i + 1]
    return f"[{lo:.1f}, {hi:.1f}{']' if i == len(PRECISION_BINS) - 2 else ')'}"


def _retrieval_scopes(d: Data) -> list[tuple[str, Any]]:
    scopes: list[tuple[str, Any]] = [("all tasks and conditions", lambda r: True)]
    scopes += [(t, lambda r, t=t: r.task == t) for t in d.tasks]
    if "object-in-cup" in d.tasks:  # the paper's Fig. 6 uses only these
        scopes.append(("object-in-cup, ID + OOD background (the paper's scope)",
                       lambda r: r.task == "object-in-cup" and r.group in ("ID", "OOD background")))
    return scopes


def retrieval_bin_rows(d: Data) -> list[dict[str, Any]]:
    rows = []
    for scope, pred in _retrieval_scopes(d):
        for v in d.variants:
            if v not in SHADOW_BASELINES:
                continue
            rs = [r for r in d.rolls if r.variant == v and r.precision is not None and pred(r)]
            for i in range(len(PRECISION_BINS) - 1):
                b = [r for r in rs if _bin_index(r.precision) == i]
                rows.append({"scope": scope, "variant": v, "precision_bin": _bin_label(i),
                             **_rate_row(sum(r.success for r in b), len(b))})
    return rows


# --------------------------------------------------------------------------------------------- plots

def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _short(group: str) -> str:
    return {"OOD background": "OOD bg", "OOD object": "OOD obj"}.get(group, group)


def _yerr(k: int, n: int) -> tuple[float, float]:
    if n == 0:
        return 0.0, 0.0
    lo, hi = wilson(k, n)
    p = k / n
    return max(0.0, 100 * (p - lo)), max(0.0, 100 * (hi - p))


def _bars(ax: Any, d: Data, xs: Sequence[str], cell: Any, variants: Sequence[str]) -> None:
    """Grouped bars: one group per x, one bar per variant; cell(x, v) → (k, n)."""
    width = 0.8 / max(1, len(variants))
    for j, v in enumerate(variants):
        hs, errs, pos = [], ([], []), []
        for i, x in enumerate(xs):
            k, n = cell(x, v)
            if n == 0:
                continue
            pos.append(i - 0.4 + width * (j + 0.5))
            hs.append(100 * k / n)
            lo, hi = _yerr(k, n)
            errs[0].append(lo)
            errs[1].append(hi)
        if pos:
            ax.bar(pos, hs, width * 0.92, yerr=errs, color=COLORS.get(v), label=LABELS.get(v, v),
                   error_kw={"elinewidth": 0.8, "capsize": 1.5, "ecolor": "#333333"})
    ax.set_xticks(range(len(xs)))
    ax.set_xlim(-0.6, len(xs) - 0.4)
    ax.set_ylim(0, 105)
    ax.grid(axis="y", alpha=0.3)
    ax.set_axisbelow(True)


def _group_separators(ax: Any, d: Data, task: str) -> None:
    conds = d.conditions[task]
    prev = None
    for i, c in enumerate(conds):
        g = d.group_of[(task, c)]
        if prev is not None and g != prev:
            ax.axvline(i - 0.5, color="#999999", lw=0.8, ls="--")
        prev = g


def _legend(fig: Any, axes: Sequence[Any], ncol: int = 5, loc: str = "outside lower center") -> None:
    """One legend for the figure (a constrained-layout figure: it gets its own space), unique labels."""
    handles: dict[str, Any] = {}
    for ax in axes:
        for h, lab in zip(*ax.get_legend_handles_labels(), strict=True):
            handles.setdefault(lab, h)
    if handles:
        fig.legend(list(handles.values()), list(handles), loc=loc, ncol=min(ncol, len(handles)), frameon=False,
                   fontsize=8)


def plot_subgoals(d: Data, task: str, path: Path) -> None:
    plt = _plt()
    conds = d.conditions[task]
    panels: list[str | None] = [*d.subgoals[task], None]  # None: the task (every sub-goal)
    width = max(8.0, 0.16 * len(conds) * len(d.variants) + 2.5)
    fig, axes = plt.subplots(len(panels), 1, figsize=(width, 2.3 * len(panels) + 0.9), squeeze=False,
                             layout="constrained")
    axes = axes[:, 0]
    for ax, sg in zip(axes, panels, strict=True):
        _bars(ax, d, conds, lambda c, v, sg=sg: d.rate(d.cells.get((task, c, v), []), sg), d.variants)
        _group_separators(ax, d, task)
        ax.set_ylabel("success %")
        ax.set_title(f"sub-goal {d.sg_label(task, sg)}" if sg else "task success (every sub-goal)", fontsize=9,
                     loc="left")
        ax.set_xticklabels([])
    axes[-1].set_xticklabels([f"{c}\n({_short(d.group_of[(task, c)])})" for c in conds], fontsize=8)
    fig.suptitle(f"{task}: sub-goal success per condition (bars: success %, whiskers: Wilson 95 % CI)", fontsize=10)
    _legend(fig, axes)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_groups(d: Data, path: Path) -> None:
    plt = _plt()
    fig, axes = plt.subplots(1, len(d.tasks), figsize=(5.2 * len(d.tasks), 3.8), squeeze=False, layout="constrained")
    axes = axes[0]
    for ax, t in zip(axes, d.tasks, strict=True):
        groups = [g for g in d.groups if any(d.group_cells.get((t, g, v)) for v in d.variants)]
        _bars(ax, d, groups, lambda g, v, t=t: d.rate(d.group_cells.get((t, g, v), [])), d.variants)
        ax.set_xticklabels(groups, fontsize=8)
        ax.set_title(t, fontsize=10)
        ax.set_ylabel("task success %")
    fig.suptitle("task success per condition group (rollouts pooled; Wilson 95 % CI)", fontsize=10)
    _legend(fig, axes, ncol=3)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_feedback(d: Data, rows: list[dict[str, Any]], path: Path) -> None:
    plt = _plt()
    variants = [v for v in d.variants if v in ABA_VARIANTS]
    tasks = [t for t in d.tasks if any(r["task"] == t for r in rows)]
    widths = [max(3.5, 0.3 * len(d.conditions[t]) * (len(variants) + 1) + 1.2) for t in tasks]
    fig, axes = plt.subplots(2, len(tasks), figsize=(sum(widths), 5.6), squeeze=False,
                             gridspec_kw={"width_ratios": widths}, layout="constrained")
    by = {(r["task"], r["condition"], r["variant"]): r for r in rows}
    for col, t in enumerate(tasks):
        conds = [c for c in d.conditions[t] if any((t, c, v) in by for v in variants)]
        width = 0.8 / (len(variants) + 1)
        for j, v in enumerate(variants):
            pos, m, se, pct = [], [], [], []
            for i, c in enumerate(conds):
                r = by.get((t, c, v))
                if r is None:
                    continue
                pos.append(i - 0.4 + width * (j + 0.5))
                m.append(r["requests_mean"])
                se.append(0.0 if math.isnan(r["requests_se"]) else r["requests_se"])
                pct.append(r["pct_of_steps"])
            axes[0, col].bar(pos, m, width * 0.92, yerr=se, color=COLORS.get(v), label=f"{LABELS.get(v, v)} (measured)",
                             error_kw={"elinewidth": 0.8, "capsize": 2})
            axes[1, col].bar(pos, pct, width * 0.92, color=COLORS.get(v), label=f"{LABELS.get(v, v)} (measured)")
        ppos, pm, pse = [], [], []
        for i, c in enumerate(conds):
            if (t, c) in PAPER["feedback"]:
                ppos.append(i - 0.4 + width * (len(variants) + 0.5))
                pm.append(PAPER["feedback"][(t, c)][0])
                pse.append(PAPER["feedback"][(t, c)][1])
        if ppos:
            axes[0, col].bar(ppos, pm, width * 0.92, yerr=pse, color="white", edgecolor="black", hatch="//",
                             label="paper, real robot", error_kw={"elinewidth": 0.8, "capsize": 2})
        axes[1, col].axhline(100 * FEEDBACK_MAX_FRACTION, color="#c03030", lw=0.8, ls="--",
                             label=f"{100 * FEEDBACK_MAX_FRACTION:.0f} % of steps")
        for ax in axes[:, col]:
            ax.set_xticks(range(len(conds)))
            ax.set_xlim(-0.6, len(conds) - 0.4)
            ax.grid(axis="y", alpha=0.3)
            ax.set_axisbelow(True)
            _group_separators_subset(ax, d, t, conds)
        axes[0, col].set_xticklabels([])
        axes[1, col].set_xticklabels([f"{c}\n({_short(d.group_of[(t, c)])})" for c in conds], fontsize=7)
        axes[0, col].set_title(t, fontsize=10)
        axes[0, col].set_ylabel("requests per rollout\n(mean ± s.e.)", fontsize=8)
        axes[1, col].set_ylabel("requests, % of steps", fontsize=8)
    fig.suptitle("expert feedback requests of ABA per condition", fontsize=10)
    _legend(fig, list(axes.flat), ncol=2)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _group_separators_subset(ax: Any, d: Data, task: str, conds: Sequence[str]) -> None:
    for i in range(1, len(conds)):
        if d.group_of[(task, conds[i])] != d.group_of[(task, conds[i - 1])]:
            ax.axvline(i - 0.5, color="#999999", lw=0.8, ls="--")


def plot_retrieval(d: Data, path: Path) -> None:
    import numpy as np

    plt = _plt()
    variants = [v for v in d.variants if v in SHADOW_BASELINES]
    fig, axes = plt.subplots(1, len(variants), figsize=(5.4 * len(variants), 4.6), squeeze=False, layout="constrained")
    rng = np.random.default_rng(0)
    markers = {"ID": "o", "OOD background": "s", "OOD object": "^"}
    task_colors = dict(zip(d.tasks, ["#2a7fd4", "#d4572a", "#3a9a3a", "#9a3a9a"], strict=False))
    for ax, v in zip(axes[0], variants, strict=True):
        rs = [r for r in d.rolls if r.variant == v and r.precision is not None]
        for t in d.tasks:
            for g in d.groups:
                pts = [r for r in rs if r.task == t and r.group == g]
                if not pts:
                    continue
                x = np.array([r.precision for r in pts]) + rng.uniform(-0.015, 0.015, len(pts))
                y = np.array([float(r.success) for r in pts]) * 100 + rng.uniform(-6, 6, len(pts))
                ax.scatter(x, y, s=14, alpha=0.55, marker=markers.get(g, "x"), color=task_colors.get(t),
                           label=f"{t}, {g}", linewidths=0)
        centres, rates, errs = [], [], ([], [])
        for i in range(len(PRECISION_BINS) - 1):
            b = [r for r in rs if _bin_index(r.precision) == i]
            if not b:
                continue
            k = sum(r.success for r in b)
            centres.append((PRECISION_BINS[i] + PRECISION_BINS[i + 1]) / 2)
            rates.append(100 * k / len(b))
            lo, hi = _yerr(k, len(b))
            errs[0].append(lo)
            errs[1].append(hi)
        if centres:
            ax.errorbar(centres, rates, yerr=errs, color="black", marker="D", ms=4, lw=1.2, capsize=3,
                        label="success rate per precision bin (Wilson 95 % CI)")
        ax.set_title(f"{LABELS.get(v, v)} (n = {len(rs)} rollouts)", fontsize=9)
        ax.set_xlabel("precision of the retrieved set against ABA's (mean over OOD steps)", fontsize=8)
        ax.set_ylabel("rollout success % (points: 0/100, jittered)", fontsize=8)
        ax.set_xlim(-0.05, 1.05)
        ax.set_ylim(-12, 112)
        ax.grid(alpha=0.3)
        if not rs:
            ax.text(0.5, 50, "no rollouts with ABA's shadow retrievals", ha="center", fontsize=8)
    fig.suptitle("retrieval overlap with ABA vs rollout success (a point per rollout)", fontsize=10)
    _legend(fig, list(axes.flat), ncol=3)
    fig.savefig(path, dpi=110)
    plt.close(fig)


# --------------------------------------------------------------------------------------------- provenance

def _git(args: Sequence[str], cwd: Path) -> str | None:
    try:
        out = subprocess.run(["git", *args], cwd=cwd, capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() if out.returncode == 0 else None


def provenance() -> dict[str, str]:
    """Git commit and tree state of this code, the machine and the date."""
    from importlib import metadata

    root = Path(__file__).resolve().parents[1]
    commit = _git(["rev-parse", "--short", "HEAD"], root)
    status = _git(["status", "--porcelain", "--untracked-files=no"], root)
    if commit is None:
        git = "unknown (not a git checkout)"
    elif status:
        git = f"`{commit}`, working tree dirty ({len(status.splitlines())} modified tracked file(s))"
    else:
        git = f"`{commit}`, working tree clean"
    try:
        torch = metadata.version("torch")
    except metadata.PackageNotFoundError:
        torch = "not installed"
    return {
        "git": git,
        "machine": f"{os.cpu_count()} CPU cores, {platform.platform()}, Python {platform.python_version()}, torch {torch}",
        "date": datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC"),
    }


# --------------------------------------------------------------------------------------------- checks & discussion

@dataclass
class Check:
    name: str
    ok: bool | None  # None: not evaluated (no data)
    details: list[str]


def _r(x: float | None) -> str:
    return "—" if x is None else f"{100 * x:.0f} %"


def compute_checks(d: Data) -> list[Check]:
    checks = []
    for a in (v for v in ABA_VARIANTS if v in d.variants):
        la = LABELS[a]
        # 1. ABA ≥ every baseline on every condition group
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
                        bad.append(f"{t} / {g}: {la} {_r(ra)} ({ka}/{na}) < {LABELS[b]} {_r(rb)} ({kb}/{nb}); {why}")
        checks.append(Check(f"{la} ≥ every baseline on every condition group (task success)",
                            None if compared == 0 else not bad, bad))
        # 2. ABA ≥ 80 % on every OOD condition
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
        checks.append(Check(f"{la} ≥ {100 * ABA_OOD_TARGET:.0f} % task success on every OOD condition",
                            None if seen == 0 else not bad, bad))
        # 3. feedback ≤ 10 % of control steps, per condition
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
        checks.append(Check(f"{la}: feedback requests ≤ {100 * FEEDBACK_MAX_FRACTION:.0f} % of control steps on "
                            "every condition", None if seen == 0 else not bad, bad))
    return checks


_MATCH = re.compile(r"match\s+(.+?)\s+with\s+(.+?)\s*(?:[;,.]|$)", re.IGNORECASE)


def functional_twins(d: Data) -> dict[tuple[str, str], str]:
    """(task, condition) → the ID thing the expert matched the OOD object with (from ABA's descriptions)."""
    out: dict[tuple[str, str], str] = {}
    for r in d.rolls:
        if r.variant not in ABA_VARIANTS:
            continue
        for desc in r.raw.get("descriptions") or []:
            m = _MATCH.search(str(desc.get("text", "")))
            if m and m.group(1).strip().lower() != m.group(2).strip().lower() and (r.task, r.condition) not in out:
                out[(r.task, r.condition)] = m.group(2).strip()
    return out


def discussion(d: Data, fb_rows: list[dict[str, Any]]) -> list[str]:
    """Bullets generated from the measured numbers, compared with the paper's where it has them."""
    out: list[str] = []
    twins = functional_twins(d)
    for t in d.tasks:
        # ABA over Vanilla per group
        if "aba" in d.variants and "vanilla" in d.variants:
            parts, agree, differ = [], [], []
            for g in d.groups:
                ra, rv = d.group_rate(t, g, "aba"), d.group_rate(t, g, "vanilla")
                if ra is None or rv is None:
                    continue
                gap = 100 * (ra - rv)
                paper = PAPER["aba_over_vanilla"].get((t, g))
                approx = (t, g) in PAPER["approx"]
                parts.append(f"{g} {gap:+.0f} pts (ABA {_r(ra)}, Vanilla {_r(rv)}; paper {_signed(paper, approx)})")
                if paper is None:
                    continue
                if abs(gap - paper) <= TOLERANCE_PTS:
                    agree.append(g)
                else:
                    why = ""
                    if gap < paper:
                        why = (f"Vanilla is already at {_r(rv)} in simulation" if ra >= 0.9 else
                               f"ABA reaches only {_r(ra)}" + (f" and Vanilla {_r(rv)}" if rv > 0.3 else ""))
                    else:
                        why = f"Vanilla reaches only {_r(rv)}"
                    differ.append(f"{g} ({gap:+.0f} vs {_signed(paper, approx)} pts; {why})")
            if parts:
                s = f"**{t}** — ABA over Vanilla per condition group: " + "; ".join(parts) + "."
                if agree:
                    s += f" Within {TOLERANCE_PTS:.0f} pts of the paper's gap on: {', '.join(agree)}."
                if differ:
                    s += " Differs from the paper on: " + "; ".join(differ) + "."
                out.append(s)
        # Vanilla already succeeding on novel objects
        if "vanilla" in d.variants:
            easy = []
            for c in d.conditions[t]:
                if d.group_of[(t, c)] != "OOD object":
                    continue
                k, n = d.rate(d.cells.get((t, c, "vanilla"), []))
                if n and k / n >= VANILLA_EASY:
                    twin = twins.get((t, c))
                    easy.append(f"`{c}` {fmt_rate(k, n, True)}" + (f" (the expert pairs it with {twin})" if twin else ""))
            if easy:
                out.append(f"{t}: Vanilla already succeeds on novel object(s) — " + "; ".join(easy) + ". In "
                           "simulation these objects are apparently close enough to their functional twins for the ID "
                           "behaviour to transfer without help, whereas on the real robot Vanilla mostly failed on "
                           "novel objects (ABA − Vanilla ≈ +76 pts); these conditions test ABA less here.")
        # background robustness of Vanilla
        if "vanilla" in d.variants:
            rid, rbg = d.group_rate(t, "ID", "vanilla"), d.group_rate(t, "OOD background", "vanilla")
            if rid is not None and rbg is not None:
                drop = 100 * (rid - rbg)
                robust = drop <= TOLERANCE_PTS
                verdict = "is robust to the black background" if robust else \
                    f"loses {drop:.0f} pts on the black background"
                paper_robust = PAPER["vanilla_robust_to_background"].get(t)
                tail = "."
                if paper_robust is not None:
                    real = "was robust to the new background" if paper_robust else "collapsed on the new background"
                    tail = f" — {'as' if robust == paper_robust else 'unlike'} on the real robot, where Vanilla {real}."
                out.append(f"{t}: Vanilla {verdict} (ID {_r(rid)} → OOD background {_r(rbg)}){tail}")
        # baselines on OOD objects
        parts = []
        for b in SHADOW_BASELINES:
            rb = d.group_rate(t, "OOD object", b)
            if rb is None:
                continue
            paper = PAPER["baseline_ood_object"].get((t, b))
            parts.append(f"{LABELS[b]} {_r(rb)}" + (f" (paper {paper:.1f} %)" if paper is not None else ""))
        if parts:
            ra = d.group_rate(t, "OOD object", "aba")
            out.append(f"{t}, OOD objects — retrieval without the expert: " + ", ".join(parts)
                       + (f"; ABA {_r(ra)}." if ra is not None else "."))
        # aba-cv vs aba
        if "aba" in d.variants and "aba-cv" in d.variants:
            parts = []
            for g in d.groups:
                ra, rc = d.group_rate(t, g, "aba"), d.group_rate(t, g, "aba-cv")
                if ra is not None and rc is not None:
                    parts.append(f"{g} {_r(rc)} vs {_r(ra)} ({100 * (rc - ra):+.0f} pts)")
            if parts:
                out.append(f"{t}: ABA-cv (OpenCV segmentation) vs ABA (simulator segmentation): " + "; ".join(parts)
                           + ".")
        # feedback
        rows = [r for r in fb_rows if r["task"] == t and r["variant"] == "aba"]
        if rows:
            req = sum(r["requests_total"] for r in rows)
            steps = sum(r["steps_total"] for r in rows)
            top = max(rows, key=lambda r: r["requests_mean"])
            pairs = [f"`{r['condition']}` {r['requests_mean']:.1f} (paper {r['paper_requests_mean']:.1f})"
                     for r in rows if not math.isnan(r["paper_requests_mean"])]
            n_roll = sum(r["n"] for r in rows)
            s = (f"{t}: ABA asks the expert {req / max(1, n_roll):.1f} times per "
                 f"rollout on average, {100 * req / max(1, steps):.1f} % of control steps; most on `{top['condition']}` "
                 f"({top['requests_mean']:.1f} per rollout).")
            if pairs:
                s += " Measured vs paper requests per rollout: " + ", ".join(pairs) + "."
            out.append(s)
    # retrieval
    for b in SHADOW_BASELINES:
        rs = [r for r in d.rolls if r.variant == b and r.precision is not None]
        if not rs:
            continue
        ps = [r.precision for r in rs if r.success]
        pf = [r.precision for r in rs if not r.success]
        if ps and pf:
            ms, mf = sum(ps) / len(ps), sum(pf) / len(pf)
            trend = ("as in the paper, successful rollouts retrieved sets closer to ABA's" if ms > mf else
                     "unlike the paper, successful rollouts did not retrieve sets closer to ABA's")
            few = " (few rollouts: not conclusive)" if min(len(ps), len(pf)) < 5 else ""
            out.append(f"Retrieval, {LABELS[b]}: mean precision against ABA's set {ms:.2f} in {len(ps)} successful "
                       f"vs {mf:.2f} in {len(pf)} failed rollouts — {trend}{few}.")
        else:
            out.append(f"Retrieval, {LABELS[b]}: {len(rs)} rollouts with ABA's set, all "
                       f"{'successful' if ps else 'failed'} — no contrast between success and failure.")
    return out


# --------------------------------------------------------------------------------------------- the report

def _rel(target: Path, start: Path) -> str:
    return Path(os.path.relpath(target.resolve(), start.resolve())).as_posix()


def _cells_uniform(d: Data) -> tuple[bool, str]:
    ns = [len(v) for v in d.cells.values()]
    if not ns:
        return True, "0"
    lo, hi = min(ns), max(ns)
    return lo == hi, (f"{lo}" if lo == hi else f"{lo}–{hi} (not uniform: a partial evaluation)")


def _expected_missing(d: Data) -> list[str]:
    missing = []
    for t in d.tasks:
        for c in d.conditions[t]:
            for v in d.variants:
                if not d.cells.get((t, c, v)):
                    missing.append(f"{t}/{c}/{v}")
    return missing


def write_report(records: list[dict], results_md: Path, figures: Path, command: str,
                 invocations: list[dict] | None = None) -> Path:
    """Write RESULTS.md at ``results_md`` and the CSVs and PNGs into ``figures``; returns ``results_md``.
    ``invocations``: the ``aba eval`` runs that wrote the records (``<out>/invocations.jsonl``)."""
    results_md, figures = Path(results_md), Path(figures)
    figures.mkdir(parents=True, exist_ok=True)
    results_md.parent.mkdir(parents=True, exist_ok=True)
    d = Data(records)
    prov = provenance()
    rel = _rel(figures, results_md.parent)
    uniform, per_cell = _cells_uniform(d)

    # ---- CSVs
    s_rows, sg_rows, g_rows = success_rows(d), subgoal_rows(d), group_rows(d)
    fb_rows, rt_rows, rb_rows = feedback_rows(d), retrieval_rows(d), retrieval_bin_rows(d)
    _write_csv(figures / "success.csv", ["task", "condition", "group", "variant", *RATE_FIELDS], s_rows)
    _write_csv(figures / "subgoals.csv", ["task", "subgoal", "subgoal_name", "condition", "group", "variant",
                                          *RATE_FIELDS], sg_rows)
    _write_csv(figures / "groups.csv", ["task", "group", "variant", "conditions", *RATE_FIELDS], g_rows)
    _write_csv(figures / "feedback.csv", ["task", "condition", "group", "variant", "n", "requests_mean",
                                          "requests_se", "requests_total", "steps_total", "pct_of_steps",
                                          "paper_requests_mean", "paper_requests_se"], fb_rows)
    _write_csv(figures / "retrieval.csv", ["key", "task", "condition", "group", "variant", "seed", "retrieval_steps",
                                           "steps_with_aba_set", "precision", "success"], rt_rows)
    _write_csv(figures / "retrieval-bins.csv", ["scope", "variant", "precision_bin", *RATE_FIELDS], rb_rows)

    # ---- plots
    figs: dict[str, str | None] = {}
    for t in d.tasks:
        plot_subgoals(d, t, figures / f"subgoals-{t}.png")
        figs[f"subgoals-{t}"] = f"{rel}/subgoals-{t}.png"
    plot_groups(d, figures / "groups.png")
    figs["groups"] = f"{rel}/groups.png"
    if fb_rows:
        plot_feedback(d, fb_rows, figures / "feedback.png")
    figs["feedback"] = f"{rel}/feedback.png" if fb_rows else None
    has_retrieval = any(r.variant in SHADOW_BASELINES and r.precision is not None for r in d.rolls)
    if has_retrieval:
        plot_retrieval(d, figures / "retrieval.png")
    figs["retrieval"] = f"{rel}/retrieval.png" if has_retrieval else None

    md: list[str] = []
    add = md.append
    seeds = sorted({r.seed for r in d.rolls})
    add("# Results: Adapting by Analogy on a simulated Franka Panda\n")
    add(f"Generated by `aba eval --report` from {len(d.rolls)} rollout records — every number below is computed "
        "from them (tables: the CSVs next to the figures); do not edit by hand, rerun the command instead. "
        "The paper's real-robot numbers are quoted for comparison only.\n")

    add("## How this was produced\n")
    n_conds = sum(len(d.conditions[t]) for t in d.tasks)
    add(f"- Command: `{command}`")
    add(f"- Rollouts: {len(d.rolls)} — {len(d.tasks)} task(s), {n_conds} condition(s), {len(d.variants)} method "
        f"variant(s); {per_cell} rollout(s) per condition × variant cell")
    if seeds:
        span = f"{seeds[0]}" if len(seeds) == 1 else f"{seeds[0]}–{seeds[-1]}"
        add(f"- Seeds: {span} ({len(seeds)} distinct; the same seeds for every method, so the same object "
            "placements)")
    missing = _expected_missing(d)
    if missing:
        shown = ", ".join(f"`{m}`" for m in missing[:12]) + (f" and {len(missing) - 12} more" if len(missing) > 12 else "")
        add(f"- Missing cells (no records): {shown}")
    absent = [LABELS[v] for v in VARIANTS if v not in d.variants]
    if absent:
        add(f"- Variants not in these records: {', '.join(absent)}")
    wall = sum(float(r.raw.get("wall_s", 0.0) or 0.0) for r in d.rolls)
    add(f"- Code: git {prov['git']}")
    policies = sorted({(r.raw.get("task", ""), p.get("sha256", ""), p.get("step", ""))
                       for r in d.rolls if (p := r.raw.get("policy"))})
    if policies:
        add("- Policies (weights sha256 prefix, training step, from each record): "
            + "; ".join(f"{t} `{sha}` step {step}" for t, sha, step in policies))
    add(f"- Machine: {prov['machine']}")
    add(f"- Date: {prov['date']}; rollout wall time summed over rollouts {wall / 3600:.2f} h")
    add("- Intervals: Wilson score 95 % intervals of the success proportion; feedback: mean ± standard error.\n")
    if invocations:
        add("The evaluation runs that wrote these records (from `invocations.jsonl`, wall-clock on this machine):\n")
        add("| started (UTC) | command | git | workers | rollouts run | wall |")
        add("|---|---|---|---:|---:|---:|")
        for inv in invocations:
            add(f"| {inv.get('started', '')} | `{inv.get('command', '')}` | {inv.get('git', '')} | "
                f"{inv.get('workers', '')} | {inv.get('rollouts_run', '')} | {float(inv.get('wall_s', 0)) / 60:.1f} min |")
        add("")
    add("Methods:\n")
    for v in d.variants:
        add(f"- **{LABELS.get(v, v)}** (`{v}`): {DESCRIPTIONS.get(v, 'unknown variant')}")
    add("")

    # ---- main table
    add("## Task success per condition\n")
    add("Task success (every sub-goal met): success % [Wilson 95 % CI]; conditions grouped ID / OOD background / "
        "OOD object."
        + ("" if uniform else " Cells show (successes/rollouts) because the cell sizes differ.") + "\n")
    for t in d.tasks:
        add(f"### {t}\n")
        rows = []
        for c in d.conditions[t]:
            row = [d.group_of[(t, c)], f"`{c}`"]
            for v in d.variants:
                k, n = d.rate(d.cells.get((t, c, v), []))
                row.append(fmt_rate(k, n, not uniform))
            rows.append(row)
        add(_table(["group", "condition", *[LABELS.get(v, v) for v in d.variants]], rows,
                   ["l", "l"] + ["r"] * len(d.variants)))
        add("")

    # ---- sub-goals
    add("## Sub-goal success\n")
    for t in d.tasks:
        sgs = d.subgoals[t]
        add(f"### {t}\n")
        if not sgs:
            add("No sub-goals in these records.\n")
            continue
        names = ", ".join(d.sg_label(t, s) for s in sgs)
        add(f"Cells: success % of sub-goals {' / '.join(sgs)} ({names}); the intervals are in "
            f"`subgoals.csv` and the figure.\n")
        rows = []
        for c in d.conditions[t]:
            row = [d.group_of[(t, c)], f"`{c}`"]
            for v in d.variants:
                rs = d.cells.get((t, c, v), [])
                row.append(" / ".join(_pct(d.rate(rs, s)[0] / len(rs)) for s in sgs) if rs else "—")
            rows.append(row)
        add(_table(["group", "condition", *[LABELS.get(v, v) for v in d.variants]], rows,
                   ["l", "l"] + ["r"] * len(d.variants)))
        add("")
        add(f"![sub-goal success, {t}]({figs[f'subgoals-{t}']})\n")

    # ---- groups + paper
    add("## Task success per condition group, next to the paper\n")
    add("Rollouts of a group's conditions pooled; success % [Wilson 95 % CI] (successes/rollouts).\n")
    rows = []
    for t in d.tasks:
        for g in d.groups:
            if not any(d.group_cells.get((t, g, v)) for v in d.variants):
                continue
            rows.append([t, g, *[fmt_rate(*d.rate(d.group_cells.get((t, g, v), [])), True) for v in d.variants]])
    add(_table(["task", "group", *[LABELS.get(v, v) for v in d.variants]], rows, ["l", "l"] + ["r"] * len(d.variants)))
    add("")
    add(f"![task success per group]({figs['groups']})\n")
    add("Measured in simulation vs the paper's real-robot results (method-notes.md; points = percentage points):\n")
    rows = []
    for t in d.tasks:
        for g in d.groups:
            if g not in GROUPS:
                continue
            ra, rv = d.group_rate(t, g, "aba"), d.group_rate(t, g, "vanilla")
            gap = None if ra is None or rv is None else 100 * (ra - rv)
            gap_cv = None
            rc = d.group_rate(t, g, "aba-cv")
            if rc is not None and rv is not None:
                gap_cv = 100 * (rc - rv)
            row = [t, g, _signed(gap), _signed(gap_cv),
                   _signed(PAPER["aba_over_vanilla"].get((t, g)), (t, g) in PAPER["approx"])]
            for b in SHADOW_BASELINES:
                rb = d.group_rate(t, g, b)
                p = PAPER["baseline_ood_object"].get((t, b)) if g == "OOD object" else None
                row += [_r(rb), "—" if p is None else f"{p:.1f} %"]
            rows.append(row)
    add(_table(["task", "group", "ABA − Vanilla (sim)", "ABA-cv − Vanilla (sim)", "ABA − Vanilla (paper)",
                "PolicyEmbed (sim)", "PolicyEmbed (paper)", "DINOEmbed (EfficientNet-Lite0 stand-in) (sim)",
                "DINOEmbed (paper, DINOv2)"], rows, ["l", "l"] + ["r"] * 7))
    add("")

    # ---- feedback
    add("## Expert feedback requests\n")
    if fb_rows:
        add("Per rollout, mean ± standard error; % of steps = Σ requests / Σ control steps of the condition. "
            "Paper: real robot, ABA, mean ± s.e. over 10 rollouts (only the conditions it reports).\n")
        variants = [v for v in d.variants if v in ABA_VARIANTS]
        by = {(r["task"], r["condition"], r["variant"]): r for r in fb_rows}
        rows = []
        for t in d.tasks:
            for c in d.conditions[t]:
                if not any((t, c, v) in by for v in variants):
                    continue
                row = [t, d.group_of[(t, c)], f"`{c}`"]
                for v in variants:
                    r = by.get((t, c, v))
                    if r is None:
                        row += ["—", "—"]
                        continue
                    se = "—" if math.isnan(r["requests_se"]) else f"{r['requests_se']:.2f}"
                    row += [f"{r['requests_mean']:.2f} ± {se}", f"{r['pct_of_steps']:.1f} %"]
                p = PAPER["feedback"].get((t, c))
                pp = PAPER["feedback_pct_steps"].get((t, c))
                row.append("—" if p is None else f"{p[0]:g} ± {p[1]:g}" + (f" (≈ {pp:g} % of steps)" if pp else ""))
                rows.append(row)
        header = ["task", "group", "condition"]
        for v in variants:
            header += [f"{LABELS[v]} requests/rollout", f"{LABELS[v]} % of steps"]
        add(_table([*header, "paper requests/rollout"], rows, ["l", "l", "l"] + ["r"] * (len(header) - 2)))
        add("")
        add(f"![feedback requests]({figs['feedback']})\n")
    else:
        add("No ABA rollouts in these records: no feedback table or figure.\n")

    # ---- retrieval
    add("## Retrieval analysis\n")
    add("At each of a baseline's OOD steps the loop also computed the set ABA would have retrieved for the same "
        "observation (the oracle expert's correspondence). Precision of a step = |baseline's top-M ∩ ABA's top-M| / "
        "|ABA's top-M| by trajectory id; a rollout's precision is the mean over its steps with ABA's set. Table: "
        "rollout success per precision bin (successes/rollouts, Wilson 95 % CI); the paper (its Fig. 6) uses "
        "object-in-cup ID + OOD background only.\n")
    if has_retrieval:
        rows = []
        for scope, pred in _retrieval_scopes(d):
            for b in (v for v in d.variants if v in SHADOW_BASELINES):
                rs = [r for r in d.rolls if r.variant == b and r.precision is not None and pred(r)]
                if not rs:
                    continue
                ps = [r.precision for r in rs if r.success]
                pf = [r.precision for r in rs if not r.success]
                row = [scope, LABELS[b], str(len(rs)),
                       f"{sum(ps) / len(ps):.2f}" if ps else "—", f"{sum(pf) / len(pf):.2f}" if pf else "—"]
                for i in range(len(PRECISION_BINS) - 1):
                    bb = [r for r in rs if _bin_index(r.precision) == i]
                    row.append(fmt_rate(sum(r.success for r in bb), len(bb), True) if bb else "—")
                rows.append(row)
        add(_table(["scope", "baseline", "rollouts", "precision, successes", "precision, failures",
                    *[f"success, precision {_bin_label(i)}" for i in range(len(PRECISION_BINS) - 1)]],
                   rows, ["l", "l"] + ["r"] * (3 + len(PRECISION_BINS) - 1)))
        n_none = sum(1 for r in d.rolls if r.variant in SHADOW_BASELINES and r.precision is None)
        if n_none:
            add(f"\n{n_none} baseline rollout(s) had no step with ABA's set (no OOD step, or records without the "
                "shadow lists) and are left out.")
        add("")
        add(f"![retrieval precision vs success]({figs['retrieval']})\n")
    else:
        add("No baseline rollouts with ABA's shadow retrievals in these records: no retrieval analysis.\n")

    # ---- operational counters
    add("## Operational counters\n")
    rows = []
    for v in d.variants:
        rs = [r for r in d.rolls if r.variant == v]
        chunks = sum(int(r.raw.get("chunks", 0) or 0) for r in rs)
        ood = sum(int(r.raw.get("ood_chunks", 0) or 0) for r in rs)

        def tot(name: str, rs: list[Rollout] = rs) -> str:
            return str(sum(int(r.raw.get(name, 0) or 0) for r in rs))

        def med(name: str, rs: list[Rollout] = rs) -> str:
            vals = sorted(float(r.raw.get(name, 0.0) or 0.0) for r in rs if r.raw.get(name))
            return f"{vals[len(vals) // 2]:.0f}" if vals else "—"

        rows.append([LABELS.get(v, v), str(len(rs)), f"{sum(r.steps for r in rs) / max(1, len(rs)):.1f}",
                     f"{100 * ood / chunks:.0f} %" if chunks else "—", tot("interventions"), tot("feedback_requests"),
                     tot("expert_timeouts"), tot("parse_errors"), tot("matcher_retries"), tot("relaxed_matches"),
                     med("policy_ms_p50"), med("match_ms_p50")])
    add(_table(["variant", "rollouts", "mean steps", "OOD chunks", "interventions", "feedback requests",
                "expert timeouts", "parse errors", "matcher retries", "relaxed matches", "policy ms (median p50)",
                "match ms (median p50)"], rows))
    add("")

    # ---- checks
    add("## Checks\n")
    add("Computed from the records above.\n")
    checks = compute_checks(d)
    if not checks:
        add("- not evaluated: no ABA rollouts in these records")
    for ch in checks:
        mark = "not evaluated (no data)" if ch.ok is None else ("**pass**" if ch.ok else "**FAIL**")
        add(f"- {mark} — {ch.name}")
        for line in ch.details:
            add(f"  - {line}")
    add("")

    # ---- discussion
    add("## Discussion\n")
    bullets = discussion(d, fb_rows)
    for b in bullets:
        add(f"- {b}")
    if bullets:
        add("")
    add(f"**Caveats.** {CAVEATS}\n")

    text = "\n".join(md).rstrip() + "\n"
    tmp = results_md.with_name(results_md.name + ".tmp")
    tmp.write_text(text)
    tmp.replace(results_md)
    return results_md


def main(argv: Sequence[str] | None = None) -> None:  # pragma: no cover - a convenience for looking at a report
    import argparse

    from .evaluate import read_records

    p = argparse.ArgumentParser(description="write RESULTS.md and figures from a records.jsonl")
    p.add_argument("records", type=Path)
    p.add_argument("--results-md", type=Path, default=Path("RESULTS.md"))
    p.add_argument("--figures", type=Path, default=Path("docs/results/eval"))
    a = p.parse_args(argv)
    print(write_report(read_records(a.records), a.results_md, a.figures, "python -m aba.app.report " + " ".join(sys.argv[1:])))


if __name__ == "__main__":  # pragma: no cover
    main()
