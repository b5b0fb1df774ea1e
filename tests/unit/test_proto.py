"""Protocol: round trips of every message, and strict validation that only raises ProtocolError."""

from __future__ import annotations

import contextlib
import dataclasses

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from aba_proto import (
    ActFromEmbeddingsRequest,
    ActionChunk,
    ActReply,
    ActRequest,
    Embedding,
    EncodeReply,
    EncodeRequest,
    EpisodeSummary,
    ErrorReply,
    FeedbackReply,
    FeedbackRequest,
    MatchReply,
    MatchRequest,
    Message,
    Observation,
    OODVerdict,
    ProtocolError,
    ResetRequest,
    ServiceStatus,
    decode,
    registered_types,
)
from aba_proto.codec import MAX_ARRAY_ELEMENTS


def samples() -> list[Message]:
    """One message of every registered type, the same at every call (a fresh seeded generator)."""
    rng = np.random.default_rng(0)

    def _img(h: int = 8, w: int = 10) -> np.ndarray:
        return rng.integers(0, 255, (h, w, 3), dtype=np.uint8)

    imgs = {"front": _img(), "wrist": _img()}
    seg = {"front": rng.integers(0, 5, (8, 10), dtype=np.uint8)}
    return [
        Observation("ep1", 3, 0.3, proprio=rng.random(10, dtype=np.float32), images=imgs, segmentation=seg,
                    task="object-in-cup", condition="pen"),
        ActionChunk("ep1", 3, actions=rng.random((16, 10), dtype=np.float32), n_execute=8, source="policy"),
        Embedding("ep1", 3, z=rng.random(64, dtype=np.float32)),
        OODVerdict("ep1", 3, score=0.7, threshold=0.9, is_ood=True, nearest_traj=4, nearest_step=10),
        MatchRequest("r1", "ep1", 3, "sweep-trash", "match doritos with mms", proprio=np.zeros(10, np.float32),
                     images=imgs, segmentation=None, top_m=5),
        MatchReply("r1", "matcher-0", traj_ids=np.arange(4, dtype=np.int32), steps=np.arange(4, dtype=np.int32),
                   scores=np.ones(4, np.float32), mode_labels=np.zeros(4, np.int32), proprio_dist=np.zeros(4, np.float32),
                   top_m=2, entropy=0.1, z_hat=np.zeros((2, 8), np.float32), labels=["doritos"],
                   timings_ms={"seg": 1.5}),
        FeedbackRequest("r2", "ep1", 3, "sweep-trash", reason="high-entropy", description="pass", entropy=0.69,
                        images=imgs, candidate_images=[_img(), _img()], candidate_modes=np.array([0, 1], np.int32)),
        FeedbackReply("r2", "match doritos with mms", expert="oracle", latency_s=0.01),
        ResetRequest("ep1", "sweep-trash", "paper", seed=7),
        EpisodeSummary("ep1", "sweep-trash", "paper", 7, steps=80, subgoals={"A": True, "B": False}, success=False),
        ServiceStatus("sim", "sim-0", "ready", pid=12, uptime_s=3.5, keys=["a/b"], stats={"n": 1.0}, rejected={"x": 2}),
        ErrorReply("protocol", "bad", field_path="Observation.step"),
        EncodeRequest("r3", "sweep-trash", images={"front": rng.integers(0, 255, (2, 8, 10, 3), dtype=np.uint8)},
                      proprio=np.zeros((2, 10), np.float32)),
        EncodeReply("r3", z=rng.random((2, 64), dtype=np.float32)),
        ActRequest("r4", "sweep-trash", images={"front": rng.integers(0, 255, (2, 8, 10, 3), dtype=np.uint8)},
                   proprio=np.zeros((2, 10), np.float32), seed=3),
        ActFromEmbeddingsRequest("r5", "sweep-trash", z=rng.random((3, 2, 64), dtype=np.float32), seed=1, shared_noise=True),
        ActReply("r5", actions=rng.random((3, 16, 10), dtype=np.float32), z=rng.random((3, 2, 64), dtype=np.float32),
                 execute_start=1, execute_len=8, latency_ms=12.5),
    ]


def assert_same(a: object, b: object) -> None:
    if isinstance(a, np.ndarray):
        assert isinstance(b, np.ndarray) and a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b)
    elif isinstance(a, Message):
        assert type(a) is type(b)
        for f in dataclasses.fields(a):
            assert_same(getattr(a, f.name), getattr(b, f.name))
    elif isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys()
        for k in a:
            assert_same(a[k], b[k])
    elif isinstance(a, list):
        assert isinstance(b, list) and len(a) == len(b)
        for x, y in zip(a, b, strict=True):
            assert_same(x, y)
    else:
        assert a == b and type(a) is type(b)


def test_every_registered_message_has_a_sample() -> None:
    assert {type(m).TYPE for m in samples()} == set(registered_types())


@pytest.mark.parametrize("msg", samples(), ids=lambda m: type(m).TYPE)
def test_round_trip(msg: Message) -> None:
    data = msg.encode()
    assert_same(msg, decode(data))
    assert_same(msg, decode(data, type(msg)))


def test_arrays_travel_as_raw_bytes_not_lists() -> None:
    obs = samples()[0]
    env = msgpack.unpackb(obs.encode(), raw=False)
    front = env["body"]["images"]["front"]
    assert front["dtype"] == "uint8" and front["shape"] == [8, 10, 3] and isinstance(front["data"], bytes)


def _envelope(msg: Message) -> dict:
    return msgpack.unpackb(msg.encode(), raw=False)


def _errors(env: dict) -> ProtocolError:
    with pytest.raises(ProtocolError) as info:
        decode(msgpack.packb(env, use_bin_type=True))
    return info.value


def test_wrong_schema_version_is_refused() -> None:
    env = _envelope(samples()[2])
    env["v"] = 2
    err = _errors(env)
    assert err.field == "v" and "version" in err.reason


def test_unknown_type_is_refused_listing_known_types() -> None:
    env = _envelope(samples()[2])
    env["type"] = "Teleport"
    err = _errors(env)
    assert "Teleport" in str(err) and "Observation" in str(err)


def test_expected_type_is_enforced() -> None:
    with pytest.raises(ProtocolError, match="expected Observation"):
        decode(samples()[2].encode(), Observation)


def test_missing_and_unknown_fields_are_named() -> None:
    env = _envelope(samples()[0])
    del env["body"]["step"]
    assert _errors(env).field == "Observation.step"
    env = _envelope(samples()[0])
    env["body"]["teleport"] = 1
    assert "teleport" in str(_errors(env))


def _nested(depth: int) -> bytes:
    """msgpack of ``depth`` nested one-element lists around nil, written byte by byte."""
    return b"\x91" * depth + b"\xc0"


@pytest.mark.parametrize("where", ["type", "v", "dtype", "shape", "dict key"])
def test_deep_nesting_anywhere_is_a_protocol_error_not_a_recursion_error(where: str) -> None:
    """~1000 levels (under msgpack's own limit) where the codec quotes the value in its error:
    the message describes it briefly instead of a recursive repr (RecursionError before)."""
    pk = msgpack.packb
    deep = _nested(1000)
    if where in ("type", "v"):
        fields = {"type": pk("Observation"), "v": pk(1), "body": b"\x80"}
        fields[where] = deep
        data = b"\x83" + b"".join(pk(k) + v for k, v in fields.items())
    else:
        env = _envelope(samples()[0])
        raw = msgpack.packb(env["body"]["proprio"])
        arr = msgpack.unpackb(raw)
        assert isinstance(arr, dict) and {"dtype", "shape"} <= set(arr), arr
        if where == "dict key":
            env["body"]["images"] = {"front": None}
            data = msgpack.packb(env)
            data = data.replace(pk("front"), b"\x81" + pk("x" * 100) + deep, 1)  # a key of {str: deep}
        else:
            env["body"]["proprio"] = {**arr, where: "PLACEHOLDER"}
            data = msgpack.packb(env).replace(pk("PLACEHOLDER"), deep, 1)
    with pytest.raises(ProtocolError) as info:
        decode(data)
    assert len(str(info.value)) < 400


def test_sender_chosen_field_names_are_cut_in_errors() -> None:
    env = _envelope(samples()[0])
    for i in range(50):
        env["body"][f"{'x' * 10_000}{i}"] = 1
    err = str(_errors(env))
    assert "unknown field" in err and len(err) < 600


def test_field_type_errors_name_the_field() -> None:
    env = _envelope(samples()[0])
    env["body"]["step"] = "three"
    err = _errors(env)
    assert err.field == "Observation.step" and "expected int" in err.reason


def test_array_dtype_shape_and_bytes_must_agree() -> None:
    env = _envelope(samples()[0])
    env["body"]["proprio"]["dtype"] = "float64"  # 40 bytes do not fill 10 float64
    assert _errors(env).field == "Observation.proprio"
    env = _envelope(samples()[0])
    env["body"]["images"]["front"]["shape"] = [8, 10, 4]
    assert _errors(env).field == "Observation.images['front']"
    env = _envelope(samples()[0])
    env["body"]["proprio"]["data"] = np.zeros(12, np.float32).tobytes()
    env["body"]["proprio"]["shape"] = [12]
    err = _errors(env)
    assert err.field == "Observation.proprio" and "expected 10" in err.reason
    env = _envelope(samples()[0])
    env["body"]["images"]["front"]["dtype"] = "object"
    assert "not allowed" in str(_errors(env))


def test_cross_field_consistency_is_checked() -> None:
    env = _envelope(samples()[0])
    seg = np.zeros((4, 4), np.uint8)
    env["body"]["segmentation"]["front"] = {"__nd__": 1, "dtype": "uint8", "shape": [4, 4], "data": seg.tobytes()}
    assert "segmentation" in str(_errors(env))
    env = _envelope(samples()[1])
    env["body"]["n_execute"] = 17
    assert "n_execute" in str(_errors(env))


def test_size_limits() -> None:
    env = _envelope(samples()[2])
    env["body"]["z"]["shape"] = [MAX_ARRAY_ELEMENTS + 1]
    assert "exceed" in str(_errors(env))


def test_encode_refuses_non_messages() -> None:
    from aba_proto import encode

    with pytest.raises(ProtocolError):
        encode({"type": "Observation"})  # type: ignore[arg-type]


_ENCODED = [m.encode() for m in samples()]


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=2048))
def test_random_bytes_raise_only_protocol_error(data: bytes) -> None:
    with contextlib.suppress(ProtocolError):
        decode(data)


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(_ENCODED), st.data())
def test_truncated_and_corrupted_messages_raise_only_protocol_error(data: bytes, draw: st.DataObject) -> None:
    cut = draw.draw(st.integers(0, len(data) - 1))
    with contextlib.suppress(ProtocolError):
        decode(data[:cut])
    pos = draw.draw(st.integers(0, len(data) - 1))
    flipped = bytearray(data)
    flipped[pos] ^= draw.draw(st.integers(1, 255))
    with contextlib.suppress(ProtocolError):
        decode(bytes(flipped))


json_like = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**63), 2**63 - 1) | st.floats() | st.text(max_size=20) | st.binary(max_size=20),
    lambda children: st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=8), children, max_size=4),
    max_leaves=20,
)


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(sorted(registered_types())), st.dictionaries(st.text(max_size=12), json_like, max_size=8))
def test_well_formed_msgpack_with_random_bodies_raise_only_protocol_error(mtype: str, body: dict) -> None:
    with contextlib.suppress(ProtocolError):
        decode(msgpack.packb({"type": mtype, "v": 1, "body": body}, use_bin_type=True))
