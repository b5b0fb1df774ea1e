"""msgpack wire codec with validation at the edge.

Every message travels as one msgpack map::

    {"type": "<MessageClass.TYPE>", "v": <schema version int>, "body": {<field>: <value>, ...}}

numpy arrays are encoded as a map ``{"__nd__": 1, "dtype": "<numpy dtype str>", "shape": [...],
"data": <raw C-order bytes>}`` — never as nested lists (platform-facts: ~30 ms per image as lists,
~1 ms as bytes).

:func:`decode` checks, in order: total size, msgpack well-formedness, envelope shape, message
type, schema version, that every field is present and no unknown field is, each field's type
(recursively through ``list``, ``dict``, ``Optional`` and nested messages), and for arrays that
dtype, shape and byte count agree and respect the field's declared constraints and size limits.
Anything wrong raises exactly one exception type, :class:`ProtocolError`, whose ``field`` names
the offending field path (e.g. ``Observation.images['front']``).

Each message class's body is decoded by a decoder compiled once, on its first use (or by
:func:`prepare`), from its schema: one checker closure per field with the hint's branches chosen
then, so no typing introspection runs per message. A field type the codec cannot check is a
schema bug and fails loudly at compile time.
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


class Message:
    """Base class of wire messages: a frozen dataclass with ``TYPE`` and ``VERSION``."""

    TYPE: ClassVar[str] = ""
    VERSION: ClassVar[int] = 1

    def encode(self) -> bytes:
        return encode(self)


_REGISTRY: dict[str, type[Message]] = {}
M = TypeVar("M", bound=Message)


def register(cls: type[M]) -> type[M]:
    """Class decorator: make a Message dataclass known to :func:`decode`."""
    if not cls.TYPE:
        raise TypeError(f"{cls.__name__} has no TYPE")
    if cls.TYPE in _REGISTRY:
        raise TypeError(f"message type {cls.TYPE!r} registered twice")
    _REGISTRY[cls.TYPE] = cls
    return cls


def registered_types() -> dict[str, type[Message]]:
    """Message type name → class, for every registered message."""
    return dict(_REGISTRY)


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


# --------------------------------------------------------------------------- decoding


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


# --------------------------------------------------------------------------- compiled decoders
#
# Each message class gets a decoder built once from its schema: a tuple of (field, checker
# closure, default) with each hint's branch chosen at build time. tests/unit/test_codec.py holds
# them to the outcomes pinned for the malformed-input corpora (tests/unit/codec_corpus.py).

Checker = typing.Callable[[Any, str], Any]
_DECODERS: dict[type, typing.Callable[[Any, str], Any]] = {}
_NO_DEFAULT, _DEFAULT, _FACTORY = 0, 1, 2


_ND_KEYS = frozenset({"__nd__", "dtype", "shape", "data"})


def _compile_array_parts(spec: ArraySpec | None) -> typing.Callable[[Any, Any, Any, str], np.ndarray]:
    """The checks of one encoded ndarray's parts (dtype name, shape list, data bytes) → the array."""
    # the spec's dtype check done on the wire name: ``dt`` (hence the array's dtype) is
    # np.dtype(name), so "name in allowed_names" is "arr.dtype in spec._allowed"
    allowed_names = (
        frozenset(n for n, dt in _DTYPE_OF.items() if dt in spec._allowed)  # type: ignore[attr-defined]
        if spec is not None
        else None
    )
    want = spec.shape if spec is not None else None
    want_ndim = len(want) if want is not None else -1
    fixed = tuple((i, w) for i, w in enumerate(want) if w is not None) if want is not None else ()
    frombuffer = np.frombuffer
    dtype_of = _DTYPE_OF

    def parts(dtype: Any, shape: Any, data: Any, path: str) -> np.ndarray:
        dt = dtype_of.get(dtype) if isinstance(dtype, str) else None
        if dt is None:
            raise ProtocolError(f"dtype {brief(dtype)} not allowed", path)
        if not isinstance(shape, list) or len(shape) > MAX_ARRAY_NDIM:
            raise ProtocolError(f"bad shape {brief(shape)}", path)
        count = 1
        for s in shape:
            if (type(s) is not int and (not isinstance(s, int) or isinstance(s, bool))) or s < 0:
                raise ProtocolError(f"bad shape {brief(shape)}", path)
            count *= s
        if count > MAX_ARRAY_ELEMENTS:
            raise ProtocolError(f"{count} elements exceed the limit of {MAX_ARRAY_ELEMENTS}", path)
        if type(data) is not bytes and not isinstance(data, bytes):
            raise ProtocolError("array data is not bytes", path)
        if len(data) != count * dt.itemsize:
            raise ProtocolError(f"{len(data)} bytes do not match shape {shape} of {dtype}", path)
        arr = frombuffer(data, dt)  # dtype positional: a keyword costs more than the call
        if len(shape) != 1:
            arr = arr.reshape(shape)
        if allowed_names is not None:
            if dtype not in allowed_names:
                raise ProtocolError(f"dtype {arr.dtype} not allowed, expected one of {list(spec.dtypes)}", path)  # type: ignore[union-attr]
            if want_ndim >= 0:
                if len(shape) != want_ndim:
                    raise ProtocolError(f"expected {want_ndim} dimensions, got shape {arr.shape}", path)
                for i, w in fixed:
                    if shape[i] != w:
                        raise ProtocolError(f"dimension {i} is {arr.shape[i]}, expected {w} (shape {arr.shape})", path)
        return arr

    return parts


def _compile_array(spec: ArraySpec | None) -> Checker:
    parts = _compile_array_parts(spec)

    def dec(raw: Any, path: str) -> np.ndarray:
        if not isinstance(raw, dict) or raw.get("__nd__") != 1:
            raise ProtocolError("expected an encoded ndarray", path)
        if raw.keys() != _ND_KEYS:
            raise ProtocolError(f"ndarray keys {sorted(map(str, raw))} != [__nd__, data, dtype, shape]", path)
        return parts(raw["dtype"], raw["shape"], raw["data"], path)

    return dec


def _dec_bool(raw: Any, path: str) -> bool:
    if not isinstance(raw, bool):
        raise ProtocolError(f"expected bool, got {type(raw).__name__}", path)
    return raw


def _dec_int(raw: Any, path: str) -> int:
    if not isinstance(raw, int) or isinstance(raw, bool):
        raise ProtocolError(f"expected int, got {type(raw).__name__}", path)
    return raw


def _dec_float(raw: Any, path: str) -> float:
    if type(raw) is float:
        return raw
    if isinstance(raw, bool) or not isinstance(raw, int | float):
        raise ProtocolError(f"expected float, got {type(raw).__name__}", path)
    return float(raw)


def _dec_str(raw: Any, path: str) -> str:
    if not isinstance(raw, str):
        raise ProtocolError(f"expected str, got {type(raw).__name__}", path)
    if len(raw) > MAX_STRING_CHARS:
        raise ProtocolError(f"string of {len(raw)} chars exceeds {MAX_STRING_CHARS}", path)
    return raw


def _dec_bytes(raw: Any, path: str) -> bytes:
    if not isinstance(raw, bytes):
        raise ProtocolError(f"expected bytes, got {type(raw).__name__}", path)
    return raw


def _dec_any(raw: Any, path: str) -> Any:
    return raw


_SCALARS: tuple[tuple[Any, Checker], ...] = (
    (bool, _dec_bool), (int, _dec_int), (float, _dec_float), (str, _dec_str), (bytes, _dec_bytes), (Any, _dec_any),
)


def _compile_hint(hint: Any, spec: ArraySpec | None) -> Checker:
    """The checker of one field hint, chosen once; ``TypeError`` for a hint the codec cannot check."""
    optional, inner = _is_optional(hint)
    if optional:
        dec_inner = _compile_hint(inner, spec)

        def dec_optional(raw: Any, path: str) -> Any:
            return None if raw is None else dec_inner(raw, path)

        return dec_optional
    hint = inner
    if hint is np.ndarray:
        return _compile_array(spec)
    if isinstance(hint, type) and issubclass(hint, Message):
        cls = hint

        def dec_message(raw: Any, path: str) -> Any:  # resolved when called: recursive schemas
            return _decoder(cls)(raw, path)

        return dec_message
    for scalar, chk in _SCALARS:
        if hint is scalar:
            return chk
    origin = get_origin(hint)
    if origin is list and len(get_args(hint)) == 1:
        (item,) = get_args(hint)
        dec_item = _compile_hint(item, spec)

        def dec_list(raw: Any, path: str) -> list:
            if not isinstance(raw, list):
                raise ProtocolError(f"expected list, got {type(raw).__name__}", path)
            if len(raw) > MAX_CONTAINER_ITEMS:
                raise ProtocolError(f"list of {len(raw)} items exceeds {MAX_CONTAINER_ITEMS}", path)
            return [dec_item(v, f"{path}[{i}]") for i, v in enumerate(raw)]

        return dec_list
    if origin is dict and len(get_args(hint)) == 2:
        kt, vt = get_args(hint)
        dec_key, dec_value = _compile_hint(kt, None), _compile_hint(vt, spec)

        def dec_dict(raw: Any, path: str) -> dict:
            if not isinstance(raw, dict):
                raise ProtocolError(f"expected map, got {type(raw).__name__}", path)
            if len(raw) > MAX_CONTAINER_ITEMS:
                raise ProtocolError(f"map of {len(raw)} items exceeds {MAX_CONTAINER_ITEMS}", path)
            out = {}
            key_path = f"{path}.<key>"
            for k, v in raw.items():
                key = dec_key(k, key_path)  # the key first, as the reference does
                out[key] = dec_value(v, f"{path}[{brief(k)}]")
            return out

        return dec_dict
    raise TypeError(f"unsupported field type {hint!r}")  # a schema bug, reported when the decoder is built


#: the Python type a wire value of a field may have to be taken as it is, per simple hint
_EXACT: dict[Any, type] = {bool: bool, int: int, float: float, str: str, bytes: bytes}
_ABSENT = object()


def _compile_message(cls: type[M]) -> typing.Callable[[Any, str], M]:
    schema = _schema(cls)
    names = _FIELD_NAMES[cls]
    top = cls.TYPE  # the path of a top-level message: its field paths are built once
    fields = []
    for name, hint, spec, f in schema:
        if f.default is not dataclasses.MISSING:
            kind, default = _DEFAULT, f.default
        elif f.default_factory is not dataclasses.MISSING:
            kind, default = _FACTORY, f.default_factory
        else:
            kind, default = _NO_DEFAULT, None
        try:
            chk = _compile_hint(hint, spec)
        except TypeError as exc:
            raise TypeError(f"{cls.__name__}.{name}: {exc}") from None
        # a value of exactly the field's simple type needs no checker (a str still its length)
        exact = _EXACT.get(_is_optional(hint)[1])
        fields.append((name, chk, exact, kind, default, "." + name, f"{top}.{name}"))
    plan = tuple(fields)
    issuperset = names.issuperset
    max_chars = MAX_STRING_CHARS

    def decode_body(body: Any, path: str) -> M:
        if type(body) is not dict and not isinstance(body, dict):
            raise ProtocolError(f"body is {type(body).__name__}, expected a map", path)
        if not issuperset(body):
            unknown = _names([k for k in body if k not in names])
            raise ProtocolError(f"unknown field(s) {unknown}", path)
        nested = path != top
        values = {}
        for name, chk, exact, kind, default, suffix, top_path in plan:
            raw = body.get(name, _ABSENT)
            if raw is _ABSENT:
                if kind == _DEFAULT:
                    values[name] = default
                elif kind == _FACTORY:
                    values[name] = default()
                else:
                    raise ProtocolError("missing field", path + suffix if nested else top_path)
            elif type(raw) is exact and (exact is not str or len(raw) <= max_chars):
                values[name] = raw
            else:
                values[name] = chk(raw, path + suffix if nested else top_path)
        if build is None:
            try:
                return cls(**values)
            except (ValueError, TypeError) as exc:  # __post_init__ validation of the message class
                raise ProtocolError(str(exc), path) from None
        obj = new(cls)
        obj.__dict__.update(values)
        if post_init is not None:
            try:
                post_init(obj)
            except (ValueError, TypeError) as exc:
                raise ProtocolError(str(exc), path) from None
        return obj

    new = object.__new__
    build = _plain_init(cls, tuple(name for name, *_ in plan))
    post_init = getattr(cls, "__post_init__", None)
    return decode_body


def _plain_init(cls: type, names: tuple[str, ...]) -> bool | None:
    """True when ``cls(**values)`` (every field given) does nothing but set each field and call
    ``__post_init__()``: the ``__init__`` dataclasses generated, taking exactly the fields (no
    InitVar, no init=False field), no ``__new__`` or ``__slots__`` of its own, no descriptor named
    like a field. The decoder then sets the instance's ``__dict__`` itself (a third of the cost of
    a small message); otherwise (None) it calls the class."""
    init = cls.__dict__.get("__init__")
    code = getattr(init, "__code__", None)
    if (
        code is None
        or code.co_filename != "<string>"  # written by dataclasses
        or not getattr(cls, "__dataclass_params__", None)
        or cls.__new__ is not object.__new__
        or code.co_varnames[1 : code.co_argcount + code.co_kwonlyargcount] != names
        or any("__slots__" in vars(k) for k in cls.__mro__)
        or any(hasattr(type(getattr(cls, n, None)), "__set__") for n in names)
    ):
        return None
    return True


def _decoder(cls: type[M]) -> typing.Callable[[Any, str], M]:
    """The compiled body decoder of a message class, built on first use."""
    try:
        return _DECODERS[cls]
    except KeyError:
        dec = _DECODERS[cls] = _compile_message(cls)
        return dec


_ENVELOPE_KEYS = frozenset({"type", "v", "body"})


def _open(data: Any, expect: Any) -> tuple[type[Message], Any, str]:
    """Checks of the payload and envelope (everything before the body): (class, body, type name)."""
    if type(data) is not bytes and not isinstance(data, bytes | bytearray | memoryview):
        raise ProtocolError(f"payload is {type(data).__name__}, expected bytes")
    if len(data) > MAX_MESSAGE_BYTES:
        raise ProtocolError(f"payload of {len(data)} bytes exceeds {MAX_MESSAGE_BYTES}")
    try:
        env = msgpack.unpackb(
            data if type(data) is bytes else bytes(data),
            raw=False,
            strict_map_key=False,
            max_bin_len=MAX_MESSAGE_BYTES,
            max_str_len=MAX_MESSAGE_BYTES,
        )
    except Exception as exc:  # msgpack raises many types (ExtraData, FormatError, ValueError, ...)
        raise ProtocolError(f"not valid msgpack ({type(exc).__name__}: {exc})") from None
    if not isinstance(env, dict) or len(env) != 3 or not _ENVELOPE_KEYS.issuperset(env):
        raise ProtocolError("envelope must be a map with exactly the keys type, v, body")
    mtype, version = env["type"], env["v"]
    if not isinstance(mtype, str) or mtype not in _REGISTRY:
        raise ProtocolError(f"unknown message type {brief(mtype)}; known: {sorted(_REGISTRY)}", "type")
    cls = _REGISTRY[mtype]
    if expect is not None:
        allowed = expect if isinstance(expect, tuple) else (expect,)
        if cls not in allowed:
            raise ProtocolError(f"got {mtype}, expected {' or '.join(c.TYPE for c in allowed)}", "type")
    if not isinstance(version, int) or isinstance(version, bool) or version != cls.VERSION:
        raise ProtocolError(f"schema version {brief(version)} of {mtype} is not supported (this build speaks v{cls.VERSION})", "v")
    return cls, env["body"], mtype


def prepare(*classes: type[Message]) -> None:
    """Build the decoders of ``classes`` now (otherwise built by their first message): a service
    calls it for what it will receive, so its first query is not the one that pays for them."""
    for cls in classes:
        _decoder(cls)


def decode(data: bytes | bytearray | memoryview, expect: type[M] | tuple[type[Message], ...] | None = None) -> M:
    """msgpack bytes → validated Message. Raises only :class:`ProtocolError`.

    ``expect`` restricts the accepted message class(es); a valid message of another type is refused.
    """
    cls, body, mtype = _open(data, expect)
    return _decoder(cls)(body, mtype)  # type: ignore[return-value]
