"""The step audit's arithmetic and RELIABILITY.md's checks, on hand-made inputs (the measured
run is ``tests/integration/test_chaos.py``)."""

from __future__ import annotations

import json
from pathlib import Path

from aba_lab.chaos.audit import check_steps
from aba_lab.chaos.report import MAX_RECOVERY_S, MIN_FAULTS, MIN_FUZZ_PER_KEY, checks, render, write_report


def test_a_complete_episode_shows_each_step_once() -> None:
    assert check_steps("e", [0, 1, 2, 3], last=3).clean


def test_a_missing_step_is_lost_and_a_repeated_one_duplicated() -> None:
    c = check_steps("e", [0, 1, 3], last=3)
    assert (c.lost, c.duplicated, c.clean) == (1, 0, False)
    c = check_steps("e", [0, 1, 2, 2, 3], last=3)
    assert (c.lost, c.duplicated, c.out_of_order, c.clean) == (0, 1, 1, False)


def test_an_episode_cut_short_must_be_a_gapless_prefix() -> None:
    assert check_steps("e", [0, 1, 2], last=None).clean
    assert check_steps("e", [], last=None).clean
    assert not check_steps("e", [0, 2], last=None).clean
    assert check_steps("e", [0, 1, 2], last=5).lost == 3  # it said it ran to step 5


def _doc(n_faults: int = MIN_FAULTS, recovery: float = 3.0, lost: int = 0, per_key: int = MIN_FUZZ_PER_KEY,
         alive: bool = True) -> dict:
    faults = [{"instance": f"policy-{i % 2}", "service": "policy", "at_s": float(i), "episode": "e1",
               "recovery_s": recovery} for i in range(n_faults)]
    episodes = [{"episode_id": "e1", "condition": "object-in-cup/pencil/aba", "seed": 6001, "success": True,
                 "ended": "completed", "reason": "", "steps": 10, "seen": 11, "lost": lost, "duplicated": 0,
                 "out_of_order": 0, "retries": {"policy/act": 2}, "recovery_s": 1.0, "faults": n_faults}]
    return {
        "meta": {"command": "aba lab chaos", "json": "x/chaos.json", "out": "x", "git": "`abc`", "machine": "m",
                 "date": "d", "cpus": "all 2", "every_s": 8.0, "seed": 6000, "split": "validation",
                 "episodes": "object-in-cup/pencil/aba", "load_condition": "object-in-cup/pencil/aba"},
        "faults": {"faults": faults, "episodes": episodes, "wall_s": 60.0, "restarts": {}, "failure": None},
        "fuzz": {"per_key": per_key, "seed": 6000, "wall_s": 30.0, "kinds": {"random-bytes": per_key},
                 "targets": {"aba/x/policy/act": {"sent": per_key, "error_codes": {"bad-message": per_key},
                                                  "accepted": 0, "no_reply": 0}},
                 "instances": {"policy-0": {"rss_before_mb": 800, "rss_after_mb": 810, "growth_mb": 10,
                                            "alive": alive}}},
        "load": [{"controllers": 2, "seconds": 5.0, "chunks": 40, "ood_chunks": 40, "errors": 0,
                  "latency_ms_p50": 100.0, "latency_ms_p99": 200.0, "latency_ms_max": 210.0,
                  "chunks_per_s_per_controller": 4.0, "retries": {}, "error_reasons": []}],
    }


def test_a_run_at_the_targets_passes_every_check() -> None:
    assert all(ok for _, ok, _ in checks(_doc()))


def test_each_target_missed_fails_its_check() -> None:
    def failed(doc: dict) -> set[str]:
        return {what for what, ok, _ in checks(doc) if ok is False}

    assert failed(_doc(n_faults=MIN_FAULTS - 1)) == {f"≥ {MIN_FAULTS} faults injected"}
    assert failed(_doc(recovery=MAX_RECOVERY_S + 0.1)) == {f"every recovery within {MAX_RECOVERY_S:g} s"}
    assert failed(_doc(lost=1)) == {"zero control steps lost or executed twice (sim's step audit)"}
    assert failed(_doc(per_key=MIN_FUZZ_PER_KEY - 1)) == {f"≥ {MIN_FUZZ_PER_KEY:,} malformed messages per key"}
    assert failed(_doc(alive=False)) == {"every service alive after the fuzz, no malformed message accepted"}


def test_a_phase_not_run_is_said_so(tmp_path: Path) -> None:
    doc = _doc()
    del doc["fuzz"], doc["load"]
    assert [ok for what, ok, _ in checks(doc) if what in ("fuzz", "load")] == [None, None]
    path = tmp_path / "chaos.json"
    path.write_text(json.dumps(doc))
    write_report(path, tmp_path / "R.md")
    text = (tmp_path / "R.md").read_text()
    assert "| fuzz | not run |" in text and "## Faults" in text and "## Fuzz" not in text
    assert render(_doc()).count("| pass |") == len(checks(_doc())) == 7
