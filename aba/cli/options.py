"""Command-line options built from typed settings (:mod:`aba_runtime.settings`): one option per
field, named ``--<field-name>`` (or the field's ``flag``), its help text, bounds and default from
the field, so no default or bound is written twice."""

from __future__ import annotations

import functools
import inspect
import typing
from collections.abc import Callable, Sequence
from typing import Any, TypeVar

import typer

from aba_runtime.settings import default_of, described

F = TypeVar("F", bound=Callable[..., Any])


def _option(f: Any, hint: Any) -> Any:
    m = f.metadata
    name = m["flag"] or "--" + f.name.replace("_", "-")
    if hint is bool:
        decls = [name] if m["flag"] else [f"{name}/--no-{f.name.replace('_', '-')}"]
        return typer.Option(default_of(f), *decls, help=m["help"])
    kw = {k: m[k] for k in ("min", "max") if m[k] is not None}
    return typer.Option(default_of(f), name, help=m["help"], **kw)


def with_settings(cls: type, param: str = "config", only: Sequence[str] | None = None) -> Callable[[F], F]:
    """Decorate a typer command whose parameter ``param`` is a ``cls`` instance: the command gets
    one option per described field of ``cls`` (``only``: these fields) and receives the built,
    validated instance; a value outside its bounds is a usage error naming the option."""
    hints = typing.get_type_hints(cls)
    chosen = [f for f in described(cls) if only is None or f.name in only]

    def deco(fn: F) -> F:
        sig = inspect.signature(fn, eval_str=True)
        params = [p for p in sig.parameters.values() if p.name != param]
        extra = [inspect.Parameter(f.name, inspect.Parameter.KEYWORD_ONLY, default=_option(f, hints[f.name]),
                                   annotation=hints[f.name]) for f in chosen]

        @functools.wraps(fn)
        def wrapper(**kwargs: Any) -> Any:
            values = {f.name: kwargs.pop(f.name) for f in chosen}
            try:
                built = cls(**values)
            except ValueError as exc:
                raise typer.BadParameter(str(exc)) from None
            return fn(**kwargs, **{param: built})

        annotations = {p.name: p.annotation for p in params + extra}
        annotations["return"] = sig.return_annotation
        wrapper.__annotations__ = annotations
        wrapper.__signature__ = sig.replace(parameters=[*params, *extra])  # type: ignore[attr-defined]
        del wrapper.__wrapped__  # typer must read the new signature, not the wrapped function's
        return typing.cast(F, wrapper)

    return deco
