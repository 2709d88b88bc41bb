"""Options records: typed settings declared once, and what each edge derives from them.

A record's options are the fields of a frozen dataclass whose metadata (:class:`Option`) says how
the option is named on the command line, what it means and which values it takes. Everything else
is derived, never written again:

- the command line's options: :mod:`trackref3d.cli._options`;
- the job service's request models: :mod:`services.models`;
- the argv of the Ray job the service submits: :func:`to_argv`, which the command line parses back
  into an equal record;
- the JSON a job records: :func:`as_dict`, read back with :func:`from_dict`.

A record may hold another whole record (:func:`embed`): its options are offered as the outer
record's own, under their own names (a train job's options are its fields' :class:`TrainConfig`'s
and the job's) or under a prefix (a label job's fit settings are ``fit_steps``, ``--fit-steps``),
so the edges see one flat list of options.

An option declared with ``unbounded`` takes 0 for "no bound": the record stores None for it, the
command line's help and the API's schema say what 0 means, and :func:`to_argv` writes None as 0.

Records check their own values on creation (:func:`check`), so a Python caller, the command line and
the service refuse the same values with the same message.
"""

from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal, get_args, get_origin, get_type_hints

from trackref3d.errors import ConfigError

#: What an option's value is, beyond its Python type: it decides the service's validation (a URI
#: must be an absolute path or ``s3://``, inside the caller's grants; a name a folder name).
Kind = Literal["value", "uri", "spec", "name"]


@dataclass(frozen=True)
class Option:
    """How one field of an options record is offered.

    Attributes:
        help: one line for ``--help`` and the OpenAPI description (the default is shown beside it,
            taken from the field: the help does not restate it).
        kind: ``value`` (a number, a flag, a word), ``uri`` (storage location), ``spec`` (a backend
            spec ``NAME[:PATH][?K=V]``), ``name`` (a dataset or scene name).
        minimum, maximum: inclusive bounds of a number (None: unbounded).
        greater_than, less_than: exclusive bounds of a number (a learning rate ``> 0``).
        choices: the allowed words, or a callable giving them (read when a record is checked, so a
            registry's plugins are included).
        pattern: a regular expression the whole text must match (``max_failed_views``).
        pattern_help: what the pattern means, for the error message.
        flag: the command-line flag (default ``--`` + the field name with dashes).
        many: a list of words, comma-separated on the command line.
        unbounded: for an ``int | None`` bound: 0 lifts it (stored as None), and this says what that
            means ("every training view"); the help and the API's description add it.
    """

    help: str
    kind: Kind = "value"
    minimum: float | None = None
    maximum: float | None = None
    greater_than: float | None = None
    less_than: float | None = None
    choices: tuple[str, ...] | Callable[[], Sequence[str]] | None = None
    pattern: str | None = None
    pattern_help: str | None = None
    flag: str | None = None
    many: bool = False
    unbounded: str | None = None

    def allowed(self) -> tuple[str, ...] | None:
        if self.choices is None:
            return None
        return tuple(self.choices() if callable(self.choices) else self.choices)


def option(default: Any = dataclasses.MISSING, help: str = "", **info: Any) -> Any:
    """A dataclass field of an options record: its default and its :class:`Option`."""
    meta = {"option": Option(help, **info)}
    if default is dataclasses.MISSING:
        return dataclasses.field(metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def embed(record: type, prefix: str = "") -> Any:
    """A dataclass field holding a whole options record (default: that record's defaults), whose
    options the edges offer as the outer record's own, each name after ``prefix`` (``"fit_"``:
    ``steps`` is offered as ``fit_steps``, ``--fit-steps``)."""
    return dataclasses.field(default_factory=record, metadata={"embed": record, "prefix": prefix})


@dataclass(frozen=True)
class OptionField:
    """One option of a record as the edges need it."""

    name: str
    type: Any  # the field's annotation, resolved
    default: Any  # dataclasses.MISSING when required
    info: Option
    path: tuple[str, ...] = ()  # the embedding fields that hold it (``("training",)``); () for the record's own
    attr: str = ""  # its attribute in the record that declares it, where an embedding prefix renames it

    @property
    def flag(self) -> str:
        return self.info.flag or "--" + self.name.replace("_", "-")

    @property
    def required(self) -> bool:
        return self.default is dataclasses.MISSING

    @property
    def types(self) -> tuple[type, ...]:
        """The types a value may have, without ``None`` (``list[str]`` -> ``str`` with ``many``)."""
        args = [a for a in get_args(self.type) if a is not type(None)] or [self.type]
        return tuple(get_args(a)[0] if get_origin(a) in (list, tuple) else a for a in args)

    @property
    def base(self) -> type:
        """The value's type without ``None`` (``str | None`` -> ``str``; ``int | str`` -> ``str``;
        ``list[str] | None`` -> ``str`` with ``many``)."""
        return str if str in self.types else self.types[0]

    @property
    def optional(self) -> bool:
        return type(None) in get_args(self.type)


def option_fields(record: type) -> list[OptionField]:
    """The options of a record class in field order, an embedded record's in its place. TypeError for
    a field declared without :func:`option` and for two options of one name."""
    hints = get_type_hints(record)
    out: list[OptionField] = []
    for f in dataclasses.fields(record):
        inner = f.metadata.get("embed")
        if inner is not None:
            prefix = f.metadata.get("prefix", "")
            out += [
                dataclasses.replace(
                    s,
                    name=prefix + s.name,
                    path=(f.name, *s.path),
                    attr=s.attr or s.name,
                    info=dataclasses.replace(s.info, flag=_prefixed_flag(prefix, s.info.flag))
                    if prefix and s.info.flag
                    else s.info,
                )
                for s in option_fields(inner)
            ]
            continue
        info = f.metadata.get("option")
        if info is None:
            raise TypeError(f"{record.__name__}.{f.name} is not declared with option()")
        out.append(OptionField(f.name, hints[f.name], f.default, info))
    seen: set[str] = set()
    for s in out:
        if s.name in seen:
            raise TypeError(f"{record.__name__} has two options named {s.name!r}")
        seen.add(s.name)
    return out


def value_of(record: Any, s: OptionField) -> Any:
    """The value of option ``s`` in ``record`` (through the embedding fields)."""
    for name in s.path:
        record = getattr(record, name)
    return getattr(record, s.attr or s.name)


def check(record: Any) -> None:
    """Settle and check the record's own options (an embedded record checked itself): an
    ``unbounded`` option given 0 becomes None; ConfigError naming the flag of the first field whose
    value its :class:`Option` refuses."""
    for s in option_fields(type(record)):
        if s.path:
            continue
        value = getattr(record, s.name)
        if s.info.unbounded is not None and _is_number(value) and value == 0:
            object.__setattr__(record, s.name, None)
            value = None
        if value is None:
            if s.optional or s.required:
                continue
            raise ConfigError(s.flag, "must be given")
        values = list(value) if s.info.many else [value]
        for v in values:
            _check_value(s, v)
    for f in dataclasses.fields(record):
        inner = f.metadata.get("embed")
        if inner is not None and not isinstance(getattr(record, f.name), inner):
            raise ConfigError(type(record).__name__, f"{f.name} must be a {inner.__name__}, got {getattr(record, f.name)!r}")


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _has_type(s: OptionField, v: Any) -> bool:
    for t in s.types:
        if t is bool and isinstance(v, bool):
            return True
        if t is int and isinstance(v, int) and not isinstance(v, bool):
            return True
        if t is float and _is_number(v):
            return True
        if t is str and isinstance(v, str):
            return True
    return False


_TYPE_WORDS = {bool: "true or false", int: "a whole number", float: "a number", str: "a text"}


def _check_value(s: OptionField, v: Any) -> None:
    if not _has_type(s, v):
        words = " or ".join(_TYPE_WORDS.get(t, t.__name__) for t in s.types)
        raise ConfigError(s.flag, f"must be {words}, got {v!r}")
    if s.base in (int, float) and _is_number(v):
        info = s.info
        if not math.isfinite(v):
            raise ConfigError(s.flag, f"must be a finite number, got {v}")
        if info.minimum is not None and v < info.minimum:
            raise ConfigError(s.flag, f"must be at least {info.minimum:g}{_zero(s)}, got {v:g}")
        if info.maximum is not None and v > info.maximum:
            raise ConfigError(s.flag, f"must be at most {info.maximum:g}, got {v:g}")
        if info.greater_than is not None and not v > info.greater_than:
            raise ConfigError(s.flag, f"must be greater than {info.greater_than:g}, got {v:g}")
        if info.less_than is not None and not v < info.less_than:
            raise ConfigError(s.flag, f"must be less than {info.less_than:g}, got {v:g}")
    allowed = s.info.allowed()
    if allowed is not None and v not in allowed:
        raise ConfigError(s.flag, f"unknown {s.name.replace('_', ' ')} {v!r} (choose from {', '.join(allowed)})")
    if s.info.pattern is not None and not re.fullmatch(s.info.pattern, str(v)):
        raise ConfigError(s.flag, f"expected {s.info.pattern_help or s.info.pattern}, got {v!r}")


def _zero(s: OptionField) -> str:
    return f" (or 0: {s.info.unbounded})" if s.info.unbounded is not None else ""


def as_dict(record: Any) -> dict[str, Any]:
    """The record as JSON-ready values (lists for ``many`` options), flat, in field order."""
    out = {}
    for s in option_fields(type(record)):
        v = value_of(record, s)
        out[s.name] = list(v) if s.info.many and v is not None else v
    return out


def from_dict(record: type, values: Mapping[str, Any]) -> Any:
    """A record from flat values by option name (:func:`as_dict`'s output, a request's options, the
    command line's); options not given take their defaults, unknown names are a ConfigError."""
    known = {s.name for s in option_fields(record)}
    unknown = sorted(set(values) - known)
    if unknown:
        raise ConfigError(record.__name__, f"unknown option(s) {', '.join(unknown)}")
    return _build(record, values)


def _build(record: type, values: Mapping[str, Any], prefix: str = "") -> Any:
    kwargs: dict[str, Any] = {}
    for f in dataclasses.fields(record):
        inner = f.metadata.get("embed")
        if inner is not None:
            kwargs[f.name] = _build(inner, values, prefix + f.metadata.get("prefix", ""))
        elif prefix + f.name in values:
            v = values[prefix + f.name]
            kwargs[f.name] = tuple(v) if f.metadata["option"].many and v is not None else v
    try:
        return record(**kwargs)
    except ConfigError as exc:  # an embedded record names its own flags: name them as the edges offer them
        if prefix and exc.where in {s.flag for s in option_fields(record) if not s.path}:
            raise ConfigError(_prefixed_flag(prefix, exc.where), exc.problem) from None
        raise


def _prefixed_flag(prefix: str, flag: str) -> str:
    return "--" + prefix.replace("_", "-") + flag[2:]


def to_argv(record: Any) -> list[str]:
    """The command-line arguments that give ``record``: every option that is set (``None`` options are
    left out, or written as 0 where 0 lifts their bound and None is not their default), flags only
    when they differ from their default. ``main([command, *to_argv(r)])`` runs the job with an equal
    record."""
    argv: list[str] = []
    for s in option_fields(type(record)):
        v = value_of(record, s)
        if v is None:
            if s.info.unbounded is not None and s.default is not None:
                argv += [s.flag, "0"]
            continue
        if s.base is bool:
            if v != s.default:
                argv.append(s.flag if v else "--no-" + s.flag[2:])
            continue
        if s.info.many:
            argv += [s.flag, ",".join(str(x) for x in v)]
            continue
        argv += [s.flag, _text(v)]
    return argv


def _text(v: Any) -> str:
    if isinstance(v, float):
        return repr(v)  # "1.0", "0.0001": parses back as the same float
    return str(v)
