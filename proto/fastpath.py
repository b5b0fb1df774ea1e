"""A faster decoder for messages of a known class: msgspec parses and type-checks the envelope
and body in C, then the codec's own array checks build the arrays.

It may only *accept*: whatever it cannot decode (a malformed message, a type it does not model,
a check that fails) it leaves to the compiled decoder (:mod:`aba_proto.codec`), which accepts or
refuses as before and gives its error (reason and field path). So errors are unchanged, and the
fast path is held to one rule, tested in ``tests/unit/test_codec_fastpath.py``: what it accepts,
the compiled decoder accepts too, with equal values.

Modelled field types: ``bool``, ``int``, ``float``, ``str`` and ``bytes``, ``np.ndarray`` (an
:class:`~aba_proto.codec.ArraySpec` field), ``X | None``, ``list[X]`` and ``dict[str, X]`` of
those, and nested messages (their bodies, modelled the same way), with the codec's limits (string
length, container items). A class with any other field type (``Any``, a dict with other keys)
has no fast decoder.

Cost (``python -m aba_proto.bench``, docs/results/bench-codec.json): a MatchReply with six arrays
decodes in a fraction of the compiled decoder's time.
"""

from __future__ import annotations

import dataclasses
import typing
from typing import Annotated, Any, Literal, get_args, get_origin

import msgspec
import numpy as np

from . import codec

_Str = Annotated[str, msgspec.Meta(max_length=codec.MAX_STRING_CHARS)]


class _Nd(msgspec.Struct, forbid_unknown_fields=True):
    """An encoded ndarray: ``{"__nd__": 1, "dtype", "shape", "data"}`` (msgspec checks the keys and
    their types; the codec's array checks the rest)."""

    nd: Literal[1] = msgspec.field(name="__nd__")
    dtype: str
    shape: list[int]
    data: bytes


class _Unmodelled(Exception):
    """A field type the fast path does not model: the class gets no fast decoder."""


#: converts a msgspec-decoded field value to the message's (None: used as is)
Convert = typing.Callable[[Any, str], Any] | None


def _model(hint: Any, spec: codec.ArraySpec | None) -> tuple[Any, Convert]:
    """(msgspec type, converter) of one field hint."""
    optional, inner = codec._is_optional(hint)
    if optional:  # None passes through every converter's caller
        t, conv = _model(inner, spec)
        return t | None, conv
    hint = inner
    if hint is np.ndarray:
        parts = codec._compile_array_parts(spec)  # the compiled decoder's own array checks
        return _Nd, (lambda raw, path: parts(raw.dtype, raw.shape, raw.data, path))
    if isinstance(hint, type) and issubclass(hint, codec.Message):  # a nested message: its body
        body, to_message = _body(hint)
        return body, (lambda raw, path: to_message(raw))
    if hint in (bool, int, float, bytes):
        return hint, None
    if hint is str:
        return _Str, None
    origin, args = get_origin(hint), get_args(hint)
    limit = msgspec.Meta(max_length=codec.MAX_CONTAINER_ITEMS)
    if origin is list:
        t, conv = _model(args[0], spec)
        if conv is None:
            return Annotated[list[t], limit], None  # type: ignore[valid-type]
        return Annotated[list[t], limit], (  # type: ignore[valid-type]
            lambda raw, path, conv=conv: [conv(v, f"{path}[{i}]") for i, v in enumerate(raw)])
    if origin is dict and args[0] is str:
        t, conv = _model(args[1], spec)
        if conv is None:
            return Annotated[dict[_Str, t], limit], None  # type: ignore[valid-type]
        return Annotated[dict[_Str, t], limit], (  # type: ignore[valid-type]
            lambda raw, path, conv=conv: {k: conv(v, f"{path}[{codec.brief(k)}]") for k, v in raw.items()})
    raise _Unmodelled(repr(hint))


_BODIES: dict[type, tuple[Any, typing.Callable[[Any], Any]]] = {}


def _body(cls: type[codec.M]) -> tuple[Any, typing.Callable[[Any], codec.M]]:
    """(the msgspec Struct of ``cls``'s body, a function from a decoded one to the message, which
    raises where a check fails); :class:`_Unmodelled` when a field type is not modelled. A nested
    message travels as its body (``codec._to_wire``), so it is modelled by the same pair."""
    if cls in _BODIES:
        return _BODIES[cls]
    schema = codec._schema(cls)
    required, defaulted, convs = [], [], []
    for name, hint, spec, f in schema:
        t, conv = _model(hint, spec)
        if f.default is not dataclasses.MISSING:
            defaulted.append((name, t, f.default))
        elif f.default_factory is not dataclasses.MISSING:
            defaulted.append((name, t, msgspec.field(default_factory=f.default_factory)))
        else:
            required.append((name, t))
        if conv is not None:
            convs.append((name, conv, f"{cls.TYPE}.{name}"))
    # msgspec wants the fields with defaults last; the message's order is restored by name
    body = msgspec.defstruct(f"{cls.__name__}Body", [*required, *defaulted], forbid_unknown_fields=True)
    names = tuple(x[0] for x in [*required, *defaulted])
    steps = tuple(convs)
    plain = codec._plain_init(cls, tuple(name for name, *_ in schema))
    post_init = getattr(cls, "__post_init__", None)
    new, astuple = object.__new__, msgspec.structs.astuple

    def to_message(decoded: Any) -> codec.M:
        values = dict(zip(names, astuple(decoded), strict=True))
        for name, conv, path in steps:
            raw = values[name]
            if raw is not None:  # None only where the field is optional: msgspec checked
                values[name] = conv(raw, path)
        if plain is None:
            return cls(**values)
        obj = new(cls)
        obj.__dict__.update(values)
        if post_init is not None:
            post_init(obj)
        return obj

    _BODIES[cls] = (body, to_message)
    return body, to_message


def build(cls: type[codec.M]) -> typing.Callable[[Any], codec.M | None] | None:
    """The fast decoder of ``cls`` (payload → message, or None where the compiled decoder must
    decide), or None when a field type is not modelled."""
    try:
        body, to_message = _body(cls)
    except _Unmodelled:
        return None
    envelope = msgspec.defstruct(f"{cls.__name__}Envelope", [("type", Literal[cls.TYPE]),  # type: ignore[valid-type]
                                                             ("v", Literal[cls.VERSION]), ("body", body)],
                                 forbid_unknown_fields=True)
    decoder = msgspec.msgpack.Decoder(envelope)

    def decode(data: Any) -> codec.M | None:
        try:
            return to_message(decoder.decode(data).body)
        except Exception:  # msgspec's DecodeError / ValidationError, a failed check: the compiled decoder decides
            return None

    return decode
