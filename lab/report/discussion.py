"""The discussion: bullets generated from the measured numbers, compared with the paper's where it
has them. One function per topic; each returns its bullet, or ``None`` where the records lack the data."""

from __future__ import annotations

import math
import re
from typing import Any

from aba_domain.methods import ABA_METHODS, SHADOW_BASELINES
from aba_lab.report.paper import PAPER
from aba_lab.report.records import Data
from aba_lab.report.text import fmt_rate, label, pct_sign, signed

VANILLA_EASY = 0.5  # Vanilla "already succeeds" on a novel object at this success rate or above
TOLERANCE_PTS = 15.0  # |measured − paper| within this many points counts as "agrees"

_MATCH = re.compile(r"match\s+(.+?)\s+with\s+(.+?)\s*(?:[;,.]|$)", re.IGNORECASE)


def functional_twins(d: Data) -> dict[tuple[str, str], str]:
    """(task, condition) → the ID thing the expert matched the OOD object with (from ABA's descriptions)."""
    out: dict[tuple[str, str], str] = {}
    for r in d.rolls:
        if r.variant not in ABA_METHODS:
            continue
        for desc in r.raw.get("descriptions") or []:
            m = _MATCH.search(str(desc.get("text", "")))
            if m and m.group(1).strip().lower() != m.group(2).strip().lower() and (r.task, r.condition) not in out:
                out[(r.task, r.condition)] = m.group(2).strip()
    return out


def _why_gap_differs(gap: float, paper: float, ra: float, rv: float) -> str:
    if gap < paper:
        return (f"Vanilla is already at {pct_sign(rv)} in simulation" if ra >= 0.9 else
                f"ABA reaches only {pct_sign(ra)}" + (f" and Vanilla {pct_sign(rv)}" if rv > 0.3 else ""))
    return f"Vanilla reaches only {pct_sign(rv)}"


def _aba_over_vanilla(d: Data, t: str) -> str | None:
    """ABA − Vanilla per condition group, against the paper's gap."""
    if "aba" not in d.variants or "vanilla" not in d.variants:
        return None
    parts, agree, differ = [], [], []
    for g in d.groups:
        ra, rv = d.group_rate(t, g, "aba"), d.group_rate(t, g, "vanilla")
        if ra is None or rv is None:
            continue
        gap = 100 * (ra - rv)
        paper = PAPER["aba_over_vanilla"].get((t, g))
        approx = (t, g) in PAPER["approx"]
        parts.append(f"{g} {gap:+.0f} pts (ABA {pct_sign(ra)}, Vanilla {pct_sign(rv)}; paper {signed(paper, approx)})")
        if paper is None:
            continue
        if abs(gap - paper) <= TOLERANCE_PTS:
            agree.append(g)
        else:
            differ.append(f"{g} ({gap:+.0f} vs {signed(paper, approx)} pts; {_why_gap_differs(gap, paper, ra, rv)})")
    if not parts:
        return None
    s = f"**{t}** — ABA over Vanilla per condition group: " + "; ".join(parts) + "."
    if agree:
        s += f" Within {TOLERANCE_PTS:.0f} pts of the paper's gap on: {', '.join(agree)}."
    if differ:
        s += " Differs from the paper on: " + "; ".join(differ) + "."
    return s


def _vanilla_on_novel_objects(d: Data, t: str, twins: dict[tuple[str, str], str]) -> str | None:
    """The novel objects Vanilla already succeeds on (they test ABA less)."""
    if "vanilla" not in d.variants:
        return None
    easy = []
    for c in d.conditions[t]:
        if d.group_of[(t, c)] != "OOD object":
            continue
        k, n = d.rate(d.cells.get((t, c, "vanilla"), []))
        if n and k / n >= VANILLA_EASY:
            twin = twins.get((t, c))
            easy.append(f"`{c}` {fmt_rate(k, n, True)}" + (f" (the expert pairs it with {twin})" if twin else ""))
    if not easy:
        return None
    return (f"{t}: Vanilla already succeeds on novel object(s) — " + "; ".join(easy) + ". In "
            "simulation these objects are apparently close enough to their functional twins for the ID "
            "behaviour to transfer without help, whereas on the real robot Vanilla mostly failed on "
            "novel objects (ABA − Vanilla ≈ +76 pts); these conditions test ABA less here.")


def _vanilla_background(d: Data, t: str) -> str | None:
    """Vanilla's drop from ID to the OOD background, against the paper's finding."""
    if "vanilla" not in d.variants:
        return None
    rid, rbg = d.group_rate(t, "ID", "vanilla"), d.group_rate(t, "OOD background", "vanilla")
    if rid is None or rbg is None:
        return None
    drop = 100 * (rid - rbg)
    robust = drop <= TOLERANCE_PTS
    verdict = "is robust to the black background" if robust else f"loses {drop:.0f} pts on the black background"
    paper_robust = PAPER["vanilla_robust_to_background"].get(t)
    tail = "."
    if paper_robust is not None:
        real = "was robust to the new background" if paper_robust else "collapsed on the new background"
        tail = f" — {'as' if robust == paper_robust else 'unlike'} on the real robot, where Vanilla {real}."
    return f"{t}: Vanilla {verdict} (ID {pct_sign(rid)} → OOD background {pct_sign(rbg)}){tail}"


def _baselines_on_ood_objects(d: Data, t: str) -> str | None:
    """The retrieval baselines (no expert) on OOD objects, with the paper's numbers and ABA's."""
    parts = []
    for b in SHADOW_BASELINES:
        rb = d.group_rate(t, "OOD object", b)
        if rb is None:
            continue
        paper = PAPER["baseline_ood_object"].get((t, b))
        parts.append(f"{label(b)} {pct_sign(rb)}" + (f" (paper {paper:.1f} %)" if paper is not None else ""))
    if not parts:
        return None
    ra = d.group_rate(t, "OOD object", "aba")
    return (f"{t}, OOD objects — retrieval without the expert: " + ", ".join(parts)
            + (f"; ABA {pct_sign(ra)}." if ra is not None else "."))


def _cv_vs_sim(d: Data, t: str) -> str | None:
    """ABA-cv against ABA per condition group: what segmentation from RGB alone costs."""
    if "aba" not in d.variants or "aba-cv" not in d.variants:
        return None
    parts = []
    for g in d.groups:
        ra, rc = d.group_rate(t, g, "aba"), d.group_rate(t, g, "aba-cv")
        if ra is not None and rc is not None:
            parts.append(f"{g} {pct_sign(rc)} vs {pct_sign(ra)} ({100 * (rc - ra):+.0f} pts)")
    if not parts:
        return None
    return f"{t}: ABA-cv (OpenCV segmentation) vs ABA (simulator segmentation): " + "; ".join(parts) + "."


def _feedback(fb_rows: list[dict[str, Any]], t: str) -> str | None:
    """ABA's feedback requests per rollout and per control step, against the paper's."""
    rows = [r for r in fb_rows if r["task"] == t and r["variant"] == "aba"]
    if not rows:
        return None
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
    return s


def _retrieval(d: Data, b: str) -> str | None:
    """Whether a baseline's successful rollouts retrieved sets closer to ABA's than its failed ones."""
    rs = [r for r in d.rolls if r.variant == b and r.precision is not None]
    if not rs:
        return None
    ps = [r.precision for r in rs if r.success]
    pf = [r.precision for r in rs if not r.success]
    if not (ps and pf):
        return (f"Retrieval, {label(b)}: {len(rs)} rollouts with ABA's set, all "
                f"{'successful' if ps else 'failed'} — no contrast between success and failure.")
    ms, mf = sum(ps) / len(ps), sum(pf) / len(pf)
    trend = ("as in the paper, successful rollouts retrieved sets closer to ABA's" if ms > mf else
             "unlike the paper, successful rollouts did not retrieve sets closer to ABA's")
    few = " (few rollouts: not conclusive)" if min(len(ps), len(pf)) < 5 else ""
    return (f"Retrieval, {label(b)}: mean precision against ABA's set {ms:.2f} in {len(ps)} successful "
            f"vs {mf:.2f} in {len(pf)} failed rollouts — {trend}{few}.")


def discussion(d: Data, fb_rows: list[dict[str, Any]]) -> list[str]:
    """Bullets generated from the measured numbers: per task, then the retrieval analysis per baseline."""
    twins = functional_twins(d)
    bullets: list[str | None] = []
    for t in d.tasks:
        bullets += [_aba_over_vanilla(d, t), _vanilla_on_novel_objects(d, t, twins), _vanilla_background(d, t),
                    _baselines_on_ood_objects(d, t), _cv_vs_sim(d, t), _feedback(fb_rows, t)]
    bullets += [_retrieval(d, b) for b in SHADOW_BASELINES]
    return [b for b in bullets if b]
