"""The malformed payloads of ``aba lab chaos``'s fuzz (:mod:`aba_lab.chaos.fuzz`), built per
request class from its schema; nothing here touches Zenoh.

:func:`malformed_payloads` gives ``n`` payloads for one class, cycling through :data:`KINDS`:

- ``random-bytes``: 0–512 random bytes (at least one for a key without a request payload);
- ``truncated``: a valid encoded request of the key's class, cut short (msgpack is prefix-free, so
  no cut decodes);
- ``not-an-envelope``: msgpack of an int, list, string, nil, or a map without ``{type, v, body}``;
- ``wrong-type``: a valid body under another registered type name, or an unknown one;
- ``wrong-version``: the right type with ``v`` 99, -1, the next version, a string, a bool;
- ``missing-field`` / ``unknown-field``: a required field removed / a field the schema lacks added;
- ``wrong-field-type``: a string where an array, int or map is (an int where a string is);
- ``nan-array``: an array field full of NaN/±inf. The schema has no finiteness constraint
  (``ArraySpec`` checks dtype and shape only), so NaN in an allowed dtype is valid on the wire;
  these arrays come in a dtype the field refuses (float64 for float32) or with an extra dimension;
- ``huge-declared-array``: an array header declaring (10⁹, 10) elements or more over a few bytes;
- ``deep-nesting``: 10,000–12,000 nested one-element lists or maps, written byte by byte (``0x91``
  repeated), bare or as a field of the envelope's body;
- ``oversized``: 8–64 MiB (a huge string/array blob in a valid envelope, or zeros) or just over
  the codec's 64 MiB cap; at most ``max_large`` per call, the rest become ``random-bytes``.

Every payload is refused by ``aba_proto.decode(payload, cls)`` with ``ProtocolError``
(tests/unit/test_chaos_fuzz.py holds them to it); for a key without a request payload (``cls``
None: the status keys) they are refused by ``decode(payload)`` as any message at all. Each is
built from a valid example of the class (:func:`example_message`), so the generation follows the
message schemas as they change.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from functools import cache
from typing import Any, Union, get_args, get_origin

import msgpack
import numpy as np

from aba_proto import Embedding, Message, registered_types
from aba_proto.codec import MAX_ARRAY_ELEMENTS, MAX_MESSAGE_BYTES, ArraySpec

KINDS = ("random-bytes", "truncated", "not-an-envelope", "wrong-type", "wrong-version", "missing-field",
         "unknown-field", "wrong-field-type", "nan-array", "huge-declared-array", "deep-nesting", "oversized")
#: what a key without a request payload gets garbage built from (a class with arrays, strings, ints)
STAND_IN: type[Message] = Embedding
#: the size of every free (None) dimension in :func:`example_message`
EXAMPLE_DIM = 8
MIB = 1 << 20
LARGE_BYTES = (8 * MIB, 64 * MIB)


# --------------------------------------------------------------------------- schema


@dataclass(frozen=True)
class _Field:
    name: str
    hint: Any  # Optional stripped
    spec: ArraySpec | None
    required: bool

    @property
    def shape(self) -> str:
        """``array`` / ``dict`` / ``list`` (holding arrays), or ``""`` for a field without arrays."""
        if self.spec is None:
            return ""
        return {dict: "dict", list: "list"}.get(get_origin(self.hint), "array")


def _strip_optional(hint: Any) -> Any:
    if get_origin(hint) in (Union, types.UnionType):
        args = [a for a in get_args(hint) if a is not type(None)]
        if len(args) == 1:
            return args[0]
    return hint


@cache
def _fields(cls: type[Message]) -> tuple[_Field, ...]:
    hints = typing.get_type_hints(cls, localns=vars(typing))
    return tuple(
        _Field(f.name, _strip_optional(hints[f.name]), f.metadata.get("array"),
               f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING)
        for f in dataclasses.fields(cls)
    )


# --------------------------------------------------------------------------- valid examples


def _example_array(spec: ArraySpec | None, rng: np.random.Generator) -> np.ndarray:
    dtype = np.dtype(spec.dtypes[0] if spec is not None else "float32")
    shape = tuple(EXAMPLE_DIM if d is None else d for d in (spec.shape if spec and spec.shape is not None else (None,)))
    if dtype.kind == "f":
        return rng.random(shape).astype(dtype)
    if dtype.kind == "b":
        return np.zeros(shape, dtype)
    return rng.integers(0, 5, shape).astype(dtype)


def _example_value(hint: Any, spec: ArraySpec | None, rng: np.random.Generator) -> Any:
    hint = _strip_optional(hint)
    if hint is np.ndarray:
        return _example_array(spec, rng)
    if isinstance(hint, type) and issubclass(hint, Message):
        return example_message(hint, rng)
    scalars: dict[Any, Callable[[], Any]] = {
        bool: lambda: False, int: lambda: int(rng.integers(0, 100)), float: lambda: float(rng.random()),
        str: lambda: f"fuzz-{int(rng.integers(10**6))}", bytes: lambda: rng.bytes(8),
    }
    if hint in scalars:
        return scalars[hint]()
    if get_origin(hint) is list:
        return [_example_value(get_args(hint)[0], spec, rng)]
    if get_origin(hint) is dict:
        kt, vt = get_args(hint)
        return {"front" if kt is str else _example_value(kt, None, rng): _example_value(vt, spec, rng)}
    return None  # Any


def example_message(cls: type[Message], rng: np.random.Generator) -> Message:
    """A valid instance of ``cls`` built from its schema: every array-bearing field filled
    (``ArraySpec`` dtype, free dimensions of size :data:`EXAMPLE_DIM`, so batch/history sizes
    agree), required scalars drawn from ``rng``, other fields left at their defaults."""
    values = {f.name: _example_value(f.hint, f.spec, rng) for f in _fields(cls) if f.required or f.spec is not None}
    try:
        return cls(**values)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"cannot build an example {cls.TYPE} from its schema: {exc}") from None


# --------------------------------------------------------------------------- malformed payloads


def _pack(obj: Any) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def _nd(dtype: str, shape: Sequence[int], data: bytes) -> dict[str, Any]:
    return {"__nd__": 1, "dtype": dtype, "shape": list(shape), "data": data}


def _in_field(f: _Field, value: Any) -> Any:
    """An array-shaped wire value as the field holds it (in a map or list for such fields)."""
    return {"front": value} if f.shape == "dict" else [value] if f.shape == "list" else value


class _Maker:
    """Builds each kind of malformed payload for one class (``None``: :data:`STAND_IN`, with
    type names no message has, so nothing decodes as any message)."""

    def __init__(self, rng: np.random.Generator, cls: type[Message] | None) -> None:
        self.rng, self.bare = rng, cls is None
        self.cls = STAND_IN if cls is None else cls
        self.valid = example_message(self.cls, rng).encode()
        self.body: dict[str, Any] = msgpack.unpackb(self.valid, raw=False, strict_map_key=False)["body"]
        self.fields = _fields(self.cls)
        self.arrays = [f for f in self.fields if f.spec is not None]
        self.typed = [f for f in self.fields if f.hint is not Any]

    def pick(self, seq: Sequence[Any]) -> Any:
        return seq[int(self.rng.integers(len(seq)))]

    def envelope(self, body: Any, mtype: Any = None, version: Any = None) -> bytes:
        return _pack({"type": self.cls.TYPE if mtype is None else mtype,
                      "v": self.cls.VERSION if version is None else version, "body": body})

    def with_field(self, name: str, value: Any) -> bytes:
        return self.envelope({**self.body, name: value})

    def array_slot(self) -> tuple[_Field, bool]:
        """An array field (True), else a typed scalar field an array map is wrong for (False)."""
        return (self.pick(self.arrays), True) if self.arrays else (self.pick(self.typed), False)

    # -- the kinds
    def random_bytes(self) -> bytes:
        return self.rng.bytes(int(self.rng.integers(1 if self.bare else 0, 513)))

    def truncated(self) -> bytes:
        return self.valid[: int(self.rng.integers(1 if self.bare else 0, len(self.valid)))]

    def not_an_envelope(self) -> bytes:
        choices = [int(self.rng.integers(-(2**40), 2**40)), [1, "two", None], "Observation", None, 3.5,
                   {"type": self.cls.TYPE, "body": self.body}, {"type": self.cls.TYPE, "v": 1, "body": {}, "x": 0}]
        return _pack(self.pick(choices))

    def wrong_type(self) -> bytes:
        others = [] if self.bare else [t for t in sorted(registered_types()) if t != self.cls.TYPE]
        return self.envelope(self.body, mtype=self.pick([*others, "NoSuchMessage", "", 42, self.cls.TYPE.lower()]))

    def wrong_version(self) -> bytes:
        return self.envelope(self.body, version=self.pick([99, -1, self.cls.VERSION + 1, "1", True, 1.5]))

    def missing_field(self) -> bytes:
        required = [f.name for f in self.fields if f.required]
        if not required:  # nothing to leave out of the body: leave out the body
            return _pack({"type": self.cls.TYPE, "v": self.cls.VERSION})
        gone = self.pick(required)
        return self.envelope({k: v for k, v in self.body.items() if k != gone})

    def unknown_field(self) -> bytes:
        name = self.pick([f"fuzz_{int(self.rng.integers(10**6))}", 7, "__nd__"])
        return self.envelope({**self.body, name: self.pick([0, "x", None, [1]])})

    def wrong_field_type(self) -> bytes:
        f = self.pick(self.typed)
        return self.with_field(f.name, 12345 if f.hint is str else "fuzz")

    def nan_array(self) -> bytes:
        float_arrays = [f for f in self.arrays if any(np.dtype(d).kind == "f" for d in f.spec.dtypes)]  # type: ignore[union-attr]
        f, is_array = (self.pick(float_arrays), True) if float_arrays else self.array_slot()
        spec = f.spec or ArraySpec(("float32",))
        shape = [EXAMPLE_DIM if d is None else d for d in (spec.shape or (None,))]
        wrong = [d for d in ("float64", "float32", "float16") if d not in spec.dtypes]
        floats = [d for d in spec.dtypes if np.dtype(d).kind == "f"]
        if floats and spec.shape is not None and self.rng.integers(2):  # allowed dtype, one dimension too many
            dtype, shape = floats[0], [*shape, 2]
        else:
            dtype = wrong[0] if wrong else "float64"
        arr = self.rng.choice(np.array([np.nan, np.inf, -np.inf]), size=shape).astype(dtype)
        value = _nd(dtype, arr.shape, arr.tobytes())
        return self.with_field(f.name, _in_field(f, value) if is_array else value)

    def huge_declared_array(self) -> bytes:
        f, is_array = self.array_slot()
        dtype = f.spec.dtypes[0] if f.spec is not None else "float32"
        shape = self.pick([[10**9, 10], [10**9, 10**9], [2**31, 2**31, 4], [MAX_ARRAY_ELEMENTS + 1]])
        value = _nd(dtype, shape, self.rng.bytes(int(self.rng.integers(0, 64))))
        return self.with_field(f.name, _in_field(f, value) if is_array else value)

    def deep_nesting(self) -> bytes:
        depth = int(self.rng.integers(10_000, 12_001))
        variant = int(self.rng.integers(3))
        if variant == 0:
            return b"\x91" * depth + b"\xc0"
        if variant == 1:
            return b"\x81\xa1k" * depth + b"\xc0"
        head = b"\x83" + _pack("type") + _pack(self.cls.TYPE) + _pack("v") + _pack(self.cls.VERSION) + _pack("body")
        return head + b"\x81" + _pack(self.pick(self.fields).name) + b"\x91" * depth + b"\xc0"

    def oversized(self) -> bytes:
        variant = int(self.rng.integers(3))
        if variant == 2:  # just over the codec's cap
            return bytes(MAX_MESSAGE_BYTES + int(self.rng.integers(1, 1025)))
        size = int(self.rng.integers(LARGE_BYTES[0], LARGE_BYTES[1] - 4096))
        if variant == 1:
            return bytes(size)
        blob = bytes(size)
        strs = [f for f in self.fields if f.hint is str]
        if self.arrays:  # far more data than the declared shape holds
            f = self.pick(self.arrays)
            return self.with_field(f.name, _in_field(f, _nd(f.spec.dtypes[0], [EXAMPLE_DIM], blob)))  # type: ignore[union-attr]
        return self.with_field(self.pick(strs or self.typed).name, blob)


def malformed_payloads(rng: np.random.Generator, cls: type[Message] | None, n: int,
                       max_large: int = 2) -> Iterator[tuple[str, bytes]]:
    """``n`` (kind, payload) pairs, the kinds of :data:`KINDS` in turn, each refused by
    ``decode(payload, cls)``; at most ``max_large`` ``oversized`` ones (others: ``random-bytes``).
    ``cls`` None: a key without a request payload; every payload is then non-empty and no message."""
    maker = _Maker(rng, cls)
    large = 0
    for i in range(n):
        kind = KINDS[i % len(KINDS)]
        if kind == "oversized":
            if large >= max_large:
                kind = "random-bytes"
            else:
                large += 1
        yield kind, getattr(maker, kind.replace("-", "_"))()


__all__ = ["EXAMPLE_DIM", "KINDS", "STAND_IN", "example_message", "malformed_payloads"]
