"""The body decoders, one per message class, compiled from its schema on first use.

A decoder is a closure over a plan: per field, its name, a checker closure chosen once from the
field's type hint (scalars, ``list``, ``dict``, ``Optional``, nested messages, ndarrays with their
:class:`~aba_proto.schema.ArraySpec`), the field's default and its error paths. Decoding a body
then runs no typing introspection. A field type no checker exists for is a schema bug and raises
``TypeError`` when the decoder is built. tests/unit/test_codec.py holds the decoders to the
outcomes pinned for the malformed-input corpora (tests/unit/codec_corpus.py).
"""

from __future__ import annotations

import dataclasses
import typing
from typing import Any, get_args, get_origin

import numpy as np

from .schema import (
    _DTYPE_OF,
    _FIELD_NAMES,
    MAX_ARRAY_ELEMENTS,
    MAX_ARRAY_NDIM,
    MAX_CONTAINER_ITEMS,
    MAX_STRING_CHARS,
    ArraySpec,
    M,
    Message,
    ProtocolError,
    _is_optional,
    _names,
    _schema,
    brief,
)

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
