"""Label one scene in one process: discovery per view, tracking, consensus and descriptions.

:func:`label_scene` is the pure, Ray-free driver behind ``trackref3d label``; the bulk job of
:mod:`trackref3d.pipeline.label_job` runs the same stages with perception in actor pools. Stages, each reported to ``progress(stage, done,
total)``:

1. ``detect``: the detector (and the segmenter, when given) on every view with an image, in
   batches of ``batch_size`` views, in capture order.
2. ``track``: :func:`trackref3d.tracking.track_scene` with the chosen tracker.
3. ``consensus``: :func:`trackref3d.consensus.run_consensus`: synonym clustering, voting,
   keyframes, aliases and descriptions (a ``CaptionerDescriber`` when a captioner is given,
   else the offline ``GeometryDescriber``).

Backends are spec strings (see :mod:`trackref3d.perception.registry`) or objects already
built; on a SynthRef scene ``simulated`` without a path means the scene being labelled.
:meth:`LabelResult.to_dataset` turns the result into a
:class:`~trackref3d.dataset.ConsensusDataset`, which :func:`~trackref3d.dataset.write_dataset` publishes.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

from trackref3d.consensus import CaptionerDescriber, ConsensusConfig, GeometryDescriber, run_consensus
from trackref3d.dataset import DEFAULT_DATASET, ConsensusDataset, build_dataset
from trackref3d.errors import ConfigError, TrackRef3DError
from trackref3d.language.lexicon import Lexicon, load_lexicon
from trackref3d.perception.base import segment_views
from trackref3d.perception.records import ViewDetections
from trackref3d.perception.registry import Spec, load_captioner, load_detector, load_segmenter, load_text_encoder, spec_for_scene
from trackref3d.tracking import check_tracker, track_scene
from trackref3d.versions import package_versions

__all__ = ["LabelResult", "NothingToLabelError", "detect_views", "label_detections", "label_scene"]

Progress = Callable[[str, int, int], None]


class NothingToLabelError(TrackRef3DError):
    """The scene gives the consensus nothing to work on (no views with images, no detections)."""


def _describe_backend(backend: Any) -> str | None:
    if backend is None:
        return None
    if isinstance(backend, Spec):
        return backend.text
    return str(getattr(backend, "where", None) or getattr(backend, "name", None) or type(backend).__name__)


@dataclass
class LabelResult:
    """What :func:`label_scene` produces.

    Attributes:
        scene: the labelled scene.
        detections: per view id (views without images are not listed).
        tracks: the TrackSet.
        consensus: the Consensus (canonical labels, keyframes, aliases, descriptions).
        timings: seconds per stage (``load`` of the backends built from specs, ``detect``, ``track``,
            ``consensus`` including the text encoder's load) and ``total``.
        backends: the specs (or names) of the backends used, the tracker and package versions.
        scene_hash: ``scene.content_hash()``.
        quarantined: views left out because they kept failing (the Ray pipeline), by id with the error.
    """

    scene: Any
    detections: dict[str, ViewDetections]
    tracks: Any
    consensus: Any
    timings: dict[str, float]
    backends: dict = field(default_factory=dict)
    scene_hash: str | None = None
    quarantined: dict = field(default_factory=dict)

    def to_dataset(self, name: str = DEFAULT_DATASET) -> ConsensusDataset:
        return build_dataset(
            self.scene,
            self.detections,
            self.tracks,
            self.consensus,
            name=name,
            backends=self.backends,
            timings=self.timings,
            scene_hash=self.scene_hash,
            quarantined=self.quarantined,
        )


def detect_views(
    scene, views, detector, segmenter=None, batch_size: int | None = None, progress: Progress | None = None
) -> dict[str, ViewDetections]:
    """Run a built detector (and segmenter) over ``views`` of ``scene``, ``batch_size`` views per call.

    Args:
        scene: the :class:`~trackref3d.scene.Scene` whose images are loaded (``scene.load_image``).
        views: the views to detect in, each with an image; processed in this order.
        detector: a built detector (``detect(images, view_ids) -> [ViewDetections]``).
        segmenter: a built segmenter refining the detector's boxes into masks; None keeps the detector's masks.
        batch_size: views per call (default: the detector's ``batch_size``, else 4).
        progress: ``progress("detect", done, total)`` before the first and after each batch.

    Returns:
        ``{view id: ViewDetections}`` in the order of ``views``.

    Raises:
        ConfigError: the detector answered for another view than the one asked.
    """
    report: Progress = progress or (lambda stage, done, total: None)
    step = batch_size or getattr(detector, "batch_size", None) or 4
    out: dict[str, ViewDetections] = {}
    report("detect", 0, len(views))
    for first in range(0, len(views), step):
        chunk = views[first : first + step]
        images = [scene.load_image(v) for v in chunk]
        found = detector.detect(images, [v.view_id for v in chunk])
        if segmenter is not None:
            masks = segment_views(segmenter, images, [d.boxes for d in found])
            found = [d.with_masks(m) for d, m in zip(found, masks)]
        for v, d in zip(chunk, found):
            if d.view_id != v.view_id:
                where = _describe_backend(detector) or "detector"
                raise ConfigError(where, f"returned view {d.view_id!r} for view {v.view_id!r}")
            out[v.view_id] = d
        report("detect", len(out), len(views))
    return out


def label_scene(
    scene,
    *,
    detector: str | Spec | Any,
    segmenter: str | Spec | Any | None = None,
    captioner: str | Spec | Any | None = None,
    tracker: str = "gaussian",
    text_encoder: str | Spec | Any = "minilm",
    config=None,
    tracker_options: Mapping[str, Any] | None = None,
    batch_size: int | None = None,
    device: str | None = None,
    progress: Progress | None = None,
    lexicon: str | Lexicon | None = "wordnet",
) -> LabelResult:
    """Discovery, tracking, consensus and descriptions for one scene (see the module docstring).

    Args:
        scene: a :class:`~trackref3d.scene.Scene` (with its Gaussians for ``tracker="gaussian"``).
        detector, segmenter, captioner, text_encoder: spec strings or built backends; ``segmenter``
            None keeps the detector's masks, ``captioner`` None describes with scene geometry.
        tracker: ``gaussian`` (Gaussian-ID association), ``flow`` (optical flow, DEVA-like),
            ``none`` (the no-tracking ablation: every mask its own track) or a plugin's (SynthRef's ``oracle``:
            ground-truth tracks); see :func:`trackref3d.tracking.trackers`.
        config: a :class:`~trackref3d.consensus.ConsensusConfig` (None: the paper's defaults).
        tracker_options: keyword arguments of the tracker.
        batch_size: views per detector call (default: the detector's ``batch_size``, else 4).
        device: for backends built here from specs (``cpu``, ``cuda``; default: CUDA if available).
        progress: ``progress(stage, done, total)`` after each step of each stage.
        lexicon: ``wordnet`` (senses, lexical aliases and texts: :mod:`trackref3d.language.lexicon`),
            ``none``, or a built :class:`~trackref3d.language.lexicon.Lexicon`.

    Raises:
        NothingToLabelError: no view has an image, or the detector found nothing in any view.
        ConfigError: an unknown tracker, a backend spec that does not load, masks missing.
    """
    report: Progress = progress or (lambda stage, done, total: None)
    check_tracker(tracker, scene)
    lex = load_lexicon(lexicon)  # before the models load: a missing WordNet fails at once
    views = [v for v in scene.views if v.image_uri is not None]
    if not views:
        raise NothingToLabelError(scene.uri, "the scene has no views with images")
    per_view = {"device": device, "batch_size": batch_size}  # batch_size: views per call, not captions

    def build(backend, loader, options):
        if backend is None or not isinstance(backend, (str, Spec)):
            return backend, _describe_backend(backend)
        spec = spec_for_scene(backend, scene.uri)
        return loader(spec, **options), spec.text

    start = time.perf_counter()
    det, det_name = build(detector, load_detector, per_view)
    seg, seg_name = build(segmenter, load_segmenter, per_view)
    cap, cap_name = build(captioner, load_captioner, {"device": device})
    timings: dict[str, float] = {"load": time.perf_counter() - start}
    t0 = time.perf_counter()
    dets = detect_views(scene, views, det, seg, batch_size, report)
    timings["detect"] = time.perf_counter() - t0
    names = {"detector": det_name, "segmenter": seg_name, "captioner": cap_name}
    describer = CaptionerDescriber(cap) if cap is not None else None
    return label_detections(
        scene,
        dets,
        tracker=tracker,
        text_encoder=text_encoder,
        describer=describer,
        config=config,
        tracker_options=tracker_options,
        device=device,
        progress=report,
        backends=names,
        timings=timings,
        start=start,
        lexicon=lex,
    )


def label_detections(
    scene,
    detections: Mapping[str, ViewDetections],
    *,
    tracker: str = "gaussian",
    text_encoder: str | Spec | Any = "minilm",
    describer=None,
    config=None,
    tracker_options: Mapping[str, Any] | None = None,
    device: str | None = None,
    progress: Progress | None = None,
    backends: Mapping[str, Any] | None = None,
    timings: Mapping[str, float] | None = None,
    quarantined: Mapping[str, str] | None = None,
    start: float | None = None,
    lexicon: str | Lexicon | None = "wordnet",
    supports: Callable[[str], Any] | None = None,
) -> LabelResult:
    """Stages 2 and 3 (tracking, consensus and descriptions) on detections already made.

    The second half of :func:`label_scene`, and what the Ray pipeline runs per scene once every
    view is detected. ``describer`` None describes from the scene's geometry; ``backends`` names
    the perception backends for the manifest (``fit``: the record of the fit that made the scene's
    model, :func:`~trackref3d.pipeline.fitting.fit_record`); ``timings`` are earlier stages' seconds, extended
    here; ``quarantined`` lists views left out (by id, with the error); ``start`` is when the
    whole labelling began (for ``timings["total"]``); ``lexicon`` as for :func:`label_scene`;
    ``supports``: for the ``gaussian`` tracker, a source of each view's supports made elsewhere with
    the settings of ``tracker_options`` (the Ray job's stage cache; None: computed here).
    """
    report: Progress = progress or (lambda stage, done, total: None)
    start = time.perf_counter() if start is None else start
    check_tracker(tracker, scene)
    lex = load_lexicon(lexicon)
    dets = dict(detections)
    timings = dict(timings or {})
    describer = describer or GeometryDescriber()
    names = dict(backends or {})
    det_name = names.get("detector")
    n = sum(len(d) for d in dets.values())
    if n == 0:
        raise NothingToLabelError(scene.uri, f"the detector ({det_name}) found no objects in any of the {len(dets)} views")
    unmasked = [d.view_id for d in dets.values() if d.masks is None and len(d)]
    if unmasked:
        raise ConfigError(
            det_name or "detector",
            f"gives no masks (views {', '.join(unmasked[:3])}{', ...' if len(unmasked) > 3 else ''}): pass a segmenter",
        )
    t0 = time.perf_counter()
    topts = dict(tracker_options or {})
    if tracker == "gaussian" and "progress" not in topts:  # per view: rendering contributions dominates
        report("track", 0, len(scene.views))
        topts["progress"] = lambda done, total: report("track", done, total)
    else:
        report("track", 0, 1)
    if tracker == "gaussian" and supports is not None:
        topts["supports"] = supports  # not a tracker setting: the manifest records tracker_options only
    tracks = track_scene(scene, dets, tracker=tracker, **topts)
    if "progress" not in topts:
        report("track", 1, 1)
    timings["track"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    report("consensus", 0, 1)
    encoder = text_encoder if not isinstance(text_encoder, (str, Spec)) else load_text_encoder(text_encoder, device=device)
    consensus = run_consensus(
        tracks,
        dets,
        encoder=encoder,
        describer=describer,
        images=scene.load_image,
        config=config or ConsensusConfig(),
        lexicon=lex,
    )
    report("consensus", 1, 1)
    timings["consensus"] = time.perf_counter() - t0
    timings["total"] = time.perf_counter() - start

    backends = {
        "detector": names.get("detector"),
        "segmenter": names.get("segmenter"),
        "captioner": names.get("captioner"),
        "describer": getattr(describer, "name", type(describer).__name__),
        "text_encoder": getattr(encoder, "config", lambda: None)() or _describe_backend(encoder),
        "tracker": tracker,
        "tracker_options": dict(tracker_options or {}),
        **({"fit": names["fit"]} if names.get("fit") is not None else {}),
        "versions": package_versions(),
    }
    return LabelResult(scene, dets, tracks, consensus, timings, backends, scene.content_hash(), dict(quarantined or {}))
