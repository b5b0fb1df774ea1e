"""The per-class compiled decoders agree with the reference (hint-walking) decoder: same messages
for valid input; for bad input the same exception type, message text, reason and field path."""

from __future__ import annotations

import copy
import dataclasses
import json
from dataclasses import InitVar, dataclass, field
from typing import Any, ClassVar

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from aba_proto import Message, codec, registered_types
from aba_proto.bench import sample_messages
from aba_proto.codec import MAX_ARRAY_ELEMENTS, MAX_CONTAINER_ITEMS, MAX_STRING_CHARS, array

from .test_proto import json_like, samples

# ------------------------------------------------------------------ nested test messages (unregistered)


@dataclass(frozen=True, eq=False)
class _Inner(Message):
    TYPE: ClassVar[str] = "TestInner"
    a: int
    z: np.ndarray | None = array("float32", (None, 2), default=None)  # noqa: RUF009

    def __post_init__(self) -> None:
        if self.a < 0:
            raise ValueError("a must be >= 0")


@dataclass(frozen=True, eq=False)
class _Outer(Message):
    TYPE: ClassVar[str] = "TestOuter"
    inner: _Inner
    maybe: _Inner | None = None
    many: list[_Inner] = field(default_factory=list)
    by_name: dict[str, _Inner] = field(default_factory=dict)
    nums: dict[int, float] = field(default_factory=dict)
    flags: list[bool] = field(default_factory=list)
    blob: bytes = b""
    anything: Any = None
    frames: list[np.ndarray] = array(("uint8", "int8"), (None, None, 3), default_factory=list)  # noqa: RUF009
    by_cam: dict[str, np.ndarray] | None = array("uint16", (2, None), default=None)  # noqa: RUF009


def _outer() -> _Outer:
    z = np.arange(6, dtype=np.float32).reshape(3, 2)
    return _Outer(
        inner=_Inner(1, z=z),
        maybe=_Inner(2),
        many=[_Inner(3), _Inner(4, z=z[:1])],
        by_name={"x": _Inner(5)},
        nums={1: 0.5, 2: 3.0},
        flags=[True, False],
        blob=b"\x00\x01",
        anything={"k": [1, "two", None]},
        frames=[np.zeros((2, 3, 3), np.uint8), np.ones((1, 1, 3), np.int8)],
        by_cam={"front": np.zeros((2, 5), np.uint16)},
    )


@dataclass(frozen=True, eq=False)
class _BareHints(Message):
    TYPE: ClassVar[str] = "TestBareHints"
    a: int = 0
    items: list = field(default_factory=list)  # type: ignore[type-arg]
    odd: set[int] = field(default_factory=set)


@dataclass(frozen=True, eq=False)
class _WithInitVar(Message):
    TYPE: ClassVar[str] = "TestInitVar"
    a: int
    scale: InitVar[int] = 1

    def __post_init__(self, scale: int) -> None:
        if self.a * scale < 0:
            raise ValueError("negative")


@dataclass(frozen=True, eq=False)
class _WithNonInitField(Message):
    TYPE: ClassVar[str] = "TestNonInit"
    a: int
    b: int = field(init=False, default=0)


@dataclass(frozen=True, eq=False, init=False)
class _WithOwnInit(Message):
    TYPE: ClassVar[str] = "TestOwnInit"
    a: int

    def __init__(self, a: int) -> None:
        if a > 10:
            raise TypeError("a too large")
        object.__setattr__(self, "a", a * 2)


# ------------------------------------------------------------------ comparing the two paths


def assert_same(a: object, b: object) -> None:
    """Equal values of equal types, NaN equal to NaN (reinterpreted bytes may hold NaNs)."""
    assert type(a) is type(b)
    if isinstance(a, np.ndarray):
        assert a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()  # type: ignore[attr-defined]
    elif isinstance(a, Message):
        for f in dataclasses.fields(a):
            assert_same(getattr(a, f.name), getattr(b, f.name))
    elif isinstance(a, dict):
        assert list(a) == list(b)  # type: ignore[arg-type]
        for k in a:
            assert_same(a[k], b[k])  # type: ignore[index]
    elif isinstance(a, list):
        assert len(a) == len(b)  # type: ignore[arg-type]
        for x, y in zip(a, b, strict=True):  # type: ignore[call-overload]
            assert_same(x, y)
    elif isinstance(a, float) and a != a:
        assert b != b
    else:
        assert a == b


def _outcome(fn: Any, *args: Any) -> tuple:
    try:
        return ("ok", fn(*args))
    except Exception as exc:  # the type matters: compared below
        return ("error", type(exc), str(exc), getattr(exc, "reason", None), getattr(exc, "field", None))


def _agree(compiled: tuple, reference: tuple) -> tuple:
    if reference[0] == "ok":
        assert compiled[0] == "ok", compiled
        assert_same(reference[1], compiled[1])
    else:
        assert compiled == reference
    return reference


def _agree_payload(data: Any, expect: Any = None) -> tuple:
    return _agree(_outcome(codec.decode, data, expect), _outcome(codec._decode_reference, data, expect))


def _agree_body(cls: type[Message], body: Any, path: str) -> tuple:
    return _agree(_outcome(codec._decoder(cls), body, path), _outcome(codec._decode_body, cls, body, path))


def _pack(env: Any) -> bytes:
    return msgpack.packb(env, use_bin_type=True)


def _env(msg: Message) -> dict:
    return msgpack.unpackb(msg.encode(), raw=False, strict_map_key=False)


BAD_SCALARS: list[Any] = [None, True, False, 0, -1, 7, 2**63 - 1, 1.5, float("nan"), "s", "x" * (MAX_STRING_CHARS + 1),
                          b"b", [], [1], ["a", "b"], {}, {"a": 1}, {1: "a"}]


def _array_variants(raw: dict) -> list[Any]:
    """Every way an encoded ndarray map can go wrong (and a few ways it can stay right)."""
    out: list[Any] = [None, 1, "nd", [], {}, {"__nd__": 1}]
    for dt in ("float32", "uint8", "int32", "uint16"):  # 0-d arrays, and empty ones
        out.append({"__nd__": 1, "dtype": dt, "shape": [], "data": bytes(np.dtype(dt).itemsize)})
        out.append({"__nd__": 1, "dtype": dt, "shape": [0], "data": b""})
        out.append({"__nd__": 1, "dtype": dt, "shape": [0, 10], "data": b""})
        out.append({"__nd__": 1, "dtype": dt, "shape": [0, 0, 3], "data": b""})
    for nd in (0, 2, True, 1.0, "1", None):
        out.append({**raw, "__nd__": nd})
    for key in ("dtype", "shape", "data"):
        out.append({k: v for k, v in raw.items() if k != key})
    out.append({**raw, "extra": 1})
    out.append({**raw, 7: 1})
    size = len(raw["data"])
    for dt in ("uint8", "int8", "bool", "uint16", "int16", "float16", "uint32", "int32", "float32", "int64",
               "uint64", "float64", "object", "<f4", 3, None, b"float32"):
        out.append({**raw, "dtype": dt})
    shape = list(raw["shape"])
    for sh in ([], [0], [-1], [True], [1.0], ["2"], "x", None, [1] * 7, [MAX_ARRAY_ELEMENTS + 1],
               [*shape, 1], [1, *shape], shape[::-1], [size], [size // 2, 2], [2, size // 2], [size // 4, 2, 2],
               [1, 1, size], [1, size, 1], [size, 1, 1], [2, 2, size // 4, 1]):
        out.append({**raw, "shape": sh})
    for data in ("abc", [1, 2], None, raw["data"][:-1], raw["data"] + b"\0", bytearray(raw["data"]), b""):
        out.append({**raw, "data": data})
    for dt, sh in (("uint8", [size]), ("float32", [size // 4]), ("int32", [size // 4]), ("uint16", [size // 2]),
                   ("uint8", [size // 3, 1, 3] if size % 3 == 0 else [size]), ("float64", [size // 8])):
        if size % np.dtype(dt).itemsize == 0:
            out.append({**raw, "dtype": dt, "shape": sh})
    return out


def _mutated_bodies(body: dict) -> list[dict]:
    out = [dict(body), {**body, "teleport": 1}, {**body, 3: 1}, {**body, "teleport": 1, "other": 2}]
    for name, value in body.items():
        out.append({k: v for k, v in body.items() if k != name})
        for bad in BAD_SCALARS:
            out.append({**body, name: bad})
        if isinstance(value, dict) and value.get("__nd__") == 1:
            out.extend({**body, name: v} for v in _array_variants(value))
        elif isinstance(value, dict):
            for k, v in value.items():
                out.append({**body, name: {**value, k: None}})
                out.append({**body, name: {**value, 5: v}})
                out.append({**body, name: {**value, b"k": v}})
                if isinstance(v, dict) and v.get("__nd__") == 1:
                    out.extend({**body, name: {**value, k: a}} for a in _array_variants(v))
                elif isinstance(v, dict):
                    out.extend({**body, name: {**value, k: b}} for b in _mutated_bodies(v))
            out.append({**body, name: {i: 1.0 for i in range(MAX_CONTAINER_ITEMS + 1)}})
        elif isinstance(value, list):
            out.append({**body, name: [*value, None]})
            out.append({**body, name: [*value, 1.0]})
            out.append({**body, name: list(range(MAX_CONTAINER_ITEMS + 1))})
            for i, v in enumerate(value):
                if isinstance(v, dict) and v.get("__nd__") == 1:
                    out.extend({**body, name: [*value[:i], a, *value[i + 1:]]} for a in _array_variants(v))
                elif isinstance(v, dict):
                    out.extend({**body, name: [*value[:i], b, *value[i + 1:]]} for b in _mutated_bodies(v))
    return out


# ------------------------------------------------------------------ tests

VALID = [*samples(), *sample_messages()]


@pytest.mark.parametrize("msg", VALID, ids=lambda m: type(m).TYPE)
def test_valid_messages_decode_the_same(msg: Message) -> None:
    data = msg.encode()
    kind, decoded = _agree_payload(data)
    assert kind == "ok"
    assert_same(msg, decoded)
    _agree_payload(data, type(msg))
    _agree_payload(bytearray(data))
    _agree_payload(memoryview(data))


@pytest.mark.parametrize("msg", samples(), ids=lambda m: type(m).TYPE)
def test_malformed_bodies_fail_the_same(msg: Message) -> None:
    env = _env(msg)
    errors = 0
    for body in _mutated_bodies(env["body"]):
        out = _agree_payload(_pack({**env, "body": body}))
        errors += out[0] == "error"
        _agree_body(type(msg), body, type(msg).TYPE)
        _agree_body(type(msg), body, "Outer.inner[3]")  # the same class decoded at a nested path
    assert errors > 10


def test_nested_optional_list_and_dict_of_messages_agree() -> None:
    msg = _outer()
    body = codec._to_wire(msg)
    kind, decoded = _agree_body(_Outer, body, "TestOuter")
    assert kind == "ok" and isinstance(decoded.many[1], _Inner) and decoded.maybe.a == 2
    assert_same(msg, decoded)
    bodies = _mutated_bodies(body)
    bodies += [{**body, "maybe": None}, {k: v for k, v in body.items() if k != "maybe"},
               {**body, "inner": {"a": -1}}, {**body, "many": [{"a": -2}]}, {**body, "by_name": {"x": {"a": "1"}}},
               {**body, "by_name": {1: {"a": 1}}}, {**body, "nums": {"1": 0.5}}, {**body, "nums": {True: 0.5}},
               {**body, "nums": {1: "x", "y": 2}}, {**body, "inner": {}}, {**body, "inner": {"a": 1, "b": 2}}]
    errors = 0
    for b in bodies:
        for path in ("TestOuter", "X.outer", ""):
            errors += _agree_body(_Outer, b, path)[0] == "error"
    assert errors > 100


def test_non_dict_bodies_agree() -> None:
    for body in (None, 1, "x", [], [("a", 1)], b"body"):
        assert _agree_body(_Outer, body, "TestOuter")[0] == "error"


def test_envelope_errors_agree() -> None:
    data = sample_messages()[0].encode()
    env = _env(sample_messages()[0])
    payloads: list[Any] = [None, "text", 3, [data], b"", b"\xc1", data[:-1], data + b"\x00", _pack([1, 2]), _pack(None),
                           _pack({"type": "OODVerdict", "v": 1}), _pack({**env, "extra": 1}), _pack({**env, 1: 1})]
    for mtype in ("Teleport", 3, None, b"OODVerdict", "oodverdict"):
        payloads.append(_pack({**env, "type": mtype}))
    for v in (0, 2, True, 1.0, "1", None):
        payloads.append(_pack({**env, "v": v}))
    for p in payloads:
        assert _agree_payload(p)[0] == "error"
    for expect in (registered_types()["Observation"], (registered_types()["Observation"], registered_types()["Embedding"])):
        assert _agree_payload(data, expect)[0] == "error"
    assert _agree_payload(data, (registered_types()["Embedding"], registered_types()["OODVerdict"]))[0] == "ok"


def test_the_cases_of_test_proto_fail_the_same() -> None:
    """The malformed inputs tests/unit/test_proto.py pins, through both paths."""
    s = samples()
    cases: list[bytes] = []
    env = _env(s[2])
    cases.append(_pack({**env, "v": 2}))
    cases.append(_pack({**env, "type": "Teleport"}))
    env = _env(s[0])
    del env["body"]["step"]
    cases.append(_pack(env))
    env = _env(s[0])
    env["body"]["teleport"] = 1
    cases.append(_pack(env))
    env = _env(s[0])
    env["body"]["step"] = "three"
    cases.append(_pack(env))
    for mutate in (
        lambda b: b["proprio"].update(dtype="float64"),
        lambda b: b["images"]["front"].update(shape=[8, 10, 4]),
        lambda b: b["proprio"].update(data=np.zeros(12, np.float32).tobytes(), shape=[12]),
        lambda b: b["images"]["front"].update(dtype="object"),
        lambda b: b["segmentation"].update(front={"__nd__": 1, "dtype": "uint8", "shape": [4, 4],
                                                  "data": np.zeros((4, 4), np.uint8).tobytes()}),
    ):
        env = _env(s[0])
        mutate(env["body"])
        cases.append(_pack(env))
    env = _env(s[1])
    env["body"]["n_execute"] = 17
    cases.append(_pack(env))
    env = _env(s[2])
    env["body"]["z"]["shape"] = [MAX_ARRAY_ELEMENTS + 1]
    cases.append(_pack(env))
    for data in cases:
        assert _agree_payload(data)[0] == "error"
    _agree_payload(s[2].encode(), registered_types()["Observation"])


def test_compiled_once_per_class() -> None:
    cls = type(sample_messages()[1])
    first = codec._decoder(cls)
    codec.decode(sample_messages()[1].encode())
    assert codec._decoder(cls) is first


def test_decoding_does_not_introspect_per_message(monkeypatch: pytest.MonkeyPatch) -> None:
    data = [m.encode() for m in sample_messages()]
    for d in data:
        codec.decode(d)  # compiled

    def fail(*_a: Any, **_k: Any) -> Any:
        raise AssertionError("introspection on the decode path")

    monkeypatch.setattr(codec, "get_type_hints", fail)
    monkeypatch.setattr(codec, "get_origin", fail)
    monkeypatch.setattr(codec, "get_args", fail)
    monkeypatch.setattr(codec, "_is_optional", fail)
    monkeypatch.setattr(codec, "_from_wire", fail)
    monkeypatch.setattr(codec.dataclasses, "fields", fail)
    for d in data:
        codec.decode(d)


def test_bench_writes_the_classes(tmp_path: Any) -> None:
    from aba_proto import bench

    out = tmp_path / "bench.json"
    bench.main(["--repeat", "3", "--number", "2", "--out", str(out)])
    doc = json.loads(out.read_text())
    assert set(doc["classes"]) == {"OODVerdict", "MatchReply", "Embedding", "ActionChunk", "Observation"}
    for row in doc["classes"].values():
        assert row["encode_us"] > 0 and row["decode_us"] > 0 and row["decode_reference_us"] > 0


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(sorted(registered_types())), st.dictionaries(st.text(max_size=12), json_like, max_size=8))
def test_random_bodies_fail_the_same(mtype: str, body: dict) -> None:
    cls = registered_types()[mtype]
    _agree_payload(_pack({"type": mtype, "v": cls.VERSION, "body": body}))


_ENVS = [_env(m) for m in samples()]


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(range(len(_ENVS))), st.data())
def test_random_field_replacements_fail_the_same(i: int, draw: st.DataObject) -> None:
    env = copy.deepcopy(_ENVS[i])
    name = draw.draw(st.sampled_from(sorted(env["body"])))
    env["body"][name] = draw.draw(json_like)
    _agree_payload(_pack(env))


def test_fields_of_every_registered_class_compile() -> None:
    for cls in registered_types().values():
        assert callable(codec._decoder(cls))
        assert [f.name for f in dataclasses.fields(cls)] == [name for name, *_ in codec._schema(cls)]


@pytest.mark.parametrize("cls", [_WithInitVar, _WithNonInitField, _WithOwnInit, _Inner, _Outer])
def test_classes_whose_init_is_not_plain_are_built_by_calling_them(cls: type[Message]) -> None:
    plain = codec._plain_init(cls, tuple(name for name, *_ in codec._schema(cls)))
    assert plain is (True if cls in (_Inner, _Outer) else None)
    for body in ({"a": 1}, {"a": -1}, {"a": 11}, {"a": 1, "b": 2}, {}, {"a": "x"}):
        _agree_body(cls, body, cls.TYPE)
    if cls is _WithOwnInit:
        assert codec._decoder(cls)({"a": 3}, cls.TYPE).a == 6


def test_malformed_schemas_fail_as_the_reference_does() -> None:
    for body in ({}, {"a": 1}, {"items": []}, {"odd": [1]}, {"a": "x", "items": [1]}):
        _agree_body(_BareHints, body, _BareHints.TYPE)
