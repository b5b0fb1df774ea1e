"""msgpack wire codec with validation at the edge.

Every message travels as one msgpack map::

    {"type": "<MessageClass.TYPE>", "v": <schema version int>, "body": {<field>: <value>, ...}}

numpy arrays are encoded as a map ``{"__nd__": 1, "dtype": "<numpy dtype str>", "shape": [...],
"data": <raw C-order bytes>}``, never as nested lists (a list per pixel costs orders of magnitude
more to build and parse).

:func:`decode` checks, in order: total size, msgpack well-formedness, envelope shape, message
type, schema version, that every field is present and no unknown field is, each field's type
(recursively through ``list``, ``dict``, ``Optional`` and nested messages), and for arrays that
dtype, shape and byte count agree and respect the field's declared constraints and size limits.
Anything wrong raises exactly one exception type, :class:`ProtocolError`, whose ``field`` names
the offending field path (e.g. ``Observation.images['front']``).

This module holds the envelope checks, :func:`decode` and :func:`prepare`, and re-exports the
schema names (:mod:`aba_proto.schema`: limits, :class:`Message`, :func:`encode`, :func:`register`,
:func:`array`, ...). Each message class's body is decoded by a decoder compiled once, on its
first use (or by :func:`prepare`), from its schema (:mod:`aba_proto.decoders`): one checker
closure per field with the hint's branches chosen then, so no typing introspection runs per
message. A field type the codec cannot check is a schema bug and fails loudly at compile time.
"""

from __future__ import annotations

from typing import Any

import msgpack

from .decoders import _decoder
from .schema import (
    _REGISTRY,
    ALLOWED_DTYPES,
    MAX_ARRAY_ELEMENTS,
    MAX_ARRAY_NDIM,
    MAX_CONTAINER_ITEMS,
    MAX_MESSAGE_BYTES,
    MAX_STRING_CHARS,
    MEDIA_TYPE,
    ArraySpec,
    M,
    Message,
    ProtocolError,
    array,
    brief,
    encode,
    encoding_of,
    register,
    registered_types,
)

__all__ = [
    "ALLOWED_DTYPES",
    "MAX_ARRAY_ELEMENTS",
    "MAX_ARRAY_NDIM",
    "MAX_CONTAINER_ITEMS",
    "MAX_MESSAGE_BYTES",
    "MAX_STRING_CHARS",
    "MEDIA_TYPE",
    "ArraySpec",
    "Message",
    "ProtocolError",
    "array",
    "brief",
    "decode",
    "encode",
    "encoding_of",
    "prepare",
    "register",
    "registered_types",
]


# --------------------------------------------------------------------------- decoding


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
