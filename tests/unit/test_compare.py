"""``aba lab compare``: two runs of the same rollouts are alike when their outcome fields agree;
a changed outcome, a missing rollout or a description given differently is named."""

from __future__ import annotations

from aba_lab.eval.compare import differences


def _rec(key: str, success: bool = True, steps: int = 40, text: str = "match pencil with pen",
         wall: float = 1.0) -> dict:
    return {"key": key, "success": success, "subgoals": {"A": True}, "steps": steps, "reason": "done",
            "wall_s": wall, "descriptions": [{"step": 3, "text": text, "latency_s": wall}]}


def test_timings_do_not_count_but_outcomes_do() -> None:
    before = [_rec("a"), _rec("b"), _rec("c")]
    same = differences(before, [_rec("a", wall=9.0), _rec("b", wall=0.1), _rec("c")])
    assert same == {"only_before": [], "only_after": [], "compared": 3, "changed": {}}
    d = differences(before, [_rec("a", success=False, steps=50), _rec("b", text="match pencil with marker"),
                             _rec("d")])
    assert d["only_before"] == ["c"] and d["only_after"] == ["d"] and d["compared"] == 2
    assert set(d["changed"]["a"]) == {"success", "steps"} and set(d["changed"]["b"]) == {"descriptions"}
