"""``aba bench aba`` with tiny counts: the report's structure and sanity, never its speed."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
from typer.testing import CliRunner

from aba.cli.main import app
from aba_domain.embedding_bank import BANK_FILE, load_bank

from ..conftest import CKPT
from ..support import assert_positive_stats


@pytest.mark.slow
def test_cli_through_the_services_and_the_pool(tmp_path: Path) -> None:
    out = tmp_path / "bench.json"
    argv = ["bench", "aba", "--task", "sweep-trash", "--backend", "sim", "--checkpoints", str(CKPT),
            "--detector-queries", "10", "--detector-service-queries", "5", "--queries", "2", "--service-queries", "2",
            "--seeds", "1", "--stride", "20", "--pool-task", "sweep-trash", "--pool-backend", "sim",
            "--pool-requests", "30", "--pool-threads", "2", "--pool-repeats", "3", "--quiet", "--out", str(out)]
    r = CliRunner().invoke(app, argv)
    assert r.exit_code == 0, r.output
    rep = json.loads(out.read_text())
    assert rep == json.loads(r.stdout)
    assert_positive_stats(rep["detector"]["sweep-trash"]["service"]["round_trip_us"])
    svc = rep["matcher"]["sweep-trash"]["service"]["sim"]
    assert svc["candidates"] == load_bank(CKPT / "sweep-trash" / BANK_FILE).num_episodes  # one per ID trajectory
    assert_positive_stats(svc["round_trip_ms"])
    pool = rep["pool"]["backends"]["sim"]
    for n in ("1", "2"):
        p = pool[n]
        assert p["workers"] == int(n) and p["completed"] == 30 and p["errors"] == 0 and p["requests_per_s"] > 0
        assert sum(p["served_per_worker"].values()) == 30
        assert p["cpu"]["wall_s"] > 0 and set(p["cpu"]["processes_cores"]) >= {f"matcher-{i}" for i in range(int(n))}
        # per thread ('<tid> <name>') of every matcher worker, the idle one's too; a worker that served
        # a third of the requests shows a busy thread (CPU time is counted in 10 ms clock ticks: 6
        # requests in a 30 ms window could round a worker's threads to 0)
        threads = p["cpu"]["worker_threads_cores"]
        assert set(threads) == {"matcher-0", "matcher-1"}
        assert all(threads[w] for w, k in p["served_per_worker"].items() if k >= 10), (p["served_per_worker"], threads)
        assert all(re.fullmatch(r"\d+ .+", t) and c >= 0.005 for d in threads.values() for t, c in d.items())
    assert len(pool["2"]["served_per_worker"]) == 2  # both workers served
    assert pool["ratio"] > 0 and "pool/sim/ratio_2_over_1" in rep["targets"]
    # the detector's own time per timed query (from its status, read after the warm-up) is part of its round trip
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
