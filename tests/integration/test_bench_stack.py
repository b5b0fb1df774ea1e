"""`aba bench stack`'s smoke test: the in-process twin, the services on the embedded hub and the
hand-off loop on the same services run the same episodes (the same chunks, step for step: the
twin is the same loop with the services' own code), and the document has every stage, the CPU
and memory of every process, and the transport. Real services and Zenoh on 127.0.0.1; the numbers are the benchmark's, not asserted."""

from __future__ import annotations

import itertools
from pathlib import Path

from aba.app.bench_stack.command import run

CKPT = Path(__file__).resolve().parents[2] / "checkpoints"


def test_the_twin_and_the_services_run_the_same_loop() -> None:
    doc = run(CKPT, "object-in-cup", "pen", "pencil", episodes=1, seed=5200, modes=("inproc", "hub", "handoff"),
              warmup=False)
    inproc, hub, handoff = doc["modes"]["inproc"], doc["modes"]["hub"], doc["modes"]["handoff"]
    assert [(e["condition"], e["steps"], e["success"]) for e in inproc["episodes"]] == \
        [(e["condition"], e["steps"], e["success"]) for e in hub["episodes"]] == \
        [(e["condition"], e["steps"], e["success"]) for e in handoff["episodes"]]
    assert doc["transport_ms_per_step"]["hub"]["paired"], doc["transport_ms_per_step"]
    assert doc["transport_ms_per_step"]["handoff"]["paired"], doc["transport_ms_per_step"]
    # the hand-off loop: one chain per chunk, its hops' own time in their stages, the rest hand-offs
    chained = doc["transport_ms_per_step"]["handoff"]["measured"]
    assert chained["untimed_chunks"] == 0 and chained["per_call_ms"]["handoff"]["calls"] >= chained["chunks"]
    assert chained["per_call_ms"]["handoff"]["p50"] > 0 and chained["per_call_ms"]["act"]["p50"] == 0.0
    assert {"encode", "detect", "match", "act", "sim", "handoff"} <= set(handoff["stages"]["ood"]["per_chunk_ms"])
    # where the chains' transport went: every leg of the OOD route, stamped on one clock, inside the chain's time
    legs = chained["chain_segments_us"]
    route = ["controller", "match", "act", "execute", "encode", "score", "controller"]
    assert {f"{a}→{b}" for a, b in itertools.pairwise(route)} | {"wait@execute", "wake@controller"} <= set(legs), legs
    assert all(v["p50"] >= 0 and v["n"] > 0 for k, v in legs.items() if k != "explained")
    assert 0.3 < legs["explained"] <= 1.01, legs
    # every call of the distributed loop carried its server timing: the transport is measured in
    # the loop itself, stage by stage (a round trip contains the service's own time)
    measured = doc["transport_ms_per_step"]["hub"]["measured"]
    assert measured["untimed_chunks"] == 0 and measured["chunks"] == sum(v["chunks"] for v in hub["stages"].values())
    assert {"encode", "detect", "match", "act", "sim"} <= set(measured["per_call_ms"])
    assert all(v["p50"] > 0 for v in measured["per_call_ms"].values()), measured["per_call_ms"]
    assert doc["split"] == "validation"
    ood = hub["stages"]["ood"]
    assert {"encode", "detect", "match", "act", "sim", "total"} <= set(ood["per_chunk_ms"]) and ood["control_hz"] > 0
    assert {"sim-0", "policy-0", "detector-0", "matcher-0", "expert-0"} <= set(hub["cpu_s_per_step"])
    assert set(hub["peak_rss_mb"]) >= {"sim-0", "policy-0", "matcher-0"}
    assert inproc["peak_rss_mb"]["everything (one process)"] > 0
    # the floors: an empty round trip to an echo process and an empty put handed on through the
    # relays and back (every one of them came back, in order, or the run would have failed)
    assert set(doc["floor_ms"]) == {"gap_0ms", "gap_40ms"} and doc["floor_ms"]["gap_40ms"]["n"] == 200
    chain = doc["floor_chain_ms"]
    assert chain["legs"] == 5 and chain["gap_40ms"]["n"] == 200 and chain["gap_40ms"]["p50"] > 0
    # the working chain: every relay's own time came back with each put (or the run would have
    # failed), to be left out (tests/unit/test_floor.py)
    working = doc["floor_working_ms"]
    assert working["legs"] == 5 and list(working["work_ms"]) == ["encode", "score", "match", "act"]
    assert set(working) == {"legs", "work_ms", "gap_40ms"} and working["gap_40ms"]["n"] == 200
