"""What a label job runs as Ray tasks per scene (:func:`~trackref3d.pipeline.label_job.run_label_job`).

- :func:`~trackref3d.pipeline.fitting.fit_stage` (with ``--fit``, first): fit a scene that has no
  3DGS model, or reuse the job cache's fit of it.
- :func:`prepare_scene`: read the scene, hash it, fingerprint the backends, read the cache. Its
  Scene stays in the object store for the scene's last task.
- :func:`finish_scene` (submitted as soon as the scene's last chunk is through perception):
  tracking on the supports the perception workers cached (:class:`~.supports.SupportsReader`, read
  a view at a time in capture order), consensus and descriptions (keyframes go to the captioner
  pool through :class:`PoolDescriber`), then the atomic publish of the dataset.

Both are plain functions (no Ray import at module level): the driver wraps them with ``ray.remote``.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

from trackref3d import storage

if TYPE_CHECKING:
    from trackref3d.pipeline.options import LabelJobConfig


def prepare_scene(uri: str, config: LabelJobConfig, scene_id: str | None = None, fit: dict | None = None) -> tuple[dict, Any]:
    """Read and check a scene; returns ``(meta, scene)``. Runs where the scene is readable (a worker).

    ``scene_id`` and ``fit``: for a fitted scene (``uri`` in the fit cache), the capture's id and
    the fit's record (:func:`~trackref3d.pipeline.fitting.fit_stage`)."""
    from trackref3d.dataset.store import scene_uri as dataset_scene_uri
    from trackref3d.perception.registry import spec_for_scene
    from trackref3d.pipeline.cache import StageCache, backend_fingerprint, cache_root
    from trackref3d.pipeline.fitting import check_model
    from trackref3d.pipeline.local import NothingToLabelError
    from trackref3d.scene import load_scene
    from trackref3d.tracking import check_tracker

    t0 = time.perf_counter()
    scene = load_scene(uri, scene_id=scene_id)
    views = [v for v in scene.views if v.image_uri is not None]
    dest = dataset_scene_uri(config.out, config.dataset, scene.scene_id)
    meta: dict[str, Any] = {"scene_id": scene.scene_id, "dataset_uri": dest, "views": views, "cached": {}, "fingerprints": {}}
    if storage.is_published(dest) and not config.overwrite:  # skipped as it is: nothing to check
        meta["published"] = True
        return meta, None
    check_model(scene, config)
    check_tracker(config.tracker, scene)
    if not views:
        raise NothingToLabelError(scene.uri, "the scene has no views with images")
    meta["scene_hash"] = scene.content_hash()
    source = fit["source_uri"] if fit else scene.uri  # a simulated backend reads the capture's ground truth
    det_spec = spec_for_scene(config.detector, source).text
    fps = {"detect": backend_fingerprint(det_spec, batch_size=config.batch_size, device=config.device)}
    if config.segmenter:
        seg_spec = spec_for_scene(config.segmenter, source).text
        fps["segment"] = backend_fingerprint(seg_spec, batch_size=config.batch_size, device=config.device, upstream=fps["detect"])
    meta["fingerprints"] = fps
    if config.cache:
        final = "segment" if config.segmenter else "detect"
        cache = StageCache(cache_root(config.out, config.dataset), final, meta["scene_hash"], fps[final])
        meta["cached"] = cache.get_many(v.view_id for v in views)
    meta["seconds"] = time.perf_counter() - t0
    return meta, scene


class PoolDescriber:
    """Keyframe descriptions by the captioner pool: every subject of a scene is sent at once, spread
    over the pool's actors (the Describer protocol of :mod:`trackref3d.consensus.describe`)."""

    name = "captioner"

    def __init__(self, actors: Sequence[Any], scene_uri: str):
        self.actors = list(actors)
        self.scene_uri = scene_uri
        self.calls = 0  # keyframes sent to the pool (reported in the scene's counts)

    def describe(self, subjects) -> dict[int, list[str]]:
        import numpy as np
        import ray

        from trackref3d.consensus.describe import order_texts

        refs: dict[int, tuple[Any, Any]] = {}  # track id -> (subject, the caption's object ref)
        out: dict[int, list[str]] = {}
        for i, s in enumerate(subjects):
            if s.image is None or s.mask is None or not np.asarray(s.mask).any():
                out[s.track_id] = []
                continue
            actor = self.actors[i % len(self.actors)]
            self.calls += 1
            refs[s.track_id] = (s, actor.run.remote(self.scene_uri, s.image, np.asarray(s.mask, dtype=bool), s.label or None))
        for tid, (s, ref) in refs.items():
            out[tid] = order_texts(list(ray.get(ref)), exclude=[s.label])
        return out


def finish_scene(
    scene,
    detections: dict,
    quarantined: dict,
    config: LabelJobConfig,
    captioners: Sequence[Any],
    timings: dict,
    supports: dict[str, str] | None = None,
    fit: dict | None = None,
) -> dict:
    """Tracking, consensus and descriptions on a scene's detections, then the atomic publish.

    ``supports``: view id -> the cache entry of its supports (the supports stage's
    :attr:`~.supports.SupportsOutput.entries`); the Gaussian tracker reads them as it reaches each
    view, and computes here any view without a readable entry. None: it computes every view here.
    ``fit``: the record of the fit that made the scene's model, for the manifest (None: the capture's own).
    Returns the dataset's URI, counts and how many supports were read and computed here."""
    from trackref3d.dataset import write_dataset
    from trackref3d.perception.registry import spec_for_scene
    from trackref3d.pipeline.local import label_detections
    from trackref3d.pipeline.supports import SupportParams, SupportsReader

    t0 = time.perf_counter()
    ordered = {v.view_id: detections[v.view_id] for v in scene.views if v.view_id in detections}
    reader = None
    if supports is not None and config.tracker == "gaussian":
        reader = SupportsReader(scene, ordered, supports, SupportParams.of(config.support_size))
    source = fit["source_uri"] if fit else scene.uri  # a simulated backend reads the capture's ground truth
    names = {
        "detector": spec_for_scene(config.detector, source).text,
        "segmenter": spec_for_scene(config.segmenter, source).text if config.segmenter else None,
        "captioner": spec_for_scene(config.captioner, source).text if config.captioner else None,
        **({"fit": fit} if fit is not None else {}),
    }
    describer = PoolDescriber(captioners, source) if captioners else None
    result = label_detections(
        scene,
        ordered,
        tracker=config.tracker,
        text_encoder=config.text_encoder,
        describer=describer,
        tracker_options=config.tracker_options(),
        device=config.device,
        backends=names,
        timings=timings,
        quarantined=quarantined,
        lexicon=config.lexicon,
        supports=reader,
    )
    ds = result.to_dataset(config.dataset)
    uri = write_dataset(ds, config.out, overwrite=config.overwrite)
    counts = {**ds.counts(), "captioner_calls": describer.calls if describer is not None else 0}
    if reader is not None:
        read, computed = reader.read, reader.computed
    else:  # the tracker computed every view with masks (none for the other trackers)
        read, computed = 0, sum(1 for d in ordered.values() if len(d)) if config.tracker == "gaussian" else 0
    return {
        "dataset_uri": uri,
        "counts": counts,
        "seconds": time.perf_counter() - t0,
        "supports_read": read,
        "supports_computed": computed,
    }
