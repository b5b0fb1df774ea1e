"""lab/report: RESULTS.md, CSVs and PNGs from synthetic rollout records with known outcomes."""

from __future__ import annotations

import csv
import math
import re
from pathlib import Path
from typing import Any

import pytest

from aba_lab.release import ReleaseError
from aba_lab.report import mean_se, retrieval_precision, wilson, write_report

SUBGOALS = {"sweep-trash": {"A": "aligned", "B": "swept"},
            "object-in-cup": {"A": "grasped", "B": "mode", "C": "in mug"}}
CONDITIONS = {"sweep-trash": [("paper", "ID"), ("paper-bg", "OOD background"), ("doritos", "OOD object")],
              "object-in-cup": [("pen", "ID"), ("pen-bg", "OOD background"), ("pencil", "OOD object")]}
VARIANTS = ("vanilla", "policy-embed", "dino-embed", "aba", "aba-cv")
N = 4  # rollouts per cell, test seeds 10100..10103
# successes out of N per (task, condition) and variant, in VARIANTS order
SUCCESSES = {
    ("sweep-trash", "paper"): (3, 4, 4, 4, 4),
    ("sweep-trash", "paper-bg"): (2, 3, 2, 4, 4),
    ("sweep-trash", "doritos"): (4, 1, 2, 3, 4),  # planted: ABA 75 % < Vanilla 100 %, and < 90 % on OOD
    ("object-in-cup", "pen"): (2, 3, 3, 4, 3),
    ("object-in-cup", "pen-bg"): (0, 1, 2, 4, 4),
    ("object-in-cup", "pencil"): (0, 0, 1, 4, 2),
}
FEEDBACK = (1, 2, 3, 4)  # ABA's requests per rollout, by seed index, in 80 or 100 steps
PLANTED_FEEDBACK = ("object-in-cup", "pen-bg")  # 20 requests in 100 steps: 20 % > 5 %


def make_record(task: str, condition: str, group: str, variant: str, seed: int, success: bool, *,
                feedback: int = 0, steps: int = 80, precision_hit: int | None = None) -> dict[str, Any]:
    """A record as ``aba lab eval`` writes it (EpisodeRecord fields + key, group, variant, worker)."""
    names = SUBGOALS[task]
    # a failed rollout meets sub-goal A on even seeds only and nothing after it
    subgoals = {k: (success or (k == "A" and seed % 2 == 0)) for k in names}
    method = "aba" if variant == "aba-cv" else variant
    retrievals: list[dict[str, Any]] = []
    descriptions: list[dict[str, Any]] = []
    if variant in ("policy-embed", "dino-embed"):
        # precision_hit of ABA's 5 ids are in the baseline's top-5, at each of 3 OOD steps
        hit = 5 if precision_hit is None else precision_hit
        aba = [10, 11, 12, 13, 14]
        traj = aba[:hit] + [90 + i for i in range(5 - hit)]
        retrievals = [{"step": 8 * i, "traj": traj, "aba": aba} for i in range(3)]
    elif method == "aba":
        retrievals = [{"step": 8 * i, "traj": [10, 11, 12, 13, 14], "aba": []} for i in range(3)]
        label, twin = {"doritos": ("doritos", "m&ms"), "pencil": ("pencil", "pen"),
                       "paper-bg": ("crumpled paper", "crumpled paper")}.get(condition, (condition, condition))
        descriptions = [{"step": 0, "reason": "no-description", "text": f"match {label} with {twin}; pass",
                         "timed_out": False, "error": ""}]
    return {
        "task": task, "condition": condition, "method": method, "seed": seed, "subgoals": subgoals,
        "subgoal_names": names, "success": success, "steps": steps, "feedback_requests": feedback,
        "wall_s": 3.0, "policy_ms_p50": 250.0, "reason": "", "chunks": steps // 8, "ood_chunks": 3,
        "interventions": 3 if variant != "vanilla" else 0, "expert_timeouts": 0, "parse_errors": 0,
        "matcher_retries": 0, "relaxed_matches": 0, "detector_errors": 0,
        "match_ms_p50": 20.0 if variant != "vanilla" else 0.0, "descriptions": descriptions,
        "retrievals": retrievals, "backend": {"aba": "sim", "aba-cv": "cv"}.get(variant, ""),
        "key": f"{task}/{condition}/{variant}/{seed}", "group": group, "variant": variant, "worker": 0,
    }


def synthetic_records() -> list[dict[str, Any]]:
    out = []
    for task, conds in CONDITIONS.items():
        for cond, group in conds:
            for j, variant in enumerate(VARIANTS):
                k = SUCCESSES[(task, cond)][j]
                for i in range(N):
                    success = i < k
                    steps = 100 if task == "object-in-cup" else 80
                    fb = 0
                    if variant in ("aba", "aba-cv"):
                        fb = 20 if (task, cond) == PLANTED_FEEDBACK else FEEDBACK[i]
                    # baselines: successful rollouts retrieve ABA's set exactly, failed ones 1 of 5
                    out.append(make_record(task, cond, group, variant, 10100 + i, success, feedback=fb, steps=steps,
                                           precision_hit=5 if success else 1))
    return out


def read_csv(path: Path) -> list[dict[str, str]]:
    with path.open() as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def report(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, str]:
    root = tmp_path_factory.mktemp("report")
    results_md, figures = root / "out" / "RESULTS.md", root / "docs" / "results" / "eval"
    path = write_report(synthetic_records(), results_md, figures, command="aba lab eval --episodes 4 --report")
    assert path == results_md
    return results_md, figures, results_md.read_text()


def test_wilson_known_values() -> None:
    lo, hi = wilson(8, 10)
    assert lo == pytest.approx(0.490, abs=5e-4) and hi == pytest.approx(0.943, abs=5e-4)
    lo, hi = wilson(0, 10)
    assert lo == 0.0 and hi == pytest.approx(0.2775, abs=5e-4)
    assert wilson(10, 10)[1] == 1.0
    assert all(math.isnan(x) for x in wilson(0, 0))


def test_mean_se_and_precision() -> None:
    m, se = mean_se([1, 2, 3, 4])
    assert m == 2.5 and se == pytest.approx(math.sqrt(5 / 3) / 2)
    assert math.isnan(mean_se([3])[1])
    p, n = retrieval_precision([{"traj": [1, 2, 3, 4, 5], "aba": [1, 2, 9, 8, 7]},
                                {"traj": [1, 2], "aba": []},  # no ABA set: not counted
                                {"traj": [1], "aba": [1]}])
    assert n == 2 and p == pytest.approx((2 / 5 + 1) / 2)
    assert retrieval_precision([]) == (None, 0)


def test_files_exist(report: tuple[Path, Path, str]) -> None:
    _, figures, _ = report
    for name in ("success.csv", "subgoals.csv", "groups.csv", "feedback.csv", "retrieval.csv", "retrieval-bins.csv",
                 "subgoals-sweep-trash.png", "subgoals-object-in-cup.png", "groups.png", "feedback.png",
                 "retrieval.png"):
        f = figures / name
        assert f.is_file() and f.stat().st_size > 0, name
    assert (figures / "groups.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_success_and_subgoal_csv_match_truth(report: tuple[Path, Path, str]) -> None:
    _, figures, _ = report
    rows = {(r["task"], r["condition"], r["variant"]): r for r in read_csv(figures / "success.csv")}
    assert len(rows) == len(SUCCESSES) * len(VARIANTS)
    for (task, cond), ks in SUCCESSES.items():
        for v, k in zip(VARIANTS, ks, strict=True):
            r = rows[(task, cond, v)]
            assert int(r["n"]) == N and int(r["successes"]) == k
            assert float(r["rate_pct"]) == pytest.approx(100 * k / N)
            lo, hi = wilson(k, N)
            assert float(r["ci_low_pct"]) == pytest.approx(100 * lo, abs=1e-3)
            assert float(r["ci_high_pct"]) == pytest.approx(100 * hi, abs=1e-3)
    assert float(rows[("sweep-trash", "doritos", "aba")]["rate_pct"]) == 75.0
    sg = {(r["task"], r["condition"], r["variant"], r["subgoal"]): r for r in read_csv(figures / "subgoals.csv")}
    # sweep-trash / paper-bg / vanilla: 2 successes (seeds 10100, 10101) + failures at 10102 (A met), 10103
    assert float(sg[("sweep-trash", "paper-bg", "vanilla", "A")]["rate_pct"]) == 75.0
    assert float(sg[("sweep-trash", "paper-bg", "vanilla", "B")]["rate_pct"]) == 50.0
    assert sg[("object-in-cup", "pen", "aba", "C")]["subgoal_name"] == "in mug"
    assert {r[3] for r in sg if r[0] == "object-in-cup"} == {"A", "B", "C"}


def test_groups_feedback_retrieval_csv(report: tuple[Path, Path, str]) -> None:
    _, figures, _ = report
    g = {(r["task"], r["group"], r["variant"]): r for r in read_csv(figures / "groups.csv")}
    assert int(g[("sweep-trash", "OOD object", "aba")]["successes"]) == 3
    assert int(g[("object-in-cup", "OOD object", "dino-embed")]["n"]) == N
    fb = {(r["task"], r["condition"], r["variant"]): r for r in read_csv(figures / "feedback.csv")}
    assert set(r[2] for r in fb) == {"aba", "aba-cv"}
    r = fb[("sweep-trash", "doritos", "aba")]
    assert float(r["requests_mean"]) == 2.5
    assert float(r["requests_se"]) == pytest.approx(math.sqrt(5 / 3) / 2, abs=1e-4)
    assert float(r["pct_of_steps"]) == pytest.approx(100 * 10 / 320, abs=1e-3)
    assert float(r["paper_requests_mean"]) == 5.2  # the paper's doritos number sits next to it
    assert r["paper_requests_se"] == "1.16"
    rt = read_csv(figures / "retrieval.csv")
    assert {r["variant"] for r in rt} == {"policy-embed", "dino-embed"}
    for r in rt:
        assert float(r["precision"]) == pytest.approx(1.0 if r["success"] == "1" else 0.2)
        assert r["steps_with_aba_set"] == "3"
    bins = {(r["scope"], r["variant"], r["precision_bin"]): r for r in read_csv(figures / "retrieval-bins.csv")}
    top = bins[("all tasks and conditions", "policy-embed", "[0.8, 1.0]")]
    low = bins[("all tasks and conditions", "policy-embed", "[0.2, 0.4)")]
    n_success = sum(ks[1] for ks in SUCCESSES.values())
    assert int(top["n"]) == int(top["successes"]) == n_success
    assert int(low["n"]) == len(SUCCESSES) * N - n_success and int(low["successes"]) == 0


def test_markdown_content(report: tuple[Path, Path, str]) -> None:
    _, _, md = report
    assert md.startswith("# Results")
    assert "`aba lab eval --episodes 4 --report`" in md
    assert "4 rollout(s) per condition × variant cell" in md
    assert "Seeds: 10100–10103" in md and "Records digest: `" in md
    assert re.search(r"Code: git (`[0-9a-f]+`|unknown)", md)
    assert "DINOEmbed (EfficientNet-Lite0 stand-in)" in md
    # main table cell: 3/4 → 75 % with its Wilson interval
    lo, hi = wilson(3, 4)
    assert f"75 % [{100 * lo:.0f}–{100 * hi:.0f}]" in md
    # the paper's numbers next to the measured ones
    assert "5.2 ± 1.16" in md and "≈ +76" in md and "36.7 %" in md
    for section in ("## How this was produced", "## Task success per condition", "## Sub-goal success",
                    "## Task success per condition group", "## Expert feedback requests", "## Retrieval analysis",
                    "## Checks", "## Discussion", "**Caveats.**"):
        assert section in md, section
    # generated discussion: Vanilla succeeds on a novel object (doritos 4/4), named with its twin
    assert "Vanilla already succeeds on novel object(s) — `doritos` 100 % [51–100] (4/4) (the expert pairs it with m&ms)" in md


def test_checks_flag_planted_violations(report: tuple[Path, Path, str]) -> None:
    _, _, md = report
    checks = md.split("## Checks", 1)[1].split("## Discussion", 1)[0]
    lines = checks.splitlines()

    def block(title_part: str) -> list[str]:
        i = next(i for i, line in enumerate(lines) if line.startswith("- ") and title_part in line)
        out = [lines[i]]
        for line in lines[i + 1:]:
            if not line.startswith("  - "):
                break
            out.append(line)
        return out

    b = block("ABA ≥ every baseline")
    assert "**FAIL**" in b[0]
    assert any("sweep-trash / OOD object: ABA 75 % (" in line and "< Vanilla 100 % (" in line and "intervals" in line
               for line in b[1:])
    assert not any("object-in-cup" in line for line in b[1:])
    b = block("ABA ≥ 90 %")
    assert "**FAIL**" in b[0] and any("sweep-trash / doritos: 75 %" in line and "15 points under" in line
                                      for line in b[1:]) and len(b) == 2
    b = block("ABA ≥ Vanilla on every condition")
    assert "**FAIL**" in b[0] and len(b) == 2 and "sweep-trash / doritos: ABA 75 %" in b[1] and "Vanilla 100 %" in b[1]
    b = block("Vanilla ≥ 90 % on every ID condition")  # paper 3/4 and pen 2/4, and only 4 rollouts each
    assert "**FAIL**" in b[0] and len(b) == 3
    assert "sweep-trash / paper: 75 %" in b[1] and "only 4 rollouts" in b[1] and "15 points under" in b[1]
    assert "object-in-cup / pen: 50 %" in b[2] and "lower bound" in b[2]
    b = block("ABA: feedback")
    assert "**FAIL**" in b[0] and any("object-in-cup / pen-bg: 20.0 %" in line for line in b[1:]) and len(b) == 2
    b = block("ABA-cv ≥ 90 %")  # ABA-cv: pencil 2/4
    assert "**FAIL**" in b[0] and any("object-in-cup / pencil: 50 %" in line for line in b[1:])
    b = block("ABA-cv ≥ every baseline")  # ABA-cv 3/4 on pen vs PolicyEmbed/DINOEmbed 3/4: ties pass
    assert all("ID" not in line for line in b[1:])


def test_image_links_resolve(report: tuple[Path, Path, str]) -> None:
    results_md, _, md = report
    links = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", md)
    assert len(links) == 5
    for link in links:
        assert not Path(link).is_absolute() and link.startswith("../docs/results/eval/")
        assert (results_md.parent / link).resolve().is_file(), link


def test_partial_records_still_report(tmp_path: Path) -> None:
    """A missing variant, missing shadow lists, a missing task: blanks and notes, no error."""
    recs = [r for r in synthetic_records() if r["task"] == "sweep-trash" and r["variant"] != "dino-embed"]
    for r in recs:
        for step in r["retrievals"]:
            step.pop("aba", None)  # records from before the shadow lists existed
        r.pop("group")  # and without the group field
    recs = [r for r in recs if not (r["condition"] == "paper" and r["variant"] == "aba" and r["seed"] > 10101)]
    md_path = write_report(recs, tmp_path / "RESULTS.md", tmp_path / "fig", command="aba lab report results")
    md = md_path.read_text()
    assert "Variants not in these records: DINOEmbed (EfficientNet-Lite0 stand-in)" in md
    assert "No baseline rollouts with ABA's shadow retrievals" in md
    assert "not uniform" in md and "(2/2)" in md  # the short cell shows its counts
    assert not (tmp_path / "fig" / "retrieval.png").exists()
    rows = read_csv(tmp_path / "fig" / "groups.csv")
    assert {r["group"] for r in rows} == {"ID", "OOD background", "OOD object"}  # from the catalogue
    for link in re.findall(r"!\[[^\]]*\]\(([^)]+)\)", md):
        assert (tmp_path / link).is_file()
    # only vanilla, no ABA at all: checks are not evaluated, nothing crashes
    only = [r for r in synthetic_records() if r["variant"] == "vanilla" and r["task"] == "object-in-cup"]
    md = write_report(only, tmp_path / "b" / "R.md", tmp_path / "b", command="x").read_text()
    assert "No ABA rollouts in these records" in md and "not evaluated" in md


def test_previous_checkpoints_section(tmp_path: Path) -> None:
    """--previous: the cells of a task whose policy changed, old vs new, significance by interval overlap."""
    new = synthetic_records()
    for r in new:
        r["policy"] = {"sha256": "new000000000" if r["task"] == "object-in-cup" else "same00000000", "step": 4000}
    old = []
    for r in synthetic_records():
        r["policy"] = ({"sha256": "old000000000", "step": 2000} if r["task"] == "object-in-cup"
                       else {"sha256": "same00000000", "step": 4000})
        if r["task"] == "object-in-cup" and r["condition"] == "pencil" and r["variant"] == "aba":
            r["success"] = False  # previously 0/4 → now 4/4: the intervals [0–49] and [51–100] do not overlap
        old.append(r)
    md = write_report(new, tmp_path / "R.md", tmp_path / "fig", command="x", previous=old).read_text()
    sec = md.split("## Compared with the previous checkpoints", 1)[1].split("## Discussion", 1)[0]
    assert "**object-in-cup**: previous `old000000000` step 2000 → now `new000000000` step 4000" in sec
    assert "sweep-trash" not in sec  # its policy did not change
    assert "| `pencil` | OOD object | ABA | 0 % [0–49] (0/4) | 100 % [51–100] (4/4) | +100* |" in sec
    assert "| `pen` | ID | Vanilla | 50 % [15–85] (2/4) | 50 % [15–85] (2/4) | +0 |" in sec
    with pytest.raises(ReleaseError):
        bad = [dict(r, seed=1000, split="validation") for r in old]
        write_report(new, tmp_path / "R2.md", tmp_path / "fig2", command="x", previous=bad)
