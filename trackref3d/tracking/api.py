"""One entry point for the label driver, :func:`track_scene`, and the trackers it chooses from.

Built in: ``gaussian``, ``flow`` and ``none``. Plugins (:mod:`trackref3d.plugins`) add others with
:func:`register_tracker`, e.g. SynthRef's ``oracle`` (ground-truth tracks).

Naming the trackers imports none of them: the built-in ones are imported by their functions here,
and a registered one may be a ``"module:attr"`` reference, imported the first time it is used. So
listing or checking tracker names (the job options, the service's request models) stays free of
torch and OpenCV.
"""

from __future__ import annotations

import importlib
import inspect
from collections.abc import Callable, Mapping, Sequence

from trackref3d.errors import ConfigError
from trackref3d.perception.records import ViewDetections
from trackref3d.plugins import failed_note, load_plugins
from trackref3d.tracking.records import TrackSet

#: ``tracker(scene, detections, **options) -> TrackSet``; ``detections`` maps view ids of the scene
#: to their detections (views without detections may be missing).
Tracker = Callable[..., TrackSet]
#: A tracker, or a reference ``"package.module:attribute"`` to one, imported when it is first used.
TrackerRef = Tracker | str
_GAUSSIAN_SCENE_OPTIONS = ("min_weight", "min_visible", "support_size", "support_method", "supports", "progress")


def _options(name: str, cls, options: dict, extra: Sequence[str] = ()) -> tuple[dict, dict]:
    """Split ``options`` into the tracker's constructor arguments and the rest; ConfigError for unknown ones."""
    own = [p for p in inspect.signature(cls.__init__).parameters if p != "self"]
    return _split(name, own, set(own) | set(extra), options)


def _split(name: str, own: Sequence[str], allowed: set[str], options: dict) -> tuple[dict, dict]:
    unknown = sorted(k for k in options if k not in allowed)
    if unknown:
        raise ConfigError(
            f"tracker={name}", f"unknown option(s) {', '.join(unknown)}; it takes {', '.join(sorted(allowed)) or 'none'}"
        )
    return {k: v for k, v in options.items() if k in own}, {k: v for k, v in options.items() if k not in own}


def _build(name: str, cls, params: dict):
    try:
        return cls(**params)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"tracker={name}", str(exc)) from exc


def _gaussian(scene, detections: dict[str, ViewDetections], **options) -> TrackSet:
    from trackref3d.tracking.gaussian import GaussianIdTracker  # torch: imported when the tracker runs

    params, rest = _options("gaussian", GaussianIdTracker, options, _GAUSSIAN_SCENE_OPTIONS)
    impl = _build("gaussian", GaussianIdTracker, params)
    check_tracker("gaussian", scene)
    return impl.track_scene(scene, detections, **rest)


def _flow(scene, detections: dict[str, ViewDetections], **options) -> TrackSet:
    from trackref3d.tracking.flow import FlowTracker  # OpenCV: imported when the tracker runs

    params, _ = _options("flow", FlowTracker, options)
    return _build("flow", FlowTracker, params).track([v.view_id for v in scene.views], detections, scene)


def _none(scene, detections: dict[str, ViewDetections]) -> TrackSet:
    return TrackSet.singletons([v.view_id for v in scene.views], detections)


_BUILT_IN: dict[str, Tracker] = {"gaussian": _gaussian, "flow": _flow, "none": _none}
_ADDED: dict[str, TrackerRef] = {}


def register_tracker(name: str, tracker: TrackerRef, *, replace: bool = False) -> None:
    """Make ``name`` a choice of :func:`track_scene`: ``tracker(scene, detections, **options)``.

    ``tracker`` is the function, or a reference ``"package.module:attribute"`` to it that is
    imported only when the tracker is first used (so a plugin registers without importing its
    tracker's dependencies). The options it takes are its keyword parameters after the first two;
    unknown ones are a ConfigError naming them (unless it takes ``**options``). ValueError for a
    built-in name, a name already registered without ``replace``, or a reference that is not
    ``module:attribute``.
    """
    if name in _BUILT_IN:
        raise ValueError(f"{name!r} is a built-in tracker")
    if name in _ADDED and not replace:
        raise ValueError(f"a tracker named {name!r} is already registered")
    if isinstance(tracker, str):
        module, sep, attr = tracker.partition(":")
        if not (sep and module and attr):
            raise ValueError(f"tracker {name!r}: reference {tracker!r} is not 'package.module:attribute'")
    elif not callable(tracker):
        raise ValueError(f"tracker {name!r}: {tracker!r} is neither callable nor a 'module:attribute' reference")
    _ADDED[name] = tracker


def _resolve(name: str) -> Tracker:
    """The tracker registered as ``name``, its reference imported (once) if it is one; ConfigError
    naming the tracker and the reference when that import fails."""
    tracker = _BUILT_IN.get(name) or _ADDED[name]
    if not isinstance(tracker, str):
        return tracker
    module, _, attr = tracker.partition(":")
    try:
        found = getattr(importlib.import_module(module), attr)
    except (ImportError, AttributeError) as exc:
        raise ConfigError(f"tracker={name}", f"cannot load {tracker}: {type(exc).__name__}: {exc}") from exc
    if not callable(found):
        raise ConfigError(f"tracker={name}", f"{tracker} is not callable")
    if _ADDED.get(name) == tracker:  # not replaced meanwhile
        _ADDED[name] = found
    return found


def trackers() -> list[str]:
    """The tracker names: ``gaussian``, ``flow``, ``none``, then those of plugins and
    :func:`register_tracker`, sorted."""
    load_plugins()
    return [*_BUILT_IN, *sorted(_ADDED)]


def check_tracker(name: str, scene=None) -> None:
    """ConfigError for an unknown tracker, a registered reference that does not import, or for
    ``gaussian`` on a ``scene`` without Gaussians."""
    if name not in _BUILT_IN and name not in _ADDED:
        load_plugins()
        if name not in _ADDED:
            raise ConfigError("tracker", f"unknown tracker {name!r} (choose from {', '.join(trackers())}){failed_note()}")
    if name in _ADDED:
        _resolve(name)
    if name == "gaussian" and scene is not None and scene.gaussians is None:
        raise ConfigError(
            scene.uri, "the gaussian tracker needs the scene's 3DGS model, and this scene has none (use the flow tracker)"
        )


def _check_options(name: str, tracker: Tracker, options: dict) -> None:
    params = list(inspect.signature(tracker).parameters.values())[2:]
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params):
        return  # the tracker checks its own options
    allowed = {p.name for p in params if p.kind in (p.KEYWORD_ONLY, p.POSITIONAL_OR_KEYWORD)}
    _split(name, [], allowed, options)


def track_scene(
    scene,
    detections: Mapping[str, ViewDetections] | Sequence[ViewDetections],
    *,
    tracker: str = "gaussian",
    **options,
) -> TrackSet:
    """Associate the detections of ``scene`` (a :class:`~trackref3d.scene.Scene`) into tracks.

    Args:
        scene: the capture; its views give the capture order.
        detections: per view (a mapping by view id, or a sequence), with masks; views may be missing
            (no detections).
        tracker: ``"gaussian"`` (:class:`GaussianIdTracker`, needs the scene's Gaussians),
            ``"flow"`` (:class:`FlowTracker`, needs the images), ``"none"`` (every detection its own
            track: the no-tracking ablation), or one of :func:`trackers` added by a plugin (SynthRef's
            ``"oracle"``: the ground truth's tracks).
        **options: the chosen tracker's parameters; ``"gaussian"`` also takes ``min_weight``,
            ``min_visible``, ``support_size``, ``support_method`` (:mod:`~trackref3d.tracking.supports`),
            ``supports`` (a source of each view's supports computed elsewhere,
            :meth:`GaussianIdTracker.track_scene`) and ``progress``.

    Raises:
        ConfigError: unknown tracker or option, a bad parameter value, or ``"gaussian"`` on a scene
            without Gaussians.
    """
    dets = dict(detections) if isinstance(detections, Mapping) else {d.view_id: d for d in detections}
    check_tracker(tracker)
    known = {v.view_id for v in scene.views}
    unknown = sorted(v for v in dets if v not in known)
    if unknown:
        raise ConfigError(f"scene {scene.scene_id!r}", f"detections of views the scene lacks: {unknown[:5]}")
    impl = _resolve(tracker)
    _check_options(tracker, impl, options)
    return impl(scene, dets, **options)
