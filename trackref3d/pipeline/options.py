"""Job options: one typed record per job kind, and what each edge derives from it.

A job's options are declared once, as the fields of a frozen dataclass whose metadata
(:class:`Option`) says how the option is named on the command line, what it means and which values
it takes. Everything else is derived, never written again:

- the command line's options (``trackref3d label-bulk``, ``train-bulk``, ``label``):
  :mod:`trackref3d.cli._options`;
- the job service's request models (``LabelOptions``, ``TrainOptions``): :mod:`services.models`;
- the argv of the Ray job the service submits: :func:`to_argv`, which the command line parses back
  into an equal record;
- the summary a job writes: :func:`as_dict` (``options`` in ``_jobs/<job id>.json``).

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
    """How one field of a job's options record is offered.

    Attributes:
        help: one line for ``--help`` and the OpenAPI description.
        kind: ``value`` (a number, a flag, a word), ``uri`` (storage location), ``spec`` (a backend
            spec ``NAME[:PATH][?K=V]``), ``name`` (a dataset or scene name).
        minimum, maximum: bounds of a number (inclusive; None: unbounded).
        choices: the allowed words, or a callable giving them (read when a record is checked, so a
            registry's plugins are included).
        pattern: a regular expression the whole text must match (``max_failed_views``).
        pattern_help: what the pattern means, for the error message.
        flag: the command-line flag (default ``--`` + the field name with dashes).
        many: a list of words, comma-separated on the command line.
    """

    help: str
    kind: Kind = "value"
    minimum: float | None = None
    maximum: float | None = None
    choices: tuple[str, ...] | Callable[[], Sequence[str]] | None = None
    pattern: str | None = None
    pattern_help: str | None = None
    flag: str | None = None
    many: bool = False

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


@dataclass(frozen=True)
class OptionField:
    """One option of a record as the edges need it."""

    name: str
    type: Any  # the field's annotation, resolved
    default: Any  # dataclasses.MISSING when required
    info: Option

    @property
    def flag(self) -> str:
        return self.info.flag or "--" + self.name.replace("_", "-")

    @property
    def required(self) -> bool:
        return self.default is dataclasses.MISSING

    @property
    def base(self) -> type:
        """The value's type without ``None`` (``str | None`` -> ``str``; ``int | str`` -> ``str``;
        ``list[str] | None`` -> ``str`` with ``many``)."""
        args = [a for a in get_args(self.type) if a is not type(None)] or [self.type]
        args = [get_args(a)[0] if get_origin(a) in (list, tuple) else a for a in args]
        if str in args:
            return str
        return args[0]

    @property
    def optional(self) -> bool:
        return type(None) in get_args(self.type)


def option_fields(record: type) -> list[OptionField]:
    """The options of a record class, in field order."""
    hints = get_type_hints(record)
    out = []
    for f in dataclasses.fields(record):
        info = f.metadata.get("option")
        if info is None:
            raise TypeError(f"{record.__name__}.{f.name} is not declared with option()")
        out.append(OptionField(f.name, hints[f.name], f.default, info))
    return out


def check(record: Any) -> None:
    """ConfigError naming the flag of the first field whose value its :class:`Option` refuses."""
    for s in option_fields(type(record)):
        value = getattr(record, s.name)
        if value is None:
            if s.optional or s.required:
                continue
            raise ConfigError(s.flag, "must be given")
        values = list(value) if s.info.many else [value]
        for v in values:
            _check_value(s, v)


def _check_value(s: OptionField, v: Any) -> None:
    if s.base in (int, float) and not isinstance(v, bool) and isinstance(v, (int, float)):
        if not math.isfinite(v):
            raise ConfigError(s.flag, f"must be a finite number, got {v}")
        if s.info.minimum is not None and v < s.info.minimum:
            raise ConfigError(s.flag, f"must be at least {s.info.minimum:g}, got {v:g}")
        if s.info.maximum is not None and v > s.info.maximum:
            raise ConfigError(s.flag, f"must be at most {s.info.maximum:g}, got {v:g}")
    allowed = s.info.allowed()
    if allowed is not None and v not in allowed:
        raise ConfigError(s.flag, f"unknown {s.name.replace('_', ' ')} {v!r} (choose from {', '.join(allowed)})")
    if s.info.pattern is not None and not re.fullmatch(s.info.pattern, str(v)):
        raise ConfigError(s.flag, f"expected {s.info.pattern_help or s.info.pattern}, got {v!r}")


def as_dict(record: Any) -> dict[str, Any]:
    """The record as JSON-ready values (lists for ``many`` options), in field order."""
    out = {}
    for s in option_fields(type(record)):
        v = getattr(record, s.name)
        out[s.name] = list(v) if s.info.many and v is not None else v
    return out


def from_dict(record: type, values: Mapping[str, Any]) -> Any:
    """A record from :func:`as_dict`'s output (unknown keys are a ConfigError)."""
    names = {s.name: s for s in option_fields(record)}
    unknown = sorted(set(values) - set(names))
    if unknown:
        raise ConfigError(record.__name__, f"unknown option(s) {', '.join(unknown)}")
    kwargs = {k: (tuple(v) if names[k].info.many and v is not None else v) for k, v in values.items()}
    return record(**kwargs)


def to_argv(record: Any) -> list[str]:
    """The command-line arguments that give ``record``: every option that is set (``None`` options are
    left out), flags only when they differ from their default. ``main([command, *to_argv(r)])`` runs
    the job with an equal record."""
    argv: list[str] = []
    for s in option_fields(type(record)):
        v = getattr(record, s.name)
        if v is None:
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
    if isinstance(v, float) and v.is_integer():
        return repr(v)  # "1.0": parses back as the same float
    return str(v)


# --------------------------------------------------------------------------- the records


def _trackers() -> tuple[str, ...]:
    from trackref3d.tracking import trackers

    return tuple(trackers())


#: ``cpu``, ``cuda`` or ``cuda:N``.
DEVICE_PATTERN = r"cpu|cuda(:[0-9]+)?"
#: A custom Ray resource's name (``perception``, ``accelerator_a10g``).
RESOURCE_PATTERN = r"[A-Za-z_][A-Za-z0-9_.-]{0,63}"
#: The resource name the cluster tests and ``deploy/`` give the nodes meant for perception actors.
PERCEPTION_RESOURCE = "perception"
#: ``max_failed_views``: a count (``3``) or a share of a scene's views (``10%``).
FAILED_VIEWS_PATTERN = r"[0-9]{1,6}%?"


def failed_view_limit(limit: int | str, n_views: int) -> int:
    """How many quarantined views a scene of ``n_views`` may have: ``limit`` as a count or ``"P%"``."""
    text = str(limit).strip()
    try:
        if text.endswith("%"):
            share = float(text[:-1])
            if not 0 <= share <= 100:
                raise ValueError
            return int(math.floor(n_views * share / 100.0))
        count = int(text)
        if count < 0:
            raise ValueError
        return count
    except ValueError:
        raise ConfigError("--max-failed-views", f"expected a count (3) or a share of the views (10%), got {limit!r}") from None


@dataclass(frozen=True)
class LabelJobConfig:
    """A label job's options (``trackref3d label-bulk``, ``label``, the service's label jobs).

    Attributes:
        out: dataset root (local path or ``s3://``); scenes publish at ``<out>/<dataset>/<scene id>``.
        detector, segmenter, captioner, text_encoder: backend specs (see :mod:`trackref3d.perception.registry`);
            a bare ``simulated`` means each SynthRef scene's own ground truth.
        tracker: ``gaussian``, ``flow``, ``none``, or a plugin's (``oracle``: SynthRef ground truth).
        support_size: the Gaussian tracker's working resolution, the long side in pixels (each view's
            camera scaled down to it and its masks area-resampled, :mod:`trackref3d.tracking.supports`);
            None: full resolution. Other trackers ignore it.
        batch_size: views per perception call (a chunk).
        device: for the backends (``cpu``, ``cuda``; None: CUDA where the actor has a GPU).
        workers: actors per perception pool, and perception workers: at most ``workers x pipeline_depth``
            chunks are in perception at once.
        pipeline_depth: chunks in flight per worker. 1: a chunk goes through the detector and the
            segmenter before the worker takes the next, so a worker keeps one model busy at a time
            (throughput scales with ``workers``, each worker's compute stays within one actor's
            CPUs/GPUs). 2: a worker's detector starts the next chunk while its segmenter works on
            the last (fills a GPU shared by the pools; on CPUs it runs two actors' compute at once).
        cpus_per_worker, gpus_per_worker: each actor's Ray resource request (GPUs may be fractional).
        max_failed_views: a scene with more quarantined views does not publish: a count (``3``) or a
            share of its views (``"10%"``).
        retries: extra attempts of a failing view before it is quarantined.
        actor_restarts: restarts of a perception actor whose process died (Ray retries its call).
        cache: read and write the per-view cache under ``<out>/<dataset>/_cache``.
        overwrite: re-label scenes already published (else they are skipped).
        max_active_scenes: scenes read and in perception at once (bounds the driver's memory).
        scene_cpus: CPUs of each scene's prepare and finish task.
        ready_timeout: seconds to wait for the pools' actors to be placed and load their models.
        perception_resource: a custom Ray resource each perception actor requests one unit of, so that
            actors are placed only on nodes started with it (``ray start --resources='{"perception": 4}'``
            offers room for four; :data:`PERCEPTION_RESOURCE` is the conventional name). None: CPUs and
            GPUs alone decide.
        shared_filesystem: the job's local paths are on a filesystem every node mounts at the same place.
            Without it a job on a multi-node cluster refuses local paths up front
            (:func:`~trackref3d.pipeline.cluster.check_reachable`).
        lexicon: ``wordnet`` (senses, lexical aliases and texts from WordNet 3.0:
            :mod:`trackref3d.language.lexicon`) or ``none`` (the dataset is what it was without one).
    """

    out: str = option(help="Dataset root: writes <out>/<dataset>/<scene id>/ (local or s3://).", kind="uri")
    detector: str = option(help="Detector spec, e.g. florence2:/models/Florence-2-large; 'simulated' on SynthRef.", kind="spec")
    dataset: str = option("default", "Dataset name (a folder under --out).", kind="name")
    segmenter: str | None = option(
        None, "Segmenter spec (e.g. sam2:/models/sam2.1-hiera-large); 'none': the detector's masks.", kind="spec"
    )
    captioner: str | None = option(
        None, "Captioner spec for descriptions; 'none' describes from the scene's geometry.", kind="spec"
    )
    tracker: str = option(
        "gaussian", "gaussian (needs the 3DGS model), flow, none, or oracle (SynthRef ground truth).", choices=_trackers
    )
    support_size: int | None = option(
        None,
        "Gaussian tracker: compute mask supports at this long side in pixels "
        "(views scale down, never up; default: full resolution).",
        minimum=16,
    )
    text_encoder: str = option("minilm", "Text encoder spec for synonym clustering.", kind="spec")
    batch_size: int = option(4, "Views per perception call.", minimum=1, maximum=256)
    device: str | None = option(
        None,
        "cpu, cuda or cuda:N (default: CUDA where a worker has a GPU).",
        pattern=DEVICE_PATTERN,
        pattern_help="cpu, cuda or cuda:N",
    )
    workers: int = option(1, "Actors in each perception pool (detector, segmenter, captioner).", minimum=1, maximum=256)
    pipeline_depth: int = option(1, "Chunks in flight per worker (2: a worker's stages overlap).", minimum=1, maximum=8)
    cpus_per_worker: float = option(1.0, "CPUs each perception actor requests.", minimum=0, maximum=256)
    gpus_per_worker: float = option(0.0, "GPUs each perception actor requests (fractions share a GPU).", minimum=0, maximum=16)
    max_failed_views: int | str = option(
        "10%",
        "A scene with more failed views does not publish: a count or a share (10%).",
        pattern=FAILED_VIEWS_PATTERN,
        pattern_help="a count (3) or a share of the views (10%)",
    )
    retries: int = option(2, "Extra attempts of a failing view before it is quarantined.", minimum=0, maximum=10)
    actor_restarts: int = option(3, "Restarts of a perception actor whose process died.", minimum=0, maximum=10)
    cache: bool = option(True, "Read and write the per-view cache (--no-cache: neither).")
    overwrite: bool = option(False, "Re-label scenes already published (default: skip them).")
    max_active_scenes: int = option(
        4, "Scenes read and in perception at once (bounds the driver's memory).", minimum=1, maximum=64
    )
    scene_cpus: float = option(1.0, "CPUs of each scene's prepare and finish task.", minimum=0, maximum=256)
    ready_timeout: float = option(
        900.0, "Seconds to wait for the perception actors to be placed and loaded.", minimum=1, maximum=86400
    )
    perception_resource: str | None = option(
        None,
        "Custom Ray resource each perception actor requests one unit of "
        "(e.g. perception: actors go only to nodes that offer it).",
        pattern=RESOURCE_PATTERN,
        pattern_help="a Ray resource name",
    )
    shared_filesystem: bool = option(
        False, "Local paths are on a filesystem every Ray node mounts (else a multi-node cluster refuses them)."
    )
    lexicon: str = option(
        "wordnet", "Lexical knowledge: wordnet (senses, synonyms, hypernyms, plurals) or none.", choices=("wordnet", "none")
    )

    def __post_init__(self) -> None:
        check(self)
        failed_view_limit(self.max_failed_views, 10)  # a share above 100 %

    def tracker_options(self) -> dict[str, Any]:
        """The keyword options of :func:`trackref3d.tracking.track_scene` this record sets (none at the defaults)."""
        if self.tracker == "gaussian" and self.support_size is not None:
            return {"support_size": self.support_size}
        return {}

    @property
    def pools(self) -> list[str]:
        return ["detect"] + (["segment"] if self.segmenter else []) + (["caption"] if self.captioner else [])

    def cluster_cpus(self) -> float:
        """Logical CPUs the job's actors and two scene tasks need at once (a local Ray gets at least this many)."""
        return self.workers * self.cpus_per_worker * len(self.pools) + 2 * self.scene_cpus


@dataclass(frozen=True)
class TrainJobConfig:
    """A train job's options (``trackref3d train-bulk``, the service's train jobs): one referring field
    per published scene of a dataset.

    Attributes:
        out: where fields go, ``<out>/<scene id>/field.pt`` (one dataset only; default
            ``<dataset>/_fields``).
        scenes: the scene ids to train (default: every published scene).
        objective, epochs, seed: of each field's :class:`~trackref3d.field.TrainConfig` (``epochs``
            None: its default).
        cpus_per_task, gpus_per_task: each training task's Ray resource request.
        device: ``cpu`` or ``cuda`` (default: CUDA if the task has one).
        retries: re-runs of a task whose worker died.
        overwrite: retrain scenes that already have a field for the configured epochs.
        shared_filesystem: as :attr:`LabelJobConfig.shared_filesystem`.
    """

    out: str | None = option(None, "Where fields go: <out>/<scene id>/field.pt (default <datasets>/_fields).", kind="uri")
    scenes: tuple[str, ...] | None = option(None, "Comma-separated scene ids (default: all published).", kind="name", many=True)
    objective: str = option("hts", "hts or descriptions-only.", choices=("hts", "descriptions-only"))
    epochs: int | None = option(None, "Passes over the (view, text) pairs (default: the trainer's).", minimum=1, maximum=1000)
    seed: int = option(0, "Seeds initialisation, data order and pixel sampling.", minimum=0, maximum=2**31 - 1)
    cpus_per_task: float = option(1.0, "CPUs each training task requests.", minimum=0, maximum=256)
    gpus_per_task: float = option(0.0, "GPUs each training task requests.", minimum=0, maximum=16)
    device: str | None = option(
        None,
        "cpu, cuda or cuda:N (default: CUDA if the task has one).",
        pattern=DEVICE_PATTERN,
        pattern_help="cpu, cuda or cuda:N",
    )
    retries: int = option(1, "Re-runs of a training task whose worker died.", minimum=0, maximum=10)
    overwrite: bool = option(False, "Retrain scenes that already have a field.")
    shared_filesystem: bool = option(
        False, "Local paths are on a filesystem every Ray node mounts (else a multi-node cluster refuses them)."
    )

    def __post_init__(self) -> None:
        if self.scenes is not None:
            object.__setattr__(self, "scenes", tuple(self.scenes))
        check(self)

    def train_config(self):
        """Each field's :class:`~trackref3d.field.TrainConfig` (the trainer's defaults for the rest)."""
        from trackref3d.field import TrainConfig

        given = {"objective": self.objective, "epochs": self.epochs, "seed": self.seed}
        return TrainConfig(**{k: v for k, v in given.items() if v is not None})
