"""`aba bench stack`'s smoke test: the in-process twin and the services on the embedded hub run the
same episodes (the same chunks, step for step: the twin is the same loop over the services' cores),
and the document has every stage, the CPU and memory of every process, the transport and the two
targets. Real services and Zenoh on 127.0.0.1; the numbers are the benchmark's, not asserted."""

from __future__ import annotations

from aba_lab.bench.stack.command import run

from ..conftest import CKPT


def test_the_twin_and_the_services_run_the_same_loop() -> None:
    doc = run(CKPT, "object-in-cup", "pen", "pencil", episodes=1, seed=5200, modes=("inproc", "hub"), warmup=False)
    inproc, hub = doc["modes"]["inproc"], doc["modes"]["hub"]
    assert [(e["condition"], e["steps"], e["success"]) for e in inproc["episodes"]] == \
        [(e["condition"], e["steps"], e["success"]) for e in hub["episodes"]]
    t = doc["transport"]["hub"]
    assert t["paired"], t
    # every call of the distributed loop carried its server timing: the transport is measured in
    # the loop itself, stage by stage (a round trip contains the service's own time)
    measured = t["measured"]
    assert measured["untimed_chunks"] == 0 and measured["chunks"] == sum(v["chunks"] for v in hub["stages"].values())
    assert {"encode", "detect", "match", "act", "sim"} <= set(measured["per_call_ms"])
    assert all(v["p50"] > 0 for v in measured["per_call_ms"].values()), measured["per_call_ms"]
    # the two targets, each with a value from this run and a verdict
    assert set(t["control_rate_ratio"]) == {"nominal", "ood"} and all(r > 0 for r in t["control_rate_ratio"].values())
    assert 0 < t["transport_share"]["p50"] <= t["transport_share"]["p99"]
    goals = t["targets"]
    assert goals["control_rate_ratio"]["value"] == min(t["control_rate_ratio"].values())
    assert goals["transport_share_p99"]["value"] == t["transport_share"]["p99"]
    assert all(g["met"] is not None for g in goals.values())
    assert doc["split"] == "validation"
    ood = hub["stages"]["ood"]
    assert {"encode", "detect", "match", "act", "sim", "total"} <= set(ood["per_chunk_ms"]) and ood["control_hz"] > 0
    assert {"sim-0", "policy-0", "detector-0", "matcher-0", "expert-0"} <= set(hub["cpu_s_per_step"])
    assert set(hub["peak_rss_mb"]) >= {"sim-0", "policy-0", "matcher-0"}
    assert inproc["peak_rss_mb"]["everything (one process)"] > 0
