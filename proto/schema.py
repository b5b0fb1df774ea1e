"""What a wire message may be: the size limits and allowed dtypes, :class:`ProtocolError`, the
:class:`Message` base class and its registry, :func:`array` field constraints, each message
class's field schema (name, type hint, array constraints), read once per class, and
:func:`encode`, which writes a message by that schema.

Imports nothing of the package: :mod:`aba_proto.decoders` and :mod:`aba_proto.codec` build on it.
"""

from __future__ import annotations

import contextlib
import dataclasses
import types
import typing
from dataclasses import dataclass
from typing import Any, ClassVar, TypeVar, Union, get_args, get_origin, get_type_hints

import msgpack
import numpy as np

#: Upper bound on one encoded message (bytes). Two 640×480 RGB images are ~1.8 MB.
MAX_MESSAGE_BYTES = 64 * 1024 * 1024
#: Upper bound on one array's element count.
MAX_ARRAY_ELEMENTS = 16 * 1024 * 1024
MAX_ARRAY_NDIM = 6
MAX_STRING_CHARS = 64 * 1024
MAX_CONTAINER_ITEMS = 65536
#: dtypes accepted on the wire (anything else, e.g. object arrays, is refused).
ALLOWED_DTYPES = frozenset(
    {"uint8", "int8", "uint16", "int16", "uint32", "int32", "int64", "uint64", "float16", "float32", "float64", "bool"}
)
# numpy dtype ↔ its wire name, looked up instead of ``str(dtype)`` (a Python-level call in numpy,
# several µs per array, paid on every message)
_WIRE_NAME: dict[np.dtype, str] = {np.dtype(n): n for n in ALLOWED_DTYPES}
_DTYPE_OF: dict[str, np.dtype] = {n: np.dtype(n) for n in ALLOWED_DTYPES}


def brief(value: Any, limit: int = 60) -> str:
    """A short description of a wire value for an error message, safe for anything a sender can
    build: the repr of a scalar or a string cut to ``limit`` characters, the type and length of a
    container (never the recursive repr of sender-chosen nesting, which can be thousands deep)."""
    if value is None or isinstance(value, bool | int | float):
        return repr(value)[:limit]
    if isinstance(value, str | bytes):
        return repr(value[:limit]) + ("…" if len(value) > limit else "")
    try:
        return f"<{type(value).__name__} of {len(value)}>"
    except TypeError:
        return f"<{type(value).__name__}>"


def _names(keys: Any, limit: int = 5) -> list[str]:
    """At most ``limit`` of a sender's field names, each cut to 40 characters (error messages and
    the rejection counts stay small whatever the sender wrote)."""
    out = [str(k)[:40] for k in list(keys)[:limit]]
    return [*out, "…"] if len(keys) > limit else out


class ProtocolError(ValueError):
    """A message could not be encoded or decoded; ``field`` names where (may be empty)."""

    def __init__(self, reason: str, field: str = "") -> None:
        self.reason = reason
        self.field = field
        super().__init__(f"{field}: {reason}" if field else reason)


@dataclass(frozen=True)
class ArraySpec:
    """Constraints of an ndarray field: allowed dtypes and a shape pattern.

    ``shape`` entries are ints (exact) or ``None`` (any size); ``shape=None`` allows any rank.
    """

    dtypes: tuple[str, ...]
    shape: tuple[int | None, ...] | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "_allowed", frozenset(np.dtype(d) for d in self.dtypes))

    def check(self, arr: np.ndarray, path: str) -> None:
        if arr.dtype not in self._allowed:  # type: ignore[attr-defined]
            raise ProtocolError(f"dtype {arr.dtype} not allowed, expected one of {list(self.dtypes)}", path)
        if self.shape is not None:
            if arr.ndim != len(self.shape):
                raise ProtocolError(f"expected {len(self.shape)} dimensions, got shape {arr.shape}", path)
            for i, (got, want) in enumerate(zip(arr.shape, self.shape, strict=True)):
                if want is not None and got != want:
                    raise ProtocolError(f"dimension {i} is {got}, expected {want} (shape {arr.shape})", path)


def array(dtypes: str | tuple[str, ...], shape: tuple[int | None, ...] | None = None, **kw: Any) -> Any:
    """A dataclass field holding an ndarray with the given constraints."""
    if isinstance(dtypes, str):
        dtypes = (dtypes,)
    return dataclasses.field(metadata={"array": ArraySpec(tuple(dtypes), shape)}, **kw)


#: the media type of every payload, declared as its Zenoh encoding (:func:`encoding_of`)
MEDIA_TYPE = "application/msgpack"


class Message:
    """Base class of wire messages: a frozen dataclass with ``TYPE`` and ``VERSION``."""

    TYPE: ClassVar[str] = ""
    VERSION: ClassVar[int] = 1

    def encode(self) -> bytes:
        """This message as msgpack bytes (:func:`encode`)."""
        return encode(self)


def encoding_of(cls: type[Message]) -> str:
    """The Zenoh encoding a payload of ``cls`` declares, so that any subscriber can tell what it
    gets without decoding it: ``application/msgpack;aba.<TYPE>;v=<VERSION>``."""
    return f"{MEDIA_TYPE};aba.{cls.TYPE};v={cls.VERSION}"


_REGISTRY: dict[str, type[Message]] = {}
M = TypeVar("M", bound=Message)


def register(cls: type[M]) -> type[M]:
    """Class decorator: make a Message dataclass known to :func:`aba_proto.codec.decode`."""
    if not cls.TYPE:
        raise TypeError(f"{cls.__name__} has no TYPE")
    if cls.TYPE in _REGISTRY:
        raise TypeError(f"message type {cls.TYPE!r} registered twice")
    _REGISTRY[cls.TYPE] = cls
    return cls


def registered_types() -> dict[str, type[Message]]:
    """Message type name → class, for every registered message."""
    return dict(_REGISTRY)


# --------------------------------------------------------------------------- schema introspection


_OPTIONAL: dict[Any, tuple[bool, Any]] = {}


def _is_optional(hint: Any) -> tuple[bool, Any]:
    """(True, T) for ``T | None``, else (False, hint); memoised (hints are few and hashable)."""
    try:
        return _OPTIONAL[hint]
    except (KeyError, TypeError):
        pass
    out: tuple[bool, Any] = (False, hint)
    if get_origin(hint) in (Union, types.UnionType):
        args = [a for a in get_args(hint) if a is not type(None)]
        if len(args) == 1 and len(get_args(hint)) == 2:
            out = (True, args[0])
    with contextlib.suppress(TypeError):  # an unhashable hint is not memoised
        _OPTIONAL[hint] = out
    return out


#: per message class: (name, type hint, ArraySpec or None, dataclasses.Field) of each field
_SCHEMAS: dict[type, tuple[tuple[str, Any, ArraySpec | None, dataclasses.Field], ...]] = {}
_FIELD_NAMES: dict[type, frozenset[str]] = {}


def _schema(cls: type[Message]) -> tuple[tuple[str, Any, ArraySpec | None, dataclasses.Field], ...]:
    try:
        return _SCHEMAS[cls]
    except KeyError:
        hints = get_type_hints(cls, include_extras=False, localns=vars(typing))
        out = tuple((f.name, hints[f.name], f.metadata.get("array"), f) for f in dataclasses.fields(cls))
        _FIELD_NAMES[cls] = frozenset(name for name, *_ in out)
        _SCHEMAS[cls] = out
        return out


# --------------------------------------------------------------------------- encoding


def _to_wire(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        name = _WIRE_NAME.get(value.dtype)
        if name is None:
            raise ProtocolError(f"cannot encode array of dtype {value.dtype}")
        arr = np.ascontiguousarray(value)
        return {"__nd__": 1, "dtype": name, "shape": list(arr.shape), "data": arr.tobytes()}
    if isinstance(value, Message):
        return {name: _to_wire(getattr(value, name)) for name, *_rest in _schema(type(value))}
    if isinstance(value, dict):
        return {k: _to_wire(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_to_wire(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


def encode(msg: Message) -> bytes:
    """Message → msgpack bytes (the envelope described in the module docstring)."""
    if not isinstance(msg, Message) or not dataclasses.is_dataclass(msg):
        raise ProtocolError(f"not a message: {type(msg).__name__}")
    body = _to_wire(msg)
    try:
        data = msgpack.packb({"type": msg.TYPE, "v": msg.VERSION, "body": body}, use_bin_type=True)
    except (TypeError, ValueError, OverflowError) as exc:
        raise ProtocolError(f"cannot encode: {exc}", msg.TYPE) from None
    if len(data) > MAX_MESSAGE_BYTES:
        raise ProtocolError(f"encoded size {len(data)} exceeds {MAX_MESSAGE_BYTES} bytes", msg.TYPE)
    return data
