"""``aba bench aba`` with tiny counts: the report's structure and sanity, never its speed."""

from __future__ import annotations

import json
import math
import os
import re
import subprocess
import sys
import time

import pytest
from typer.testing import CliRunner

from aba.cli.main import app
from aba_domain.embedding_bank import BANK_FILE, load_bank
from aba_lab.bench.aba import run_benchmark, wait_until_quiet
from aba_lab.bench.aba.machine import BUSY_PATTERN, CpuWindow, busy_processes, process_cpu_s

from ..conftest import CKPT
from ..support import assert_positive_stats


def test_in_process_report_on_shipped_checkpoints() -> None:
    rep = run_benchmark(tasks=("sweep-trash",), backends=("sim",), checkpoints=CKPT, detector_queries=20, queries=3,
                        seeds=1, stride=10, max_per_seed=3, services=False, progress=False)
    assert rep["machine"]["cpu_count"] >= 1 and len(rep["load_before"]) == len(rep["load_after"]) == 3
    assert rep["machine"]["zenoh"] == {"runtime": os.environ["ZENOH_RUNTIME"], "shared_memory": True}
    q = rep["queries"]["sweep-trash"]
    assert q["condition"] == "doritos" and q["observations"] == 3
    det = rep["detector"]["sweep-trash"]["inprocess"]
    assert det["bank_rows"] > 0 and det["dim"] > 0 and 0 <= det["ood_fraction"] <= 1
    assert_positive_stats(det["latency_us"])
    m = rep["matcher"]["sweep-trash"]["inprocess"]["sim"]
    shipped = load_bank(CKPT / "sweep-trash" / BANK_FILE).num_episodes
    assert m["candidates"] == shipped  # λ_q off: one candidate per shipped ID trajectory
    assert_positive_stats(m["latency_ms"])
    assert {"proprio_filter", "segment", "align", "modes", "total"} <= set(m["steps_ms"])
    t = rep["targets"]
    assert set(t) == {"detector/sweep-trash/inprocess_p50_us", "matcher/sweep-trash/sim/inprocess_p50_ms", "all_pass"}
    assert all(isinstance(v["pass"], bool) for k, v in t.items() if k != "all_pass")
    json.dumps(rep)  # the report is JSON as it is


def test_wait_until_quiet_returns_at_once_without_waiting() -> None:
    seen = wait_until_quiet(0.0)
    assert seen["waited_s"] < 30 and isinstance(seen["busy_at_start"], list)
    assert seen["activity_at_start"]["busy_cores"] >= 0 and isinstance(seen["quiet"], bool)


def test_busy_processes_lists_other_long_jobs_not_this_one() -> None:
    job = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)", BUSY_PATTERN])
    try:
        busy = busy_processes()
        assert any(line.split(None, 1)[0] == str(job.pid) for line in busy), busy
        assert not any(line.split(None, 1)[0] == str(os.getpid()) for line in busy)
    finally:
        job.kill()
        job.wait()


def test_cpu_window_counts_this_process_each_process_and_its_threads() -> None:
    idle = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    spin = subprocess.Popen([sys.executable, "-c", "import time\nt = time.time() + 30\nwhile time.time() < t: pass"])
    gone = subprocess.Popen([sys.executable, "-c", "pass"])
    gone.wait()
    try:
        time.sleep(0.5)  # the interpreters' start-up is over
        with CpuWindow({"idle": idle.pid, "spin": spin.pid, "gone": gone.pid}, thread_detail=["idle", "spin"]) as win:
            t_end = time.perf_counter() + 1.0
            while time.perf_counter() < t_end:
                pass
        rep = win.report()
    finally:
        for p in (idle, spin):
            p.kill()
            p.wait()
    cores = rep["processes_cores"]
    # shares, not speeds: on a loaded 2-core machine a spinning process may get little more than a
    # tenth of a core, but it is still told apart from one that sleeps
    assert rep["wall_s"] >= 1.0 and rep["hub_and_clients_cores"] > 0.05  # this process spun
    assert 0 <= cores["idle"] < 0.05 < cores["spin"] and cores["spin"] > 5 * cores["idle"] and math.isnan(cores["gone"])
    assert rep["steal_cores"] >= 0 and rep["machine_busy_cores"] > 0.1 and len(rep["loadavg_1m"]) == 2
    threads = rep["worker_threads_cores"]
    assert threads["idle"] == {}  # none above 0.005 cores
    (name, used), = threads["spin"].items()  # its one thread, keyed '<tid> <name>'
    assert re.fullmatch(r"\d+ \S+", name) and used == pytest.approx(cores["spin"], abs=0.05)
    assert math.isnan(process_cpu_s(gone.pid)) and process_cpu_s(os.getpid()) > 0


@pytest.mark.parametrize("argv", [["--backend", "gpu"], ["--task", "nope"], ["--pool-threads", "0"],
                                  ["--checkpoints", "/nonexistent"]])
def test_cli_refuses_bad_options(argv: list[str]) -> None:
    r = CliRunner().invoke(app, ["bench", "aba", *argv, "--no-services", "--quiet"])
    assert r.exit_code == 2, r.output
