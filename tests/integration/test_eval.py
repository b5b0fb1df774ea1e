"""`aba lab eval`: the protocol runner end to end (2 conditions × 2 methods × 1 rollout) through the
real services on test seeds, its records, the report, resuming after an interruption, and the test
ledger refusing the same test seeds for the same checkpoint again."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from aba.records import read_records

from ..conftest import ROOT

ARGS = ["--tasks", "sweep-trash", "--conditions", "paper", "--conditions", "doritos", "--methods", "vanilla",
        "--methods", "aba", "--episodes", "1", "--workers", "1", "--split", "test"]
KEYS = {f"sweep-trash/{c}/{m}/10000" for c in ("paper", "doritos") for m in ("vanilla", "aba")}


def _eval(out: Path, *extra: str) -> subprocess.Popen:
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"), OMP_WAIT_POLICY="PASSIVE")
    ledger = out.parent / "test-ledger.jsonl"  # never the repository's ledger
    return subprocess.Popen([sys.executable, "-m", "aba", "lab", "eval", *ARGS, "--out", str(out), "--ledger",
                             str(ledger), *extra], cwd=ROOT,
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True)


def test_eval_end_to_end_with_resume_after_interruption(tmp_path: Path) -> None:
    out = tmp_path / "eval"
    proc = _eval(out)
    records = out / "records.jsonl"
    deadline = time.monotonic() + 400
    while time.monotonic() < deadline and proc.poll() is None:
        if records.is_file() and records.read_text().count("\n") >= 1:
            break
        time.sleep(0.2)
    assert proc.poll() is None, proc.communicate()[0][-3000:]
    # interrupt (SIGTERM: a background job may have SIGINT ignored; `aba lab eval` treats both alike),
    # signalling only the process group we started
    os.killpg(proc.pid, signal.SIGTERM)
    try:
        proc.wait(60)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(10)
        pytest.fail("aba lab eval did not exit within 60 s of SIGTERM")
    first = read_records(records)
    assert 1 <= len(first) < len(KEYS)
    resumed = _eval(out)
    log, _ = resumed.communicate(timeout=600)
    assert resumed.returncode == 0, log[-3000:]
    report = subprocess.run([sys.executable, "-m", "aba", "lab", "report", "results", "--out", str(out), "--results-md",
                             str(tmp_path / "RESULTS.md"), "--figures", str(tmp_path / "fig")], cwd=ROOT,
                            capture_output=True, text=True, timeout=300)
    assert report.returncode == 0, report.stdout[-2000:] + report.stderr[-2000:]
    recs = read_records(records)
    lines = [json.loads(x)["key"] for x in records.read_text().splitlines()]
    assert sorted(lines) == sorted(KEYS)  # nothing repeated, nothing dropped
    assert {r["key"] for r in first} <= {r["key"] for r in recs}
    for r in recs:
        assert set(r["subgoals"]) == {"A", "B"} and r["steps"] > 0 and not r["reason"].startswith("error")
        assert r["group"] == ("ID" if r["condition"] == "paper" else "OOD object")
        if r["variant"] == "aba" and r["condition"] == "doritos":
            assert r["feedback_requests"] >= 1 and r["retrievals"]
    shipped = json.loads((ROOT / "checkpoints" / "sweep-trash" / "config.json").read_text())
    assert {(r["policy"]["sha256"], r["policy"]["step"]) for r in recs} == {(shipped["model_sha256"][:12], shipped["step"])}
    md = (tmp_path / "RESULTS.md").read_text()
    assert "doritos" in md and "aba lab report results" in md and shipped["model_sha256"][:12] in md
    assert any((tmp_path / "fig").glob("*.png"))
    ledger = [json.loads(x) for x in (tmp_path / "test-ledger.jsonl").read_text().splitlines()]
    assert sorted(e["key"] for e in ledger) == sorted(KEYS)
    again = _eval(tmp_path / "again")  # the same test seeds, the same checkpoints, a fresh --out
    log, _ = again.communicate(timeout=120)
    assert again.returncode == 1 and "already run with these checkpoints" in log, log[-2000:]


def test_eval_record_all_keeps_one_valid_recording_per_rollout(tmp_path: Path) -> None:
    from mcap.reader import NonSeekingReader, SeekingReader

    from aba.tools.recording_reader import iter_raw, load_recording
    from aba_proto import EpisodeSummary, decode

    out = tmp_path / "eval"
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"), OMP_WAIT_POLICY="PASSIVE")
    res = subprocess.run([sys.executable, "-m", "aba", "lab", "eval", "--tasks", "sweep-trash", "--conditions",
                          "paper", "--methods", "vanilla", "--episodes", "2", "--workers", "1", "--seed", "1000",
                          "--record", "all", "--out", str(out), "--ledger", str(tmp_path / "ledger.jsonl")],
                         cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, (res.stdout + res.stderr)[-3000:]
    recs = {r["key"]: r for r in read_records(out / "records.jsonl")}
    assert set(recs) == {"sweep-trash/paper/vanilla/1000", "sweep-trash/paper/vanilla/1001"}
    files = sorted((out / "recordings").glob("*.mcap"))
    assert [f.name for f in files] == ["sweep-trash-paper-vanilla-1000.mcap", "sweep-trash-paper-vanilla-1001.mcap"]
    for f in files:
        seed = int(f.stem.rsplit("-", 1)[1])
        assert recs[f"sweep-trash/paper/vanilla/{seed}"]["recording"] == f"recordings/{f.name}"
        with f.open("rb") as fh:  # the mcap library: index, every chunk's CRC
            reader = SeekingReader(fh, validate_crcs=True)
            summary = reader.get_summary()
            assert summary is not None and summary.chunk_indexes
            n = sum(1 for _ in reader.iter_messages())
            assert n == summary.statistics.message_count > 0
        with f.open("rb") as fh:  # linearly, with the data section's CRC
            assert sum(1 for _ in NonSeekingReader(fh, validate_crcs=True).iter_messages()) == n
        rec = load_recording(f)
        assert rec.indexed and rec.metadata["aba.recording"]["rollout"] == f"sweep-trash/paper/vanilla/{seed}"
        ns = rec.namespace
        assert ns.startswith("eval0-")
        summaries = [decode(p, EpisodeSummary) for _t, k, p in iter_raw(f) if k == f"aba/{ns}/sim/episode"]
        assert [(s.seed, s.steps) for s in summaries] == [(seed, recs[f"sweep-trash/paper/vanilla/{seed}"]["steps"])]
        assert {f"/{ns}/sim/obs/front/image", f"/{ns}/sim/proprio"} <= {c.topic for c in rec.channels.values()}
