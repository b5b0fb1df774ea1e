"""``aba bench aba`` with tiny counts: the report's structure and sanity, never its speed."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
import typer
from typer.testing import CliRunner

from aba.app import bench_aba
from aba.app.bench_aba import run_benchmark, wait_until_quiet

ROOT = Path(__file__).resolve().parents[1]
CKPT = ROOT / "checkpoints"


def _app() -> typer.Typer:
    """``bench aba`` as aba/app/cli.py registers it (``bench_app.command("aba")(bench_aba.command)``)."""
    app, bench = typer.Typer(), typer.Typer()
    bench.command("aba")(bench_aba.command)
    bench.command("noop")(lambda: None)  # a second command keeps "aba" a subcommand
    app.add_typer(bench, name="bench")
    app.command("noop")(lambda: None)
    return app


def _positive_stats(s: dict) -> None:
    assert s["n"] > 0 and 0 < s["p50"] <= s["p99"] <= s["max"]


def test_in_process_report_on_shipped_checkpoints() -> None:
    rep = run_benchmark(tasks=("sweep-trash",), backends=("sim",), checkpoints=CKPT, detector_queries=20, queries=3,
                        seeds=1, stride=10, max_per_seed=3, services=False, progress=False)
    assert rep["machine"]["cpu_count"] >= 1 and len(rep["load_before"]) == len(rep["load_after"]) == 3
    assert rep["machine"]["zenoh"] == {"runtime": os.environ["ZENOH_RUNTIME"], "shared_memory": True}
    q = rep["queries"]["sweep-trash"]
    assert q["condition"] == "doritos" and q["observations"] == 3
    det = rep["detector"]["sweep-trash"]["inprocess"]
    assert det["bank_rows"] > 0 and det["dim"] > 0 and 0 <= det["ood_fraction"] <= 1
    _positive_stats(det["latency_us"])
    m = rep["matcher"]["sweep-trash"]["inprocess"]["sim"]
    assert m["candidates"] == 100  # λ_q off: one candidate per shipped ID trajectory
    _positive_stats(m["latency_ms"])
    assert {"proprio_filter", "segment", "align", "modes", "total"} <= set(m["steps_ms"])
    t = rep["targets"]
    assert set(t) == {"detector/sweep-trash/inprocess_p50_us", "matcher/sweep-trash/sim/inprocess_p50_ms", "all_pass"}
    assert all(isinstance(v["pass"], bool) for k, v in t.items() if k != "all_pass")
    json.dumps(rep)  # the report is JSON as it is


def test_wait_until_quiet_returns_at_once_without_waiting() -> None:
    seen = wait_until_quiet(0.0)
    assert seen["waited_s"] < 30 and isinstance(seen["busy_at_start"], list)
    assert seen["activity_at_start"]["busy_cores"] >= 0 and isinstance(seen["quiet"], bool)


@pytest.mark.integration
@pytest.mark.slow
def test_cli_through_the_services_and_the_pool(tmp_path: Path) -> None:
    out = tmp_path / "bench.json"
    argv = ["bench", "aba", "--task", "sweep-trash", "--backend", "sim", "--checkpoints", str(CKPT),
            "--detector-queries", "10", "--detector-service-queries", "5", "--queries", "2", "--service-queries", "2",
            "--seeds", "1", "--stride", "20", "--pool-task", "sweep-trash", "--pool-backend", "sim",
            "--pool-requests", "6", "--pool-threads", "2", "--pool-repeats", "3", "--quiet", "--out", str(out)]
    r = CliRunner().invoke(_app(), argv)
    assert r.exit_code == 0, r.output
    rep = json.loads(out.read_text())
    assert rep == json.loads(r.stdout)
    _positive_stats(rep["detector"]["sweep-trash"]["service"]["round_trip_us"])
    svc = rep["matcher"]["sweep-trash"]["service"]["sim"]
    assert svc["candidates"] == 100
    _positive_stats(svc["round_trip_ms"])
    pool = rep["pool"]["backends"]["sim"]
    for n in ("1", "2"):
        p = pool[n]
        assert p["workers"] == int(n) and p["completed"] == 6 and p["errors"] == 0 and p["requests_per_s"] > 0
        assert sum(p["served_per_worker"].values()) == 6
        assert p["cpu"]["wall_s"] > 0 and set(p["cpu"]["processes_cores"]) >= {f"matcher-{i}" for i in range(int(n))}
    assert len(pool["2"]["served_per_worker"]) == 2  # both workers served
    assert pool["ratio"] > 0 and "pool/sim/ratio_2_over_1" in rep["targets"]
    # the detector's own time per query (from its status) is part of the round trip
    det = rep["detector"]["sweep-trash"]["service"]
    assert 0 < det["service_time_us_mean"] < det["round_trip_us"]["max"]
    # interleaved rounds on one system, the order alternating: the ratio is their median
    assert rep["pool"]["round_order"] == [[1, 2], [2, 1], [1, 2]]
    assert len(pool["rounds_ratio"]) == 3 and len(pool["1"]["rounds_requests_per_s"]) == 3
    assert len(pool["2"]["rounds_steal_cores"]) == 3 and all(x >= 0 for x in pool["2"]["rounds_steal_cores"])
    assert pool["diagnosis"]["steal_cores_max"] >= 0
    assert pool["2"]["rounds_retries"] == [0, 0, 0] and len(pool["2"]["rounds_latency_max_ms"]) == 3
    assert len(pool["2"]["rounds_worker_cores"]) == 3 and all(c > 0 for c in pool["2"]["rounds_worker_cores"])
    assert len(pool["1"]["rounds_requests_per_worker_core_s"]) == 3
    assert sorted(pool["rounds_ratio"])[1] == pytest.approx(pool["ratio"], abs=1e-3)
    assert rep["queries"]["sweep-trash"]["cache_hits_possible"] in (True, False)


@pytest.mark.parametrize("argv", [["--backend", "gpu"], ["--task", "nope"], ["--pool-threads", "0"],
                                  ["--checkpoints", "/nonexistent"]])
def test_cli_refuses_bad_options(argv: list[str]) -> None:
    r = CliRunner().invoke(_app(), ["bench", "aba", *argv, "--no-services", "--quiet"])
    assert r.exit_code == 2, r.output
