"""aba bench stack's transport and targets, from chunks made here (the loop itself is exercised in
tests/integration/test_bench_stack.py): the transport measured per chunk, the control-rate ratio
against the in-process twin and the transport's share of the twin's chunk time."""

from __future__ import annotations

import dataclasses

import pytest

from aba_lab.bench.stack.command import measured_transport, targets, transport
from aba_lab.bench.stack.timing import Chunk, ChunkLog


def _chunk(steps: int, transport_ms: float, ood: bool, work_ms: float = 100.0) -> Chunk:
    ms = {"encode": 5.0 + transport_ms / 2, "sim": work_ms + transport_ms / 2}
    return Chunk(ms=ms, steps=steps, ood=ood, service_ms={"encode": 5.0, "sim": work_ms}, calls=5)


def _mode(chunks: list[Chunk]) -> dict:
    log = ChunkLog()
    log.chunks = chunks
    return {"chunks": [dataclasses.asdict(c) for c in chunks], "stages": log.summary()}


def test_transport_is_the_round_trips_minus_the_services_time_per_chunk() -> None:
    chunks = [_chunk(8, 4.0, False)] * 9 + [_chunk(4, 12.0, True)]
    m = measured_transport({"chunks": [dataclasses.asdict(c) for c in chunks]})
    assert m["chunks"] == 10 and m["untimed_chunks"] == 0
    assert m["nominal"]["p99"] == pytest.approx(4.0) and m["ood"]["p50"] == pytest.approx(12.0)
    assert m["per_call_ms"]["sim"]["p50"] == pytest.approx(2.0)


def test_targets_against_the_twin_paired_chunk_by_chunk() -> None:
    twin = [_chunk(8, 0.0, False), _chunk(4, 0.0, True)]
    for c in twin:  # the twin's calls carry no server timing
        c.service_ms, c.untimed = {}, list(c.ms)
    near = transport(_mode([_chunk(8, 2.0, False), _chunk(4, 3.0, True)]), _mode(twin))
    assert near["paired"] and near["transport_share"]["p99"] == pytest.approx(3.0 / 105.0, abs=1e-3)
    assert near["control_rate_ratio"]["nominal"] == pytest.approx(105 / 107, abs=1e-3)
    assert near["targets"]["control_rate_ratio"]["met"] and near["targets"]["transport_share_p99"]["met"]
    far = transport(_mode([_chunk(8, 2.0, False), _chunk(4, 30.0, True)]), _mode(twin))
    assert far["targets"]["control_rate_ratio"]["met"] is False and far["targets"]["transport_share_p99"]["met"] is False


def test_unpaired_chunks_leave_the_share_unmeasured() -> None:
    t = transport(_mode([_chunk(8, 2.0, False)]), _mode([_chunk(8, 0.0, False), _chunk(4, 0.0, True)]))
    assert not t["paired"] and "transport_share" not in t
    assert targets(t)["transport_share_p99"] == {"value": None, "max": 0.10, "met": None}
    assert t["targets"]["control_rate_ratio"]["met"] is None  # no OOD chunks on one side
