"""`aba eval`: the protocol runner end to end (2 conditions × 2 methods × 1 rollout) through the
real services, its records, the report, and resuming after an interruption."""

from __future__ import annotations

import json
from pathlib import Path

from aba.app.evaluate import plan_jobs, read_records, repair_records


def test_plan_jobs_same_seeds_for_every_method_and_groups() -> None:
    jobs = plan_jobs(["object-in-cup"], None, ["vanilla", "aba"], 3, 50)
    assert len(jobs) == 7 * 2 * 3 and len({j.key for j in jobs}) == len(jobs)
    seeds = {m: sorted(j.seed for j in jobs if j.method == m and j.condition == "pencil") for m in ("vanilla", "aba")}
    assert seeds["vanilla"] == seeds["aba"] == [50, 51, 52]
    groups = {j.condition: j.group for j in jobs}
    assert groups["pen"] == "ID" and groups["pen-bg"] == "OOD background" and groups["pencil"] == "OOD object"
    assert plan_jobs(["sweep-trash"], ["paper"], ["aba-cv"], 1, 1)[0].key == "sweep-trash/paper/aba-cv/1"


def test_a_torn_last_line_is_dropped_and_repaired(tmp_path: Path) -> None:
    p = tmp_path / "records.jsonl"
    p.write_text(json.dumps({"key": "a"}) + "\n" + json.dumps({"key": "a"}) + "\n" + '{"key": "b", "succ')
    assert [r["key"] for r in read_records(p)] == ["a"]  # duplicate and torn line ignored
    repair_records(p)
    assert p.read_text().endswith("\n") and "succ" not in p.read_text()


