"""aba bench stack's transport measured in the loop, from chunks made here (the loop itself is
exercised in tests/integration/test_bench_stack.py): per control step, over the chunks with and
without a question to the expert, and the question chunks' share of the steps."""

from __future__ import annotations

import dataclasses

import pytest

from aba.app.bench_stack.command import measured_transport
from aba.app.bench_stack.timing import Chunk


def _chunk(steps: int, transport_ms: float, ood: bool, asked: bool = False) -> Chunk:
    ms = {"encode": 5.0 + transport_ms / 2, "sim": 100.0 + transport_ms / 2}
    served = {"encode": 5.0, "sim": 100.0}
    if asked:
        ms["expert"], served["expert"] = 3.0, 3.0
    return Chunk(ms=ms, steps=steps, ood=ood, service_ms=served, calls=7 if asked else 5)


def test_question_chunks_are_told_apart_with_their_share_of_the_steps() -> None:
    chunks = [_chunk(8, 4.0, False)] * 9 + [_chunk(4, 4.0, True)] * 8 + [_chunk(4, 12.0, True, asked=True)] * 2
    m = measured_transport({"chunks": [dataclasses.asdict(c) for c in chunks]})
    assert m["chunks"] == 19 and m["untimed_chunks"] == 0 and m["expert_chunks"] == 2
    assert m["expert_steps_share"] == pytest.approx(8 / (72 + 32 + 8), abs=1e-4)
    assert m["expert_chunk_calls_p50"] == 7 and m["expert_chunk_steps_p50"] == 4
    assert m["no_expert"]["p99"] == pytest.approx(1.0)  # 4 ms over 4 steps: the quiet chunks' worst
    assert m["per_step_ms"]["p99"] == pytest.approx(3.0)  # 7% of the steps are the question chunks' 12/4
    assert m["nominal"]["p50"] == pytest.approx(0.5) and m["ood_chunk_calls_p50"] == 5


def test_no_question_no_share() -> None:
    m = measured_transport({"chunks": [dataclasses.asdict(_chunk(8, 2.0, False))]})
    assert m["expert_chunks"] == 0 and "expert_steps_share" not in m and "no_expert" in m
