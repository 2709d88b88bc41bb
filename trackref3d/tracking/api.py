"""One entry point for the label driver: :func:`track_scene`."""

from __future__ import annotations

import inspect
from collections.abc import Mapping, Sequence

from trackref3d.errors import ConfigError
from trackref3d.perception.records import ViewDetections
from trackref3d.tracking.flow import FlowTracker
from trackref3d.tracking.gaussian import GaussianIdTracker
from trackref3d.tracking.metrics import oracle_tracks, synthref_ground_truth
from trackref3d.tracking.records import TrackSet

TRACKERS = ("gaussian", "flow", "none", "oracle")
_SCENE_OPTIONS = {"gaussian": ("min_weight", "min_visible", "progress"), "oracle": ("ground_truth", "false_positives")}


def _options(name: str, cls, options: dict) -> tuple[dict, dict]:
    """Split ``options`` into the tracker's constructor arguments and the rest; ConfigError for unknown ones."""
    own = [p for p in inspect.signature(cls.__init__).parameters if p != "self"] if cls is not None else []
    allowed = set(own) | set(_SCENE_OPTIONS.get(name, ()))
    unknown = sorted(k for k in options if k not in allowed)
    if unknown:
        raise ConfigError(
            f"tracker={name}", f"unknown option(s) {', '.join(unknown)}; it takes {', '.join(sorted(allowed)) or 'none'}"
        )
    return {k: v for k, v in options.items() if k in own}, {k: v for k, v in options.items() if k not in own}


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
            track: the no-tracking ablation) or ``"oracle"`` (ground truth: a SynthRef scene, or
            ``ground_truth=`` per view object ids; see :func:`~trackref3d.tracking.metrics.oracle_tracks`).
        **options: the chosen tracker's parameters; ``"gaussian"`` also takes ``min_weight``,
            ``min_visible`` (:mod:`~trackref3d.tracking.supports`) and ``progress``.

    Raises:
        ConfigError: unknown tracker or option, a bad parameter value, or ``"gaussian"`` on a scene
            without Gaussians.
    """
    dets = dict(detections) if isinstance(detections, Mapping) else {d.view_id: d for d in detections}
    view_ids = [v.view_id for v in scene.views]
    where = f"tracker={tracker}"
    if tracker not in TRACKERS:
        raise ConfigError(where, f"unknown tracker; choose one of {', '.join(TRACKERS)}")
    known = set(view_ids)
    unknown = sorted(v for v in dets if v not in known)
    if unknown:
        raise ConfigError(f"scene {scene.scene_id!r}", f"detections of views the scene lacks: {unknown[:5]}")
    if tracker == "none":
        _options(tracker, None, options)
        return TrackSet.singletons(view_ids, dets)
    if tracker == "oracle":
        _options(tracker, None, options)
        gt = options.get("ground_truth")
        if gt is None:
            from trackref3d.synth import is_synthref, load_synthref

            if not is_synthref(scene.uri):
                raise ConfigError(where, f"scene {scene.scene_id!r} ({scene.uri}) is not SynthRef: pass ground_truth=")
            gt = synthref_ground_truth(load_synthref(scene.uri, load_gaussians=False), dets)
        return oracle_tracks(view_ids, dets, gt, false_positives=options.get("false_positives", "singletons"))
    cls = GaussianIdTracker if tracker == "gaussian" else FlowTracker
    params, rest = _options(tracker, cls, options)
    try:
        impl = cls(**params)
    except (TypeError, ValueError) as exc:
        raise ConfigError(where, str(exc)) from exc
    if tracker == "gaussian":
        if scene.gaussians is None:
            raise ConfigError(
                where,
                f"scene {scene.scene_id!r} ({scene.uri}) has no Gaussians to associate masks through; use --tracker flow",
            )
        return impl.track_scene(scene, dets, **rest)
    return impl.track(view_ids, dets, scene)
