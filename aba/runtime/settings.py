"""Typed, validated settings: a dataclass field declares its default, its help text and its
bounds once (:func:`setting`); :func:`validate` checks an instance against them on construction
(call it from ``__post_init__``) with a message naming the class, the field and the bound; the
CLI builds its options from the same fields (``aba.app.options``)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import MISSING, Field, field, fields
from typing import Any


def setting(default: Any, help: str, *, min: float | None = None, max: float | None = None,
            choices: Sequence[str] | None = None, flag: str | None = None) -> Any:
    """A dataclass field with its help text and bounds (``min``/``max`` inclusive, ``choices``);
    ``flag``: the command-line name when it is not ``--<field-name>``."""
    meta = {"help": help, "min": min, "max": max, "choices": tuple(choices) if choices else None, "flag": flag}
    return field(default=default, metadata=meta)


def described(obj_or_cls: Any) -> list[Field]:
    """The fields declared with :func:`setting`, in order."""
    return [f for f in fields(obj_or_cls) if "help" in f.metadata]


def validate(obj: Any) -> None:
    """Raise ``ValueError`` naming the first field of ``obj`` outside its bounds or choices."""
    for f in described(obj):
        value, m = getattr(obj, f.name), f.metadata
        if value is None:  # an optional setting left unset
            continue
        where = f"{type(obj).__name__}.{f.name}"
        if m["choices"] is not None and value not in m["choices"]:
            raise ValueError(f"{where} must be one of {', '.join(m['choices'])}, got {value!r}")
        if isinstance(value, bool) or m["choices"] is not None:
            continue
        if not isinstance(value, int | float):
            raise ValueError(f"{where} must be a number, got {value!r}")
        if m["min"] is not None and value < m["min"]:
            raise ValueError(f"{where} must be >= {m['min']}, got {value}")
        if m["max"] is not None and value > m["max"]:
            raise ValueError(f"{where} must be <= {m['max']}, got {value}")


def default_of(f: Field) -> Any:
    return None if f.default is MISSING else f.default
