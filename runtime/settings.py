"""Typed, validated settings: a dataclass field declares its default, its help text and its
bounds once (:func:`setting`); :func:`validate` checks an instance against them on construction
(call it from ``__post_init__``) with a message naming the class, the field and the bound; the
``aba`` CLI builds its options from the same fields (``aba.cli.options``), a service's
``argparse`` flags come from :func:`add_arguments`."""

from __future__ import annotations

import argparse
import typing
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


def add_arguments(parser: argparse.ArgumentParser, cls: type, only: Sequence[str] | None = None) -> None:
    """One ``argparse`` flag per described field of ``cls`` (``only``: these), with the field's
    help, default and choices; :func:`from_arguments` builds the validated instance."""
    hints = typing.get_type_hints(cls)
    for f in described(cls):
        if only is not None and f.name not in only:
            continue
        m = f.metadata
        flag = m["flag"] or "--" + f.name.replace("_", "-")
        kind = hints[f.name]
        base = next((t for t in typing.get_args(kind) if t is not type(None)), kind)
        if base is bool:
            parser.add_argument(flag, dest=f.name, action=argparse.BooleanOptionalAction, default=default_of(f),
                                help=m["help"])
        else:
            bounds = "".join(s for s in (f" ≥ {m['min']}" if m["min"] is not None else "",
                                         f" ≤ {m['max']}" if m["max"] is not None else ""))
            parser.add_argument(flag, dest=f.name, type=base, default=default_of(f), choices=m["choices"],
                                help=f"{m['help']}{bounds} (default %(default)s)")


def from_arguments(cls: type, args: argparse.Namespace, **extra: Any) -> Any:
    """The ``cls`` instance from parsed flags (see :func:`add_arguments`) and ``extra`` fields;
    a value outside its bounds is a ``ValueError`` naming the field."""
    values = {f.name: getattr(args, f.name) for f in described(cls) if hasattr(args, f.name)}
    return cls(**values, **extra)
