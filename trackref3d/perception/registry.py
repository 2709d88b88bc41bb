"""Backends chosen by spec strings.

Syntax: ``NAME[:PATH][?KEY=VALUE&KEY=VALUE...]``

- ``NAME`` picks the backend (``florence2``, ``sam2``, ``vlm``, ``minilm``, ``bert``, ``precomputed``, and
  whatever :func:`register` added, plugins included (:mod:`trackref3d.plugins`): ``simulated``, SynthRef's).
- ``PATH`` is a local model directory (or Hugging Face cache folder), or for ``precomputed``
  the detections file or folder, for ``simulated`` the SynthRef scene (local, ``file://`` or ``s3://``). Everything after the first
  ``:`` up to ``?`` is the path, so ``s3://bucket/x`` works.
- Options are backend keyword arguments, ``%``-escaped as in URLs (``prompt=a%20photo``); values
  are parsed as int, float or ``true``/``false`` when they look like one.

Examples: ``florence2:/models/Florence-2-large?task=<OD>&num_beams=3``,
``sam2:/models/sam2.1-hiera-large``, ``minilm``, ``bert:/models/bert-base-uncased``,
``precomputed:s3://bucket/scene/detections.json``, ``simulated:/data/synthref/s0?profile=paper-like&seed=3``
(a SynthRef scene's ground truth through a noise model).

``device``/``dtype``/``batch_size`` may be given in the spec or as keyword arguments of the
``load_*`` functions (keyword arguments win).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any
from urllib.parse import unquote

from trackref3d.errors import ConfigError
from trackref3d.plugins import failed_note, load_plugins

KINDS = ("detector", "segmenter", "captioner", "text_encoder")


@dataclass(frozen=True)
class Spec:
    """A parsed spec string."""

    text: str
    name: str
    path: str | None = None
    options: dict[str, Any] = field(default_factory=dict)


def _value(raw: str) -> Any:
    v = unquote(raw)
    low = v.lower()
    if low in ("true", "yes", "on"):
        return True
    if low in ("false", "no", "off"):
        return False
    for cast in (int, float):
        try:
            return cast(v)
        except ValueError:
            pass
    return v


def parse_spec(text: str) -> Spec:
    """Parse ``NAME[:PATH][?K=V&...]``; ConfigError naming the spec if malformed."""
    if not isinstance(text, str) or not text.strip():
        raise ConfigError("spec", "empty backend spec (expected NAME[:PATH][?KEY=VALUE&...])")
    text = text.strip()
    body, _, query = text.partition("?")
    name, sep, path = body.partition(":")
    name = name.strip().lower()
    if not name or not name.replace("_", "").replace("-", "").isalnum():
        raise ConfigError(text, f"bad backend name {name!r} (expected NAME[:PATH][?KEY=VALUE&...])")
    options: dict[str, Any] = {}
    if query:
        for part in query.split("&"):
            if not part:
                continue
            key, eq, raw = part.partition("=")
            key = unquote(key).strip()
            if not eq or not key:
                raise ConfigError(text, f"option {part!r} is not KEY=VALUE")
            if key in options:
                raise ConfigError(text, f"option {key!r} given twice")
            options[key] = _value(raw)
    return Spec(text=text, name=name, path=unquote(path) if sep and path else None, options=options)


Factory = Callable[..., Any]
_REGISTRY: dict[str, dict[str, Factory]] = {kind: {} for kind in KINDS}


def spec_for_scene(spec: str | Spec, scene_uri: str) -> Spec:
    """``spec`` parsed, with a bare ``simulated`` (no path) pointed at the scene being processed: the
    simulated backends read that scene's ground truth (``trackref3d label``, ``detect``, ``synth sheet``)."""
    s = spec if isinstance(spec, Spec) else parse_spec(spec)
    if s.name == "simulated" and s.path is None:
        _, sep, query = s.text.partition("?")
        s = replace(s, path=scene_uri, text=f"simulated:{scene_uri}{sep}{query}")
    return s


def register(kind: str, name: str, factory: Factory, *, replace: bool = False) -> None:
    """Make ``name`` available for ``kind``: ``factory(path, where=spec_text, **options)`` builds the backend."""
    if kind not in _REGISTRY:
        raise ValueError(f"unknown kind {kind!r}; kinds are {', '.join(KINDS)}")
    if name in _REGISTRY[kind] and not replace:
        raise ValueError(f"a {kind} named {name!r} is already registered")
    _REGISTRY[kind][name] = factory


def known(kind: str) -> list[str]:
    """The names registered for ``kind``, plugins' included, sorted."""
    load_plugins()
    return sorted(_REGISTRY[kind])


def _load(kind: str, spec: str | Spec, overrides: dict[str, Any]) -> Any:
    s = spec if isinstance(spec, Spec) else parse_spec(spec)
    factory = _REGISTRY[kind].get(s.name)
    if factory is None:
        load_plugins()
        factory = _REGISTRY[kind].get(s.name)
    if factory is None:
        known_names = ", ".join(known(kind))
        raise ConfigError(s.text, f"unknown {kind.replace('_', ' ')} {s.name!r}; known: {known_names}{failed_note()}")
    options = {**s.options, **{k: v for k, v in overrides.items() if v is not None}}
    try:
        return factory(s.path, where=s.text, **options)
    except TypeError as exc:
        # An option the backend does not take: name it instead of a Python traceback.
        if "unexpected keyword argument" in str(exc):
            raise ConfigError(s.text, f"unsupported option: {exc}") from exc
        raise


def load_detector(spec: str | Spec, **overrides: Any):
    """A :class:`~trackref3d.perception.base.Detector` from a spec string."""
    return _load("detector", spec, overrides)


def load_segmenter(spec: str | Spec, **overrides: Any):
    """A :class:`~trackref3d.perception.base.Segmenter` from a spec string."""
    return _load("segmenter", spec, overrides)


def load_captioner(spec: str | Spec, **overrides: Any):
    """A :class:`~trackref3d.perception.base.Captioner` from a spec string."""
    return _load("captioner", spec, overrides)


def load_text_encoder(spec: str | Spec = "minilm", **overrides: Any):
    """A :class:`~trackref3d.perception.base.TextEncoder` from a spec string (default: the packaged MiniLM)."""
    return _load("text_encoder", spec, overrides)


# Built-in backends. Their modules (torch, transformers) are imported only when one is built.


def _florence2_detector(path, **kw):
    from trackref3d.perception.florence2 import Florence2Detector

    return Florence2Detector(path, **kw)


def _florence2_captioner(path, **kw):
    from trackref3d.perception.florence2 import Florence2Captioner

    return Florence2Captioner(path, **kw)


def _sam2(path, **kw):
    from trackref3d.perception.sam2 import Sam2Segmenter

    return Sam2Segmenter(path, **kw)


def _vlm(path, **kw):
    from trackref3d.perception.vlm import VlmCaptioner

    return VlmCaptioner(path, **kw)


def _minilm(path, **kw):
    from trackref3d.perception.text import HFTextEncoder, packaged_minilm_dir

    return HFTextEncoder(path or packaged_minilm_dir(), name="minilm", **kw)


def _bert(path, **kw):
    from trackref3d.perception.text import HFTextEncoder

    return HFTextEncoder(path, name="bert", **kw)


def _precomputed(path, **kw):
    from trackref3d.perception.precomputed import PrecomputedDetections

    return PrecomputedDetections(path, **kw)


register("detector", "florence2", _florence2_detector)
register("detector", "precomputed", _precomputed)
register("segmenter", "sam2", _sam2)
register("captioner", "florence2", _florence2_captioner)
register("captioner", "vlm", _vlm)
register("text_encoder", "minilm", _minilm)
register("text_encoder", "bert", _bert)
