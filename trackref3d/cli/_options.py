"""Command-line options derived from an options record (:mod:`trackref3d.options`: the jobs' records
of :mod:`trackref3d.pipeline.options`, :class:`~trackref3d.field.config.TrainConfig`).

:func:`options_command` builds a typer command whose options are the record's fields: the flag,
help, default and bounds come from the field's :class:`~trackref3d.options.Option`, so
``label-bulk --help`` and the service's request model cannot disagree.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable, Sequence
from typing import Annotated, Any, Optional

import typer

from trackref3d.cli._ui import comma_list, optional_spec
from trackref3d.options import OptionField, option_fields


def keyword(name: str, annotation: Any, default: Any = inspect.Parameter.empty) -> inspect.Parameter:
    """A keyword-only parameter of a command built by :func:`options_command` (``annotation`` carries
    its ``typer.Option``)."""
    return inspect.Parameter(name, inspect.Parameter.KEYWORD_ONLY, annotation=annotation, default=default)


def typer_parameter(f: OptionField) -> inspect.Parameter:
    """The keyword parameter typer reads as the command-line option of ``f``."""
    info = f.info
    if f.base is bool:
        flags = [f"{f.flag}/--no-{f.flag[2:]}"] if f.default is True else [f.flag]
        annotation: Any = Annotated[bool, typer.Option(*flags, help=info.help)]
        return inspect.Parameter(f.name, inspect.Parameter.KEYWORD_ONLY, default=bool(f.default), annotation=annotation)
    base = str if info.many else f.base
    numeric = base in (int, float)
    help_text = info.help
    allowed = info.choices if isinstance(info.choices, tuple) else None
    if allowed and not any(c in help_text for c in allowed):
        help_text += f" One of: {', '.join(allowed)}."
    low = info.minimum if numeric else None
    if numeric and info.greater_than is not None:  # typer's bounds are inclusive: the help says it
        help_text += f" Above {info.greater_than:g}."
    if numeric and info.less_than is not None:
        help_text += f" Below {info.less_than:g}."
    if info.unbounded is not None:
        help_text += f" 0: {info.unbounded}."
        low = 0 if low is not None and low <= 1 else None  # 0, then the bound (the record checks a gap)
    opt = typer.Option(f.flag, help=help_text, min=low, max=info.maximum if numeric else None)
    if f.required:
        return inspect.Parameter(f.name, inspect.Parameter.KEYWORD_ONLY, annotation=Annotated[base, opt])
    default = f.default
    if info.many and default is not None:
        default = ",".join(default)
    return inspect.Parameter(f.name, inspect.Parameter.KEYWORD_ONLY, default=default, annotation=Annotated[Optional[base], opt])


def option_values(fields: Sequence[OptionField], given: dict[str, Any]) -> dict[str, Any]:
    """The record's keyword arguments from the parsed options: comma lists split, ``none`` specs as None."""
    out = {}
    for f in fields:
        v = given[f.name]
        if f.info.many and isinstance(v, str):
            v = tuple(comma_list(v)) or None
        elif f.info.kind == "spec" and f.optional:
            v = optional_spec(v)
        out[f.name] = v
    return out


def options_command(
    record: type,
    run: Callable[..., Any],
    *,
    name: str,
    doc: str,
    extra: Sequence[inspect.Parameter] = (),
    only: Sequence[str] | None = None,
) -> Callable[..., Any]:
    """A typer command: the ``extra`` parameters, then one option per field of ``record`` (or those
    named in ``only``, in the record's order). Calls ``run(values, **extra_values)`` with ``values``
    the record's options by name (flat, an embedded record's too: :func:`~trackref3d.options.from_dict`
    makes the record of them)."""
    fields = [f for f in option_fields(record) if only is None or f.name in only]
    params = [*extra, *(typer_parameter(f) for f in fields)]
    names = {f.name for f in fields}
    clash = sorted(names & {p.name for p in extra})
    if clash:
        raise TypeError(f"{name}: parameter(s) {', '.join(clash)} are both extra and options of {record.__name__}")

    def command(**kwargs: Any) -> Any:
        given = {k: kwargs.pop(k) for k in list(kwargs) if k in names}
        return run(option_values(fields, given), **kwargs)

    command.__signature__ = inspect.Signature(params)  # type: ignore[attr-defined]
    command.__annotations__ = {p.name: p.annotation for p in params}
    command.__name__ = command.__qualname__ = name.replace("-", "_")
    command.__doc__ = doc
    return command
