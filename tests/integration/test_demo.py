"""The main job (`make demo` → `aba demo`), one episode per condition and method, end to end."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

from ..conftest import ROOT


def test_demo_runs_vanilla_and_aba_and_writes_records_and_gifs(tmp_path: Path) -> None:
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"), OMP_WAIT_POLICY="PASSIVE", COLUMNS="160")
    res = subprocess.run([sys.executable, "-m", "aba", "demo", "--episodes", "1", "--out", str(tmp_path)],
                         cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    doc = json.loads((tmp_path / "demo.json").read_text())
    cells = {(r["task"], r["condition"], r["method"]) for r in doc["results"]}
    assert cells == {(t, c, m) for t, c in (("sweep-trash", "mms-bg"), ("object-in-cup", "pencil"))
                     for m in ("vanilla", "aba")}
    for r in doc["results"]:
        (ep,) = r["episodes"]
        assert ep["steps"] > 0 and not ep["reason"].startswith("error")
        if r["method"] == "aba":
            assert ep["feedback_requests"] >= 1 and ep["interventions"] >= 1
    assert len(doc["gifs"]) == 2 and all(Path(g).stat().st_size > 10_000 for g in doc["gifs"])
    assert "feedback" in res.stdout and "pencil" in res.stdout
