"""Seed discipline: the splits are disjoint, the report refuses non-test records, and the release
check fails on records of another split or checkpoint, duplicates, or a RESULTS.md from others."""

from __future__ import annotations

from pathlib import Path

import pytest

from aba.records import read_records
from aba_domain.seeds import TEST, VALIDATION, check_demonstration_seed, split_of
from aba_lab.eval.protocol import EvalSettings, policy_identity
from aba_lab.release import RECORDS, ReleaseError, records_digest, refuse_non_test, release_problems
from aba_lab.report import write_report

from ..conftest import CKPT


def _record(seed: int, task: str = "sweep-trash", **extra: object) -> dict:
    return {"key": f"{task}/paper/vanilla/{seed}", "task": task, "condition": "paper", "method": "vanilla",
            "variant": "vanilla", "group": "ID", "seed": seed, "split": split_of(seed), "success": True,
            "subgoals": {"A": True, "B": True}, "subgoal_names": {"A": "aligned", "B": "swept"}, "steps": 40,
            "policy": policy_identity(CKPT / task), **extra}


def test_the_splits_are_disjoint_and_collection_stays_out_of_them() -> None:
    assert VALIDATION.stop <= TEST.start
    assert split_of(1000) == "validation" and split_of(TEST.start) == "test" and split_of(5) == "other"
    assert check_demonstration_seed(3) == 3 and check_demonstration_seed(100_003 + 7) == 100_010
    with pytest.raises(ValueError, match="validation split"):
        check_demonstration_seed(VALIDATION.start)


def test_eval_settings_keep_their_seeds_inside_the_split() -> None:
    assert EvalSettings(split="test").first_seed == TEST.start
    with pytest.raises(ValueError, match="not all in the test split"):
        EvalSettings(split="test", seed=TEST.stop - 5, episodes=10)
    with pytest.raises(ValueError, match="not all in the validation split"):
        EvalSettings(seed=42)


def test_the_report_refuses_validation_records(tmp_path: Path) -> None:
    with pytest.raises(ReleaseError, match="not from the test split"):
        write_report([_record(1000)], tmp_path / "RESULTS.md", tmp_path / "fig", command="aba lab eval")
    with pytest.raises(ReleaseError, match="1 of 2"):  # a record whose split says test but whose seed does not
        refuse_non_test([_record(TEST.start), {**_record(TEST.start + 1), "seed": 1001}])


def test_release_check_names_each_problem(tmp_path: Path) -> None:
    good = [_record(TEST.start + i) for i in range(3)]
    md = write_report(good, tmp_path / "RESULTS.md", tmp_path / "fig", command="aba lab eval --split test").read_text()
    assert f"Records digest: `{records_digest(good)}`" in md
    assert release_problems(good, md, CKPT) == []
    assert any("not a test-split record" in p for p in release_problems([*good, _record(2000)], md, CKPT))
    assert any("recorded twice" in p for p in release_problems([*good, good[0]], md, CKPT))
    other = [*good[:2], {**good[2], "policy": {"sha256": "0123456789ab", "step": 1}}]
    assert any("shipped sweep-trash checkpoint" in p for p in release_problems(other, md, CKPT))
    assert any("other records" in p for p in release_problems(good[:2], md, CKPT))


def test_the_committed_results_are_a_release_of_the_shipped_checkpoints() -> None:
    """RESULTS.md and its records as committed: test seeds, the shipped checkpoints, these records."""
    root = CKPT.parent
    records = read_records(root / RECORDS)
    assert records, f"no records in {RECORDS}"
    assert release_problems(records, (root / "RESULTS.md").read_text(), CKPT) == []
