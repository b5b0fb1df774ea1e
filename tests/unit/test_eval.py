"""`aba lab eval`: the protocol runner end to end (2 conditions × 2 methods × 1 rollout) through the
real services, its records, the report, and resuming after an interruption."""

from __future__ import annotations

import json
from pathlib import Path

from aba.records import read_records, repair_records
from aba_lab.eval.protocol import plan_jobs, read_ledger, reconcile_ledger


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




class _Alive:
    def is_alive(self) -> bool:
        return True


def test_a_rollout_that_ended_on_a_service_error_is_kept_aside_not_counted(tmp_path: Path) -> None:
    """The parent's collector: a judged rollout is a record (and a test one goes to the ledger);
    one a service failure ended goes to errors.jsonl, stays out of the ledger, and makes the run
    say so, so that a rerun runs it again."""
    import io
    import queue
    import time

    from rich.console import Console

    from aba_lab.eval.protocol import ERRORS_FILE, _collect

    rq: queue.Queue = queue.Queue()
    ok = {"key": "t/c/vanilla/10000", "split": "test", "success": True, "reason": "success", "policy": {}}
    bad = {"key": "t/c/vanilla/10001", "split": "test", "success": False, "reason": "error: sim lost: gone",
           "policy": {}}
    rq.put(("done", 0, ok))
    rq.put(("done", 0, bad))
    path, ledger = tmp_path / "records.jsonl", tmp_path / "ledger.jsonl"
    done: set[str] = set()
    finished, why = _collect([_Alive()], rq, path, done, 2, Console(file=io.StringIO()), None, time.monotonic(),
                             ledger)
    assert finished == 1 and why is not None and "1 rollout(s) ended on a service error" in why
    assert [r["key"] for r in read_records(path)] == [ok["key"]] and done == {ok["key"]}
    assert [json.loads(x)["key"] for x in (tmp_path / ERRORS_FILE).read_text().splitlines()] == [bad["key"]]
    assert [json.loads(x)["key"] for x in ledger.read_text().splitlines()] == [ok["key"]]


def test_a_test_record_missing_from_the_ledger_is_added_once(tmp_path: Path) -> None:
    """A run stopped between a record and its ledger line: the next run adds the line, and only once."""
    pol = {"sha256": "abc123", "step": 1500}
    test_rec = {"key": "sweep-trash/paper/vanilla/20000", "split": "test", "policy": pol, "success": True}
    val_rec = {"key": "sweep-trash/paper/vanilla/1000", "split": "validation", "policy": pol, "success": False}
    logged = {"key": "sweep-trash/paper/aba/20000", "split": "test", "policy": pol, "success": True}
    ledger = tmp_path / "test-ledger.jsonl"
    ledger.write_text(json.dumps({k: logged[k] for k in ("key", "policy", "success")}) + "\n")
    assert reconcile_ledger([test_rec, val_rec, logged], ledger) == 1
    assert read_ledger(ledger) == {("abc123", test_rec["key"]), ("abc123", logged["key"])}  # no validation seed
    assert reconcile_ledger([test_rec, val_rec, logged], ledger) == 0  # idempotent
    assert len(ledger.read_text().splitlines()) == 2
