"""`aba lab chaos` end to end, scaled down: a supervised system on 127.0.0.1 is fuzzed on every key,
loaded by two controllers at once, and SIGKILLed three times while episodes run; chaos.json and
RELIABILITY.md come out of the measured run. (The full run, ≥ 50 faults and 10,000 malformed
messages per key, is the command in RELIABILITY.md.) Real processes, real Zenoh; the command ends
every process it started by its pid."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from ..conftest import ROOT


def test_aba_chaos_measures_faults_fuzz_and_load(tmp_path: Path) -> None:
    out, report = tmp_path / "chaos", tmp_path / "RELIABILITY.md"
    cmd = [sys.executable, "-m", "aba", "lab", "chaos", "--out", str(out),
           "--faults", "3", "--every", "3", "--max-minutes", "8", "--fuzz-per-key", "40", "--load", "1,2",
           "--load-seconds", "4", "--episode", "sweep-trash/doritos/aba", "--checkpoints", str(ROOT / "checkpoints"),
           "--cpus", "0,1"]
    # --max-minutes 8 bounds the run; inside pytest's 600 s per test (pyproject), so this bound is the one that fires
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=560)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    doc = json.loads((out / "chaos.json").read_text())

    faults = doc["faults"]
    assert len(faults["faults"]) == 3 and faults["failure"] is None
    assert all(f["recovery_s"] is not None for f in faults["faults"]), faults["faults"]
    for f in faults["faults"]:  # every victim was restarted by the launcher
        assert faults["restarts"][f["instance"]] >= 1
    assert faults["episodes"], "no episode ran"
    for e in faults["episodes"]:
        assert e["ended"] in ("completed", "sim lost"), e
        assert (e["lost"], e["duplicated"], e["out_of_order"]) == (0, 0, 0), e
        assert e["seen"] >= 1

    fuzz = doc["fuzz"]
    assert fuzz["per_key"] == 40 and len(fuzz["targets"]) >= 10
    assert all(t["sent"] == 40 and t.get("accepted", 0) == 0 for t in fuzz["targets"].values()), fuzz["targets"]
    assert all(i["alive"] for i in fuzz["instances"].values()), fuzz["instances"]

    assert [x["controllers"] for x in doc["load"]] == [1, 2]
    assert all(x["chunks"] > 0 and x["errors"] == 0 for x in doc["load"]), doc["load"]

    subprocess.run([sys.executable, "-m", "aba", "lab", "report", "reliability", "--out", str(out), "--report",
                    str(report)], cwd=ROOT, check=True, capture_output=True, timeout=120)
    text = report.read_text()
    assert "| ≥ 50 faults injected | **FAIL** | 3 |" in text  # the scaled-down run says it is short of the target
    assert "| zero control steps lost or executed twice (sim's step audit) | pass |" in text
    assert "## Fuzz" in text and "## Load" in text
    # regenerated from the JSON alone, the same report
    again = tmp_path / "again.md"
    subprocess.run([sys.executable, "-m", "aba", "lab", "report", "reliability", "--out", str(out), "--report",
                    str(again)], cwd=ROOT, check=True, capture_output=True, timeout=120)
    assert again.read_text() == text
