"""`aba bench tools`, one pair: the benchmark runs its episodes through real services with the real
`aba record` and `aba monitor` attached, and reports what it measured (no time is asserted: the
numbers are the benchmark's, in docs/results/bench-tools.json)."""

from __future__ import annotations

from pathlib import Path

from aba_lab.bench.tools import run

from ..conftest import ROOT


def test_bench_record_measures_a_pair_with_and_without_the_recorder(tmp_path: Path) -> None:
    doc = run(ROOT / "checkpoints", "sweep-trash", "doritos", "aba", pairs=1, seed=1000, out_dir=tmp_path)
    rows = doc["episodes"]
    assert [r["recorded"] for r in rows] == [False, True]
    assert all(r["steps"] > 0 and r["wall_s"] > 0 and r["monitor_cpu_core"] >= 0 for r in rows)
    recorded = rows[1]
    assert recorded["recorded_messages"] > recorded["steps"]  # every observation, and more
    assert recorded["recorder_dropped"] == 0 and recorded["recorder_cpu_core"] > 0
    assert set(doc["checks"]) == {"recorder_overhead_le_5pct", "monitor_le_5pct_core"}
    assert not list(tmp_path.glob("*.mcap"))  # the recordings were removed
