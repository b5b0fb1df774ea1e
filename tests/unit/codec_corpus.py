"""The codec's malformed-input corpora and their pinned outcomes.

Each corpus is a deterministic list of inputs (payloads or message bodies) that the decoder must
refuse with one :class:`~aba_proto.ProtocolError` (or accept): every way a sample message's body,
its arrays, its nested messages and its envelope can go wrong. ``tests/fixtures/codec_corpus.json``
holds the digest of each input's outcome — ``ok`` with the decoded message, or the error's type,
text, reason and field path — as the decoder gave them when the corpora were made; the tests hold
the decoder to them, so an error message that changes is a change someone meant (then regenerate:
``python -m tests.unit.codec_corpus``).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import sys
from collections.abc import Callable, Iterator
from dataclasses import InitVar, dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import msgpack
import numpy as np

from aba_lab.bench.codec import sample_messages
from aba_proto import Message, codec, decoders, registered_types, schema
from aba_proto.codec import MAX_ARRAY_ELEMENTS, MAX_CONTAINER_ITEMS, MAX_STRING_CHARS, array

from .test_proto import samples

GOLDEN = Path(__file__).resolve().parents[1] / "fixtures" / "codec_corpus.json"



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


def outcome(fn: Callable[..., Any], *args: Any) -> str:
    """What ``fn(*args)`` gave: ``ok`` and the decoded message's wire form, or the exception's
    type, text, reason and field."""
    try:
        got = fn(*args)
    except Exception as exc:  # the type is part of the outcome
        text = f"error|{type(exc).__name__}|{exc}|{getattr(exc, 'reason', None)}|{getattr(exc, 'field', None)}"
    else:
        text = f"ok|{type(got).__name__}|" + msgpack.packb(schema._to_wire(got), use_bin_type=True).hex()
    return text


def digest(*outcomes: str) -> str:
    """One input's outcomes, as the fixture holds them."""
    return hashlib.sha256("\n".join(outcomes).encode()).hexdigest()[:12]


def is_error(fn: Callable[..., Any], *args: Any) -> bool:
    try:
        fn(*args)
    except codec.ProtocolError:
        return True
    return False


def _payload_cases() -> Iterator[tuple[Any, Any]]:
    """(payload, expect) of the envelope faults and of the cases tests/unit/test_proto.py pins."""
    data = sample_messages()[0].encode()
    env = _env(sample_messages()[0])
    payloads: list[Any] = [None, "text", 3, [data], b"", b"\xc1", data[:-1], data + b"\x00", _pack([1, 2]), _pack(None),
                           _pack({"type": "OODVerdict", "v": 1}), _pack({**env, "extra": 1}), _pack({**env, 1: 1})]
    payloads += [_pack({**env, "type": t}) for t in ("Teleport", 3, None, b"OODVerdict", "oodverdict")]
    payloads += [_pack({**env, "v": v}) for v in (0, 2, True, 1.0, "1", None)]
    yield from ((p, None) for p in payloads)
    types = registered_types()
    yield data, types["Observation"]
    yield data, (types["Observation"], types["Embedding"])
    yield data, (types["Embedding"], types["OODVerdict"])
    s = samples()
    cases: list[bytes] = []
    e = _env(s[2])
    cases += [_pack({**e, "v": 2}), _pack({**e, "type": "Teleport"})]
    e = _env(s[0])
    del e["body"]["step"]
    cases.append(_pack(e))
    e = _env(s[0])
    e["body"]["teleport"] = 1
    cases.append(_pack(e))
    e = _env(s[0])
    e["body"]["step"] = "three"
    cases.append(_pack(e))
    for mutate in (
        lambda b: b["proprio"].update(dtype="float64"),
        lambda b: b["images"]["front"].update(shape=[8, 10, 4]),
        lambda b: b["proprio"].update(data=np.zeros(12, np.float32).tobytes(), shape=[12]),
        lambda b: b["images"]["front"].update(dtype="object"),
        lambda b: b["segmentation"].update(front={"__nd__": 1, "dtype": "uint8", "shape": [4, 4],
                                                  "data": np.zeros((4, 4), np.uint8).tobytes()}),
    ):
        e = _env(s[0])
        mutate(e["body"])
        cases.append(_pack(e))
    e = _env(s[1])
    e["body"]["n_execute"] = 17
    cases.append(_pack(e))
    e = _env(s[2])
    e["body"]["z"]["shape"] = [MAX_ARRAY_ELEMENTS + 1]
    cases.append(_pack(e))
    yield from ((p, None) for p in cases)
    yield s[2].encode(), types["Observation"]


def _nested_bodies() -> list[Any]:
    """Bodies of the nested test message, right and wrong."""
    body = schema._to_wire(_outer())
    bodies: list[Any] = [body, *_mutated_bodies(body)]
    bodies += [{**body, "maybe": None}, {k: v for k, v in body.items() if k != "maybe"},
               {**body, "inner": {"a": -1}}, {**body, "many": [{"a": -2}]}, {**body, "by_name": {"x": {"a": "1"}}},
               {**body, "by_name": {1: {"a": 1}}}, {**body, "nums": {"1": 0.5}}, {**body, "nums": {True: 0.5}},
               {**body, "nums": {1: "x", "y": 2}}, {**body, "inner": {}}, {**body, "inner": {"a": 1, "b": 2}}]
    return [*bodies, None, 1, "x", [], [("a", 1)], b"body"]


def corpora() -> dict[str, list[Callable[[], str]]]:
    """Corpus name → its inputs, each a thunk that decodes one input and gives its outcome digest.
    A body is decoded three ways: in its payload, as a top-level body and at a nested path."""
    out: dict[str, list[Callable[[], str]]] = {}
    for msg in samples():
        env, cls = _env(msg), type(msg)
        out[f"bodies/{cls.TYPE}"] = [
            (lambda b=b, env=env, cls=cls: digest(outcome(codec.decode, _pack({**env, "body": b})),
                                                  outcome(decoders._decoder(cls), b, cls.TYPE),
                                                  outcome(decoders._decoder(cls), b, "Outer.inner[3]")))
            for b in _mutated_bodies(env["body"])]
    out["nested"] = [(lambda b=b: digest(*(outcome(decoders._decoder(_Outer), b, p) for p in ("TestOuter", "X.outer", ""))))
                     for b in _nested_bodies()]
    out["envelopes"] = [(lambda p=p, x=x: digest(outcome(codec.decode, p, x))) for p, x in _payload_cases()]
    inits = [(cls, b) for cls in (_WithInitVar, _WithNonInitField, _WithOwnInit, _Inner)
             for b in ({"a": 1}, {"a": -1}, {"a": 11}, {"a": 1, "b": 2}, {}, {"a": "x"})]
    out["inits"] = [(lambda c=c, b=b: digest(outcome(decoders._decoder(c), b, c.TYPE))) for c, b in inits]
    return out


def run_corpora() -> dict[str, list[str]]:
    return {name: [thunk() for thunk in inputs] for name, inputs in corpora().items()}


if __name__ == "__main__":
    GOLDEN.write_text(json.dumps(run_corpora(), sort_keys=True).replace("], ", "],\n") + "\n")
    sys.stdout.write(f"wrote {GOLDEN}\n")
