"""``aba lab layouts``: a record's initial layout from its seed, and the tables over them."""

from __future__ import annotations

import json
from pathlib import Path

from aba_lab.report.layouts import Layout, bin_table, closing_tcp, grasp_table, layouts
from services.sim.tasks import CUP_X_RANGE


def _records(folder: Path, rows: list[tuple[int, bool]]) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    with (folder / "records.jsonl").open("w") as f:
        for seed, ok in rows:
            f.write(json.dumps({"task": "object-in-cup", "condition": "pen", "method": "vanilla", "seed": seed,
                                "success": ok, "subgoals": {}, "key": f"object-in-cup/pen/vanilla/{seed}"}) + "\n")
    return folder


def test_layout_comes_from_the_seed(tmp_path: Path) -> None:
    folder = _records(tmp_path / "a", [(5000, True), (5001, False)])
    other = _records(tmp_path / "b", [(5000, True)])
    rows = layouts([folder, other], "object-in-cup", "pen")
    assert len(rows) == 3 and [r.success for r in rows] == [True, False, True]
    assert [r.folder for r in rows] == [str(folder), str(folder), str(other)]
    assert all(CUP_X_RANGE[0] <= r.x <= CUP_X_RANGE[1] for r in rows)
    assert (rows[0].x, rows[0].yaw_deg) == (rows[2].x, rows[2].yaw_deg) and rows[0].x != rows[1].x  # the same seed, the same layout
    assert all(abs(r.yaw_deg - 90) < 11 for r in rows)
    assert rows[0].grasp_z_mm is None  # no recordings in the folder
    assert rows[0].recording == folder / "recordings" / "object-in-cup-pen-vanilla-5000.mcap"
    assert closing_tcp(folder / "recordings" / "missing.mcap") is None


def test_tables() -> None:
    rows = [Layout(i, i % 3 != 0, 0.43 + 0.01 * i, 0.0, 90.0, "f", 30.0, 0.0, 5.0 if i % 3 else 10.0)
            for i in range(15)]
    bins = bin_table(rows, bins=3)
    assert "(3/5)" in bins and "(4/5)" in bins
    assert bins.count("\n") == 4  # header, separator and three bins
    grasps = grasp_table(rows)
    assert "| `f` | success | 10 | 5.0 [5.0–5.0]" in grasps and "| `f` | failure | 5 | 10.0 [10.0–10.0]" in grasps
    assert grasp_table([Layout(1, True, 0.5, 0.0, 90.0, "f")]) == ""


def test_closing_step_is_where_the_fingers_are_half_closed() -> None:
    from types import SimpleNamespace

    import numpy as np

    from aba_lab.report.layouts import closing_step

    widths = [0.08, 0.08, 0.07, 0.05, 0.039, 0.01, 0.009]
    obs = [SimpleNamespace(proprio=np.array([0, 0, 0.01, 0, 0, 0, 0, 0, 0, w])) for w in widths]
    assert closing_step(obs) == 4
    assert closing_step(obs[:4]) is None and closing_step([]) is None
