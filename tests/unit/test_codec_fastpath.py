"""The msgspec fast path (aba_proto.fastpath) only accepts: every message it decodes, the compiled
decoder decodes too, to an equal message; whatever it declines, ``decode`` decides as before, with
the same errors as the reference decoder."""

from __future__ import annotations

import copy
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from aba_proto import Message, codec, registered_types
from aba_proto.bench import sample_messages
from aba_proto.fastpath import build

from .test_codec_compiled import _agree_payload, _env, _Inner, _mutated_bodies, _Outer, _pack, assert_same
from .test_proto import json_like, samples

VALID = [*samples(), *sample_messages()]


def _fast_agrees(data: Any, cls: type[Message]) -> str:
    """What the fast path made of ``data``: "declined", or "ok" (and then the compiled decoder,
    without it, decodes the same message)."""
    fast = codec._fast_decoder(cls)
    got = fast(data) if fast is not None else None
    if got is None:
        return "declined"
    assert_same(codec.decode(data), got)  # no class expected: the compiled decoder alone
    return "ok"


def test_every_registered_message_has_a_fast_decoder() -> None:
    assert [name for name, cls in registered_types().items() if codec._fast_decoder(cls) is None] == []
    assert build(_Outer) is None  # nested messages and Any: not modelled, the compiled decoder does it all
    assert build(_Inner) is not None


@pytest.mark.parametrize("msg", VALID, ids=lambda m: type(m).TYPE)
def test_valid_messages_take_the_fast_path_and_decode_the_same(msg: Message) -> None:
    data = msg.encode()
    assert _fast_agrees(data, type(msg)) == "ok"
    assert_same(msg, codec.decode(data, type(msg)))


@pytest.mark.parametrize("msg", samples(), ids=lambda m: type(m).TYPE)
def test_malformed_bodies_are_declined_or_decoded_the_same(msg: Message) -> None:
    env = _env(msg)
    outcomes = {"ok": 0, "declined": 0}
    for body in _mutated_bodies(env["body"]):
        data = _pack({**env, "body": body})
        outcomes[_fast_agrees(data, type(msg))] += 1
        _agree_payload(data, type(msg))  # decode with the class expected: the reference's verdict and error
    assert outcomes["declined"] > 10


def test_envelope_problems_are_declined() -> None:
    msg = sample_messages()[1]
    env = _env(msg)
    for bad in ({**env, "v": env["v"] + 1}, {**env, "v": True}, {**env, "type": "OODVerdict"}, {**env, "x": 1},
                {k: v for k, v in env.items() if k != "v"}, [env["type"], env["v"], env["body"]]):
        data = _pack(bad)
        assert _fast_agrees(data, type(msg)) == "declined"
        _agree_payload(data, type(msg))
    for junk in (b"", b"\xc1", _pack(env)[:-3], _pack(env) + b"\x00"):
        assert _fast_agrees(junk, type(msg)) == "declined"
        _agree_payload(junk, type(msg))


def test_an_array_the_spec_refuses_is_declined_with_the_codecs_error() -> None:
    msg = sample_messages()[1]
    env = _env(msg)
    body = dict(env["body"])
    body["z_hat"] = {**body["z_hat"], "dtype": "float64", "data": np.zeros(128, np.float64).tobytes()}
    data = _pack({**env, "body": body})
    assert _fast_agrees(data, type(msg)) == "declined"
    with pytest.raises(codec.ProtocolError, match="not allowed") as err:
        codec.decode(data, type(msg))
    assert err.value.field == "MatchReply.z_hat"


_ENVS = [_env(m) for m in samples()]


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(range(len(_ENVS))), st.data())
def test_random_field_replacements_are_declined_or_decoded_the_same(i: int, draw: st.DataObject) -> None:
    env = copy.deepcopy(_ENVS[i])
    cls = registered_types()[env["type"]]
    name = draw.draw(st.sampled_from(sorted(env["body"])))
    env["body"][name] = draw.draw(json_like)
    data = _pack(env)
    _fast_agrees(data, cls)
    _agree_payload(data, cls)


def test_prepare_builds_both_decoders_before_the_first_message() -> None:
    codec._FAST.pop(_Inner, None)
    codec._DECODERS.pop(_Inner, None)
    codec.prepare(_Inner)
    assert codec._FAST[_Inner] is not None and _Inner in codec._DECODERS
