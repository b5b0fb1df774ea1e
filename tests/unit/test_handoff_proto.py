"""The hand-off loop's wire pieces: the Handoff message (validated on construction and decode),
where each hop sends it next (aba_proto.keys.handoff_key), the hop times beside it
(aba_proto.timing), and how the stack benchmark books a chain (ChunkLog.record_handoff)."""

from __future__ import annotations

import dataclasses

import msgpack
import numpy as np
import pytest

from aba.app.bench_stack.timing import ChunkLog
from aba_proto import ActionChunk, ErrorReply, Handoff, Keys, MatchRequest, ProtocolError, decode
from aba_proto.keys import handoff_key
from aba_proto.timing import HopStamp, chain_segments, pack_hop_times, unpack_hops

KEYS = Keys("ns0")
IMG = np.zeros((8, 8, 3), np.uint8)


def _chain(**kw) -> Handoff:
    base = dict(chain_id="c1", episode_id="ep", task="object-in-cup", reply_to="ctl-1",
                route=["act", "execute", "encode", "score"], step=3, z=np.ones((2, 5), np.float32))
    return Handoff(**{**base, **kw})


def _match() -> MatchRequest:
    return MatchRequest("m1", "ep", 3, "object-in-cup", "pass", proprio=np.zeros(10, np.float32),
                        images={"front": IMG}, segmentation={"front": np.zeros((8, 8), np.uint8)})


def test_a_handoff_round_trips_with_its_nested_messages() -> None:
    h = _chain(route=["match", "act"], matcher="matcher-0", match=_match(),
               chunk=ActionChunk("ep", 3, actions=np.zeros((2, 10), np.float32), n_execute=2))
    back = decode(h.encode(), Handoff)
    assert back.route == ["match", "act"] and back.next_hop == "match" and back.matcher == "matcher-0"
    assert back.match is not None and back.match.images["front"].shape == (8, 8, 3)
    np.testing.assert_array_equal(back.z, h.z)
    assert back.chunk is not None and back.chunk.n_execute == 2


@pytest.mark.parametrize("kw, why", [
    ({"route": ["act", "fly"]}, "unknown hop"),
    ({"reply_to": "ctl/1"}, "key chunks"),
    ({"reply_to": "ctl-*"}, "key chunks"),
    ({"matcher": "m/0"}, "key chunks"),
    ({"route": ["match", "act"]}, "needs the MatchRequest"),
    ({"history": 0}, "history >= 1"),
    ({"n_execute": -1}, "n_execute"),
])
def test_a_bad_handoff_is_refused_with_the_reason(kw: dict, why: str) -> None:
    with pytest.raises(ValueError, match=why):
        _chain(**kw)


def test_a_bad_handoff_on_the_wire_is_a_protocol_error() -> None:
    raw = msgpack.unpackb(_chain().encode())
    raw["body"]["route"] = ["act", "fly"]
    with pytest.raises(ProtocolError, match="unknown hop"):
        decode(msgpack.packb(raw), Handoff)
    raw = msgpack.unpackb(_chain().encode())
    raw["v"] = 99
    with pytest.raises(ProtocolError, match="version"):
        decode(msgpack.packb(raw), Handoff)


@pytest.mark.parametrize("route, key", [
    (["match", "act"], "aba/ns0/matcher/matcher-0/handoff"),
    (["act"], "aba/ns0/policy/handoff"),
    (["encode", "score"], "aba/ns0/policy/handoff"),
    (["execute"], "aba/ns0/sim/handoff"),
    (["score"], "aba/ns0/detector/handoff"),
    ([], "aba/ns0/loop/ctl-1/result"),
])
def test_each_hop_goes_to_its_service_and_the_end_to_the_controller(route: list[str], key: str) -> None:
    assert handoff_key(KEYS, _chain(route=route, matcher="matcher-0", match=_match())) == key


@pytest.mark.parametrize("kw", [{"stopped": "high-entropy"}, {"done": True},
                                {"error": ErrorReply("bad-request", "no"), "failed_hop": "act"}])
def test_a_stopped_ended_or_failed_chain_goes_back_to_the_controller(kw: dict) -> None:
    assert handoff_key(KEYS, _chain(**kw)) == "aba/ns0/loop/ctl-1/result"


def test_hop_times_read_back_and_anything_else_reads_as_none() -> None:
    assert unpack_hops(pack_hop_times({"act": 12, "execute": 40_000}))[0] == {"act": 12, "execute": 40_000}
    assert unpack_hops(pack_hop_times({"act": -5}))[0] == {"act": 0}
    for raw in (None, b"", b"\xc1", msgpack.packb([1]), msgpack.packb({"hops_us": [1]}),
                msgpack.packb({"service_us": 5})):
        assert unpack_hops(raw)[0] == {}
    assert unpack_hops(msgpack.packb({"hops_us": {"act": "x", "score": True, "encode": 7}}))[0] == {"encode": 7}


def test_hop_stamps_read_back_in_route_order_and_anything_else_reads_as_none() -> None:
    stamps = [HopStamp("act", 110, 120, 200), HopStamp("execute", 260, 300, 900)]
    raw = pack_hop_times({"act": 80, "execute": 600}, stamps)
    assert unpack_hops(raw)[1] == stamps and unpack_hops(raw)[0] == {"act": 80, "execute": 600}
    assert unpack_hops(pack_hop_times({"act": 1}))[1] == []  # an older hop: times, no stamps
    for bad in ([["act", 1, 2]], [["act", 1, -2, 3]], [["act", 1, True, 3]], [[5, 1, 2, 3]], "x",
                [["act", 1, 2, 3]] * 65):
        assert unpack_hops(msgpack.packb({"hops_us": {}, "stamps_ns": bad}))[1] == []
    for raw in (None, b"", b"\xc1", msgpack.packb([1])):
        assert unpack_hops(raw)[1] == []


def test_a_chains_transport_splits_into_its_legs_and_waits() -> None:
    stamps = [HopStamp("act", 110, 120, 200), HopStamp("execute", 260, 300, 900)]
    seg = chain_segments(0, 50, stamps, 1_000, 1_100)
    assert seg == {"encode@controller": 0.05, "controller→act": 0.06, "wait@act": 0.01, "act→execute": 0.06,
                   "wait@execute": 0.04, "execute→controller": 0.1, "wake@controller": 0.1}
    work = (200 - 120 + 900 - 300) / 1e3
    assert sum(seg.values()) + work == pytest.approx(1.1)  # the segments and the hops' work fill the chain
    # stamps that do not follow one another (another host's clock) or none: no segments
    assert chain_segments(0, 50, [HopStamp("act", 10, 120, 200)], 1_000, 1_100) == {}
    assert chain_segments(0, 50, [HopStamp("act", 110, 120, 100)], 1_000, 1_100) == {}
    assert chain_segments(0, 50, [], 1_000, 1_100) == {}


def test_the_stack_benchmark_books_hops_as_work_and_the_rest_as_hand_offs() -> None:
    log = ChunkLog()
    chunk = ActionChunk("ep", 3, actions=np.zeros((4, 10), np.float32), n_execute=4)
    stopped = dataclasses.replace(_chain(), service_us={"match": 9_000}, stopped="high-entropy")
    log.record_handoff(10.0, stopped)  # the first match, back for the expert: the chunk stays open
    assert log.chunks == []
    done = dataclasses.replace(_chain(), step=7, chunk=chunk,
                               service_us={"act": 20_000, "execute": 40_000, "encode": 6_000, "score": 500})
    log.record_handoff(70.0, done)
    (c,) = log.chunks
    assert c.steps == 4 and c.ood and c.calls == 2
    assert c.ms["sim"] == c.service_ms["sim"] == 40.0 and c.service_ms["handoff"] == 0.0
    assert c.transport_ms == pytest.approx(80.0 - 75.5)
    assert c.segments_us == []  # chains without stamps


def test_the_stack_benchmark_says_where_the_chains_transport_went() -> None:
    from aba.app.bench_stack.command import segments_summary as summary

    log = ChunkLog()
    chunk = ActionChunk("ep", 3, actions=np.zeros((4, 10), np.float32), n_execute=4)
    done = dataclasses.replace(_chain(), step=7, chunk=chunk, service_us={"act": 2_000, "execute": 4_000})
    for leg in (100.0, 300.0):
        log.record_handoff(6.5, done, {"controller→act": leg, "act→execute": 100.0, "execute→controller": 100.0})
    got = summary(log.chunks)
    assert got["controller→act"] == {"p50": 200.0, "p99": 298.0, "n": 2} and got["act→execute"]["n"] == 2
    assert got["explained"] == pytest.approx(0.8)  # 0.3 + 0.5 ms of segments in 2 × 0.5 ms of hand-offs
    assert summary([]) == {}


def test_query_loop_chunks_are_booked_as_chains_for_the_pairing() -> None:
    from aba.app.bench_stack.command import as_chains

    def c(steps: int, **ms: float) -> dict:
        return {"steps": steps, "ood": False, "ms": ms}

    episodes = [c(8, encode=1, detect=2, act=3, sim=4), c(8, encode=10, detect=20, act=30, sim=40), c(2, encode=5, sim=6)]
    other = [c(4, encode=7, detect=8, act=9, sim=9)]
    got = as_chains(episodes + other, [18, 4])
    assert [g["ms"] for g in got] == [{"encode": 11, "detect": 22, "act": 3, "sim": 4},
                                      {"act": 30, "sim": 40, "encode": 5},
                                      {"sim": 6},
                                      {"encode": 7, "detect": 8, "act": 9, "sim": 9}]
    assert sum(sum(g["ms"].values()) for g in got) == sum(sum(x["ms"].values()) for x in episodes + other)
    assert as_chains(episodes, [17]) == episodes  # steps that do not add up: left as they are
