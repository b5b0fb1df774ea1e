"""``aba lab summary``: success per cell of validation/tuning record folders and selection runs."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from aba_lab.report.summary import summarize


def _write(path: Path, lines: list[dict]) -> None:
    path.mkdir(parents=True, exist_ok=True)
    (path / "records.jsonl").write_text("".join(json.dumps(x) + "\n" for x in lines))


def test_cells_splits_and_selection(tmp_path: Path) -> None:
    pol = {"sha256": "abc123def456", "step": 2000}
    recs = [{"key": f"object-in-cup/pen/vanilla/{s}", "task": "object-in-cup", "condition": "pen", "variant": "vanilla",
             "seed": s, "success": s % 4 != 0, "policy": pol, "split": "validation"} for s in range(4000, 4008)]
    recs.append({"key": "object-in-cup/pen/aba/1000", "task": "object-in-cup", "condition": "pen", "variant": "aba",
                 "seed": 1000, "success": True, "policy": pol})  # an old record without its split: from the seed
    _write(tmp_path / "a", recs)
    run = tmp_path / "run"
    run.mkdir()
    (run / "selection.jsonl").write_text(json.dumps(
        {"step": 1000, "sha256": "fff", "split": "validation", "seeds": [3000, 3019], "episodes": 20,
         "successes": {"pen": 17, "marker": 20}, "total": 37, "of": 40}) + "\n")
    md = summarize([tmp_path / "a", run])
    assert "| validation | 4000–4007 | `abc123def456`@2000 | object-in-cup | pen | vanilla | 75 % [41–93] (6/8) |" in md
    assert "| validation | 1000–1000 |" in md and "| aba | 100 % [21–100] (1/1) |" in md
    assert "`fff`@1000 | pen 85 % [64–95] (17/20), marker 100 % [84–100] (20/20) | 37/40 |" in md
    with pytest.raises(FileNotFoundError, match="nothing-here"):
        summarize([tmp_path / "nothing-here"])
