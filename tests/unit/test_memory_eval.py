"""``aba lab eval --expert-memory``'s plan and summary: validation seeds only, both arms of every OOD
condition, and the summary's numbers computed from the records (first episode vs the rest,
nothing-to-add questions, proposal outcomes against the oracle's file)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from aba_lab.eval.memory import plan, proposal_outcome, write_summary


def test_plan_covers_both_arms_of_every_ood_condition_on_validation_seeds() -> None:
    seqs = plan(["object-in-cup"], None, 20, 1000)
    assert {s.arm for s in seqs} == {"memory", "no-memory"}
    assert {s.condition for s in seqs} == {"pen-bg", "marker-bg", "pencil", "battery", "block"}
    assert seqs[0].keys[0].endswith("/1000") and len(seqs[0].keys) == 20
    with pytest.raises(ValueError, match="validation"):
        plan(["object-in-cup"], ["pencil"], 20, 10_000)  # the test split is never used here


def _record(arm: str, index: int, descriptions: list[dict], success: bool = True) -> dict:
    asked = sum(d.get("expert") != "memory" for d in descriptions)
    return {"key": f"{arm}/object-in-cup/pencil/{1000 + index}", "arm": arm, "index": index, "task": "object-in-cup",
            "condition": "pencil", "seed": 1000 + index, "success": success, "feedback_requests": asked,
            "memory_answers": len(descriptions) - asked, "descriptions": descriptions}


def _d(reason: str, text: str, expert: str = "oracle", proposal: str = "") -> dict:
    return {"step": 0, "reason": reason, "text": text, "timed_out": False, "error": "", "expert": expert,
            "proposal": proposal}


def test_summary_numbers_come_from_the_records(tmp_path: Path) -> None:
    full = "match pencil with pen\nalign left and right edges of pencil with pen"
    rows = [
        _record("memory", 0, [_d("no-description", "match pencil with pen", proposal="match pencil with pen"),
                              _d("high-entropy", full)]),
        _record("memory", 1, [_d("no-description", full, "memory"), _d("high-entropy", full, "memory")]),  # settled
        _record("memory", 2, [_d("no-description", full, "memory"), _d("high-entropy", full)]),  # nothing added
        _record("no-memory", 0, [_d("no-description", "match pencil with pen", proposal="match pencil with marker")]),
        _record("no-memory", 1, [_d("no-description", "match pencil with pen")]),  # no proposal
        _record("no-memory", 2, [_d("no-description", "match pencil with pen", proposal="match pencil with pen")],
                success=False),
    ]
    (tmp_path / "records.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    text = write_summary(tmp_path).read_text()
    summary = json.loads((tmp_path / "summary.json").read_text())
    mem = next(r for r in summary["sequences"] if r["arm"] == "memory")
    assert mem["first_requests"] == 2 and mem["rest_requests"] == 0.5 and mem["rest_memory"] == 1.5
    assert mem["rest_unchanged"] == 0.5 and mem["rest_settled"] == 0.5 and mem["success"] == 1.0
    [prop] = summary["proposals"]
    assert (prop["questions"], prop["correct"], prop["wrong"], prop["none"]) == (4, 2, 1, 1)
    assert prop["oracle"] == "pen" and prop["most_often"] == "pen" and prop["names_oracle"]
    assert "requests after the first 0.50 ✓" in text and "100% vs 67% without" in text
    assert "**1 of 1**" in text


def test_proposal_outcome_of_an_episode_without_a_question() -> None:
    expected = {("object-in-cup", "pencil"): "pen"}
    assert proposal_outcome(_record("memory", 1, []), expected) is None
    assert proposal_outcome(_record("memory", 1, [_d("no-description", "x", "memory")]), expected) is None
    assert proposal_outcome(_record("m", 0, [_d("no-description", "t", proposal="teleport")]), expected) == "wrong"


@pytest.mark.parametrize(("argv", "fragment"), [
    (["--split", "test", "--episodes", "2"], "validation seeds only"),
    (["--seed", "9999", "--episodes", "5"], "validation"),
])
def test_cli_refuses_seeds_outside_validation(tmp_path: Path, argv: list[str], fragment: str) -> None:
    from typer.testing import CliRunner

    from aba.cli.main import app

    r = CliRunner().invoke(app, ["lab", "eval", "--expert-memory", "--out", str(tmp_path), *argv])
    assert r.exit_code == 2 and fragment in " ".join(r.output.split()), r.output
    assert not (tmp_path / "records.jsonl").exists()
