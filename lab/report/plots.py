"""The PNG figures (matplotlib, Agg backend, 110 dpi): success bars with Wilson 95 % whiskers,
ABA's feedback requests next to the paper's, retrieval precision versus rollout success.

Bars are in % (0–100); conditions are separated by group with dashed lines.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from aba_domain.methods import ABA_METHODS, SHADOW_BASELINES
from aba_lab.report.checks import FEEDBACK_MAX_FRACTION
from aba_lab.report.paper import PAPER
from aba_lab.report.records import Data
from aba_lab.report.stats import wilson
from aba_lab.report.tables import PRECISION_BINS, bin_index
from aba_lab.report.text import colour, label


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _short(group: str) -> str:
    return {"OOD background": "OOD bg", "OOD object": "OOD obj"}.get(group, group)


def _yerr(k: int, n: int) -> tuple[float, float]:
    """The Wilson 95 % interval as (below, above) the rate, in points."""
    if n == 0:
        return 0.0, 0.0
    lo, hi = wilson(k, n)
    p = k / n
    return max(0.0, 100 * (p - lo)), max(0.0, 100 * (hi - p))


def _bars(ax: Any, xs: Sequence[str], cell: Callable[[str, str], tuple[int, int]], variants: Sequence[str]) -> None:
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
            ax.bar(pos, hs, width * 0.92, yerr=errs, color=colour(v), label=label(v),
                   error_kw={"elinewidth": 0.8, "capsize": 1.5, "ecolor": "#333333"})
    ax.set_xticks(range(len(xs)))
    ax.set_xlim(-0.6, len(xs) - 0.4)
    ax.set_ylim(0, 105)
    ax.grid(axis="y", alpha=0.3)
    ax.set_axisbelow(True)


def _group_separators(ax: Any, d: Data, task: str, conds: Sequence[str]) -> None:
    """A dashed line between neighbouring conditions of different groups."""
    for i in range(1, len(conds)):
        if d.group_of[(task, conds[i])] != d.group_of[(task, conds[i - 1])]:
            ax.axvline(i - 0.5, color="#999999", lw=0.8, ls="--")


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
    """A panel per sub-goal and one for the task: success per condition and variant."""
    plt = _plt()
    conds = d.conditions[task]
    panels: list[str | None] = [*d.subgoals[task], None]  # None: the task (every sub-goal)
    width = max(8.0, 0.16 * len(conds) * len(d.variants) + 2.5)
    fig, axes = plt.subplots(len(panels), 1, figsize=(width, 2.3 * len(panels) + 0.9), squeeze=False,
                             layout="constrained")
    axes = axes[:, 0]
    for ax, sg in zip(axes, panels, strict=True):
        _bars(ax, conds, lambda c, v, sg=sg: d.rate(d.cells.get((task, c, v), []), sg), d.variants)
        _group_separators(ax, d, task, conds)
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
    """A panel per task: success per condition group (rollouts pooled) and variant."""
    plt = _plt()
    fig, axes = plt.subplots(1, len(d.tasks), figsize=(5.2 * len(d.tasks), 3.8), squeeze=False, layout="constrained")
    axes = axes[0]
    for ax, t in zip(axes, d.tasks, strict=True):
        groups = [g for g in d.groups if any(d.group_cells.get((t, g, v)) for v in d.variants)]
        _bars(ax, groups, lambda g, v, t=t: d.rate(d.group_cells.get((t, g, v), [])), d.variants)
        ax.set_xticklabels(groups, fontsize=8)
        ax.set_title(t, fontsize=10)
        ax.set_ylabel("task success %")
    fig.suptitle("task success per condition group (rollouts pooled; Wilson 95 % CI)", fontsize=10)
    _legend(fig, axes, ncol=3)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _feedback_bars(axes: Any, t: str, conds: Sequence[str], variants: Sequence[str], by: dict[tuple, dict]) -> None:
    """One task's column: requests per rollout (top, with the paper's) and % of steps (bottom)."""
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
        axes[0].bar(pos, m, width * 0.92, yerr=se, color=colour(v), label=f"{label(v)} (measured)",
                    error_kw={"elinewidth": 0.8, "capsize": 2})
        axes[1].bar(pos, pct, width * 0.92, color=colour(v), label=f"{label(v)} (measured)")
    ppos, pm, pse = [], [], []
    for i, c in enumerate(conds):
        if (t, c) in PAPER["feedback"]:
            ppos.append(i - 0.4 + width * (len(variants) + 0.5))
            pm.append(PAPER["feedback"][(t, c)][0])
            pse.append(PAPER["feedback"][(t, c)][1])
    if ppos:
        axes[0].bar(ppos, pm, width * 0.92, yerr=pse, color="white", edgecolor="black", hatch="//",
                    label="paper, real robot", error_kw={"elinewidth": 0.8, "capsize": 2})
    axes[1].axhline(100 * FEEDBACK_MAX_FRACTION, color="#c03030", lw=0.8, ls="--",
                    label=f"{100 * FEEDBACK_MAX_FRACTION:.0f} % of steps")


def plot_feedback(d: Data, rows: list[dict[str, Any]], path: Path) -> None:
    """A column per task: ABA's requests per rollout (mean ± s.e.) and as % of control steps."""
    plt = _plt()
    variants = [v for v in d.variants if v in ABA_METHODS]
    tasks = [t for t in d.tasks if any(r["task"] == t for r in rows)]
    widths = [max(3.5, 0.3 * len(d.conditions[t]) * (len(variants) + 1) + 1.2) for t in tasks]
    fig, axes = plt.subplots(2, len(tasks), figsize=(sum(widths), 5.6), squeeze=False,
                             gridspec_kw={"width_ratios": widths}, layout="constrained")
    by = {(r["task"], r["condition"], r["variant"]): r for r in rows}
    for col, t in enumerate(tasks):
        conds = [c for c in d.conditions[t] if any((t, c, v) in by for v in variants)]
        _feedback_bars(axes[:, col], t, conds, variants, by)
        for ax in axes[:, col]:
            ax.set_xticks(range(len(conds)))
            ax.set_xlim(-0.6, len(conds) - 0.4)
            ax.grid(axis="y", alpha=0.3)
            ax.set_axisbelow(True)
            _group_separators(ax, d, t, conds)
        axes[0, col].set_xticklabels([])
        axes[1, col].set_xticklabels([f"{c}\n({_short(d.group_of[(t, c)])})" for c in conds], fontsize=7)
        axes[0, col].set_title(t, fontsize=10)
        axes[0, col].set_ylabel("requests per rollout\n(mean ± s.e.)", fontsize=8)
        axes[1, col].set_ylabel("requests, % of steps", fontsize=8)
    fig.suptitle("expert feedback requests of ABA per condition", fontsize=10)
    _legend(fig, list(axes.flat), ncol=2)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _retrieval_panel(ax: Any, d: Data, v: str, rng: Any) -> None:
    """One baseline: a jittered point per rollout and the success rate per precision bin."""
    import numpy as np

    markers = {"ID": "o", "OOD background": "s", "OOD object": "^"}
    task_colors = dict(zip(d.tasks, ["#2a7fd4", "#d4572a", "#3a9a3a", "#9a3a9a"], strict=False))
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
        b = [r for r in rs if bin_index(r.precision) == i]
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
    ax.set_title(f"{label(v)} (n = {len(rs)} rollouts)", fontsize=9)
    ax.set_xlabel("precision of the retrieved set against ABA's (mean over OOD steps)", fontsize=8)
    ax.set_ylabel("rollout success % (points: 0/100, jittered)", fontsize=8)
    ax.set_xlim(-0.05, 1.05)
    ax.set_ylim(-12, 112)
    ax.grid(alpha=0.3)
    if not rs:
        ax.text(0.5, 50, "no rollouts with ABA's shadow retrievals", ha="center", fontsize=8)


def plot_retrieval(d: Data, path: Path) -> None:
    """A panel per shadow baseline: retrieval precision against ABA's set versus rollout success."""
    import numpy as np

    plt = _plt()
    variants = [v for v in d.variants if v in SHADOW_BASELINES]
    fig, axes = plt.subplots(1, len(variants), figsize=(5.4 * len(variants), 4.6), squeeze=False, layout="constrained")
    rng = np.random.default_rng(0)  # the jitter: the same figure from the same records
    for ax, v in zip(axes[0], variants, strict=True):
        _retrieval_panel(ax, d, v, rng)
    fig.suptitle("retrieval overlap with ABA vs rollout success (a point per rollout)", fontsize=10)
    _legend(fig, list(axes.flat), ncol=3)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_plots(d: Data, feedback: list[dict[str, Any]], figures: Path, rel: str) -> dict[str, str | None]:
    """Write every PNG into ``figures``; returns each figure's link (``rel``: ``figures`` as seen
    from RESULTS.md), ``None`` for a figure without data."""
    figs: dict[str, str | None] = {}
    for t in d.tasks:
        plot_subgoals(d, t, figures / f"subgoals-{t}.png")
        figs[f"subgoals-{t}"] = f"{rel}/subgoals-{t}.png"
    plot_groups(d, figures / "groups.png")
    figs["groups"] = f"{rel}/groups.png"
    if feedback:
        plot_feedback(d, feedback, figures / "feedback.png")
    figs["feedback"] = f"{rel}/feedback.png" if feedback else None
    if d.has_retrieval:
        plot_retrieval(d, figures / "retrieval.png")
    figs["retrieval"] = f"{rel}/retrieval.png" if d.has_retrieval else None
    return figs
