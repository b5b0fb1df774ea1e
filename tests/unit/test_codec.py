"""The codec's decoder: valid messages come back equal; every malformed input of the corpora
(tests/unit/codec_corpus.py) keeps its pinned outcome, error text and field path included; random
bodies and field replacements raise only ProtocolError; decoders are built once per class."""

from __future__ import annotations

import copy
import dataclasses
import json
from typing import Any

import msgpack
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from aba_lab.bench.codec import sample_messages
from aba_proto import Message, ProtocolError, codec, decoders, registered_types, schema

from .codec_corpus import (
    GOLDEN,
    _BareHints,
    _env,
    _Inner,
    _Outer,
    _pack,
    _WithInitVar,
    _WithNonInitField,
    _WithOwnInit,
    assert_same,
    run_corpora,
)
from .test_proto import json_like, samples

VALID = [*samples(), *sample_messages()]


def test_every_corpus_input_keeps_its_pinned_outcome() -> None:
    pinned, got = json.loads(GOLDEN.read_text()), run_corpora()
    assert sorted(got) == sorted(pinned)
    assert {name: len(v) for name, v in got.items()} == {name: len(v) for name, v in pinned.items()}
    changed = {name: [i for i, (a, b) in enumerate(zip(pinned[name], got[name], strict=True)) if a != b]
               for name in pinned}
    assert not any(changed.values()), f"inputs whose outcome changed (regenerate only on purpose): {changed}"


@pytest.mark.parametrize("msg", VALID, ids=lambda m: type(m).TYPE)
def test_valid_messages_decode_equal(msg: Message) -> None:
    data = msg.encode()
    for payload in (data, bytearray(data), memoryview(data)):
        assert_same(msg, codec.decode(payload))
        assert_same(msg, codec.decode(payload, type(msg)))


def _only_protocol_errors(data: bytes) -> None:
    try:
        codec.decode(data)
    except ProtocolError as exc:
        assert exc.reason  # a reason a person can read, never an empty one
    # any other exception fails the test


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(sorted(registered_types())), st.dictionaries(st.text(max_size=12), json_like, max_size=8))
def test_random_bodies_raise_only_protocol_error(mtype: str, body: dict) -> None:
    _only_protocol_errors(_pack({"type": mtype, "v": registered_types()[mtype].VERSION, "body": body}))


_ENVS = [_env(m) for m in samples()]


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(range(len(_ENVS))), st.data())
def test_random_field_replacements_raise_only_protocol_error(i: int, draw: st.DataObject) -> None:
    env = copy.deepcopy(_ENVS[i])
    name = draw.draw(st.sampled_from(sorted(env["body"])))
    env["body"][name] = draw.draw(json_like)
    _only_protocol_errors(_pack(env))


def test_a_decoder_is_built_once_per_class() -> None:
    cls = type(sample_messages()[1])
    first = decoders._decoder(cls)
    codec.decode(sample_messages()[1].encode())
    assert decoders._decoder(cls) is first


def test_decoding_does_not_introspect_per_message(monkeypatch: pytest.MonkeyPatch) -> None:
    data = [m.encode() for m in sample_messages()]
    for d in data:
        codec.decode(d)  # the decoders are built

    def fail(*_a: Any, **_k: Any) -> Any:
        raise AssertionError("introspection on the decode path")

    names = {"get_type_hints", "get_origin", "get_args", "_is_optional", "_compile_hint", "_schema"}
    patched = set()
    for module in (schema, decoders, codec):  # each name wherever the decode path could look it up
        for name in names & set(vars(module)):
            monkeypatch.setattr(module, name, fail)
            patched.add(name)
    assert patched == names
    monkeypatch.setattr(dataclasses, "fields", fail)
    for d in data:
        codec.decode(d)


def test_every_registered_class_has_a_decoder_over_its_fields() -> None:
    for cls in registered_types().values():
        assert callable(decoders._decoder(cls))
        assert [f.name for f in dataclasses.fields(cls)] == [name for name, *_ in schema._schema(cls)]


@pytest.mark.parametrize("cls", [_WithInitVar, _WithNonInitField, _WithOwnInit, _Inner, _Outer])
def test_classes_whose_init_is_not_plain_are_built_by_calling_them(cls: type[Message]) -> None:
    plain = decoders._plain_init(cls, tuple(name for name, *_ in schema._schema(cls)))
    assert plain is (True if cls in (_Inner, _Outer) else None)
    if cls is _WithOwnInit:  # its own __init__ ran: it doubles the value
        assert decoders._decoder(cls)({"a": 3}, cls.TYPE).a == 6


def test_a_field_type_the_codec_cannot_check_fails_when_its_decoder_is_built() -> None:
    with pytest.raises(TypeError, match=r"_BareHints\.items: unsupported field type"):
        decoders._decoder(_BareHints)
    with pytest.raises(TypeError, match="unsupported field type"):
        codec.prepare(_BareHints)


def test_the_bench_times_every_class(tmp_path: Any) -> None:
    from typer.testing import CliRunner

    from aba.cli.main import app

    out = tmp_path / "bench.json"
    r = CliRunner().invoke(app, ["bench", "codec", "--repeat", "3", "--number", "2", "--out", str(out)])
    assert r.exit_code == 0, r.output
    doc = json.loads(out.read_text())
    assert set(doc["classes"]) == {"OODVerdict", "MatchReply", "Embedding", "ActionChunk", "Observation"}
    for row in doc["classes"].values():
        assert row["encode_us"] > 0 and row["decode_us"] > 0


def test_msgpack_is_the_only_parser() -> None:
    """A payload the encoder made is plain msgpack: any msgpack reader sees the envelope."""
    env = msgpack.unpackb(sample_messages()[0].encode(), raw=False)
    assert set(env) == {"type", "v", "body"} and env["type"] == "OODVerdict"
