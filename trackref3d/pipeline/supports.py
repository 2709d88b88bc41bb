"""Gaussian supports as a per-view stage of a label job: computed by the perception workers, kept
in the stage cache, read back by the scene's finishing task.

A view's supports (:class:`~trackref3d.tracking.supports.ViewSupports`: per mask the Gaussians it
covers and their shares, and the view's visible Gaussians) depend on the scene's Gaussians and
cameras, the view's masks and the support settings. :class:`SupportsWorker` computes them for a
chunk of views right after the chunk's masks are made, on the worker that made them, and writes
each view to :class:`~trackref3d.pipeline.cache.SupportsCache`; the finishing task then reads them
through :class:`SupportsReader`, one view at a time as the tracker reaches it, so its memory holds
one view's supports however long the capture.

The scene reaches a worker as a :class:`SceneHandle`: the Ray object of the scene its prepare task
made, fetched once per worker and scene (the worker keeps the last :data:`KEEP_SCENES`), never
copied into each call. Everything here is Ray-free: a handle holding the scene itself (tests, one
process) works the same.
"""

from __future__ import annotations

import sys
import time
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from trackref3d.perception.records import ViewDetections
from trackref3d.pipeline.cache import SupportsCache

#: Scenes (their Gaussians) a worker keeps between calls: the scenes in perception at once go
#: through the same workers, each chunk naming its own.
KEEP_SCENES = 2


@dataclass(frozen=True)
class SupportParams:
    """What shapes a view's supports besides its masks (:func:`~trackref3d.tracking.supports.iter_scene_supports`).

    Attributes:
        support_size: working resolution, the long side in pixels (None: full resolution).
        min_weight, min_visible: the support thresholds (shares; pixels of weight).
        method: ``auto``, ``csr`` or ``render``; ``auto`` is resolved where the supports are
            computed, and the cache key holds the method that ran.
    """

    support_size: int | None
    min_weight: float
    min_visible: float
    method: str

    @classmethod
    def of(cls, support_size: int | None, method: str = "auto") -> SupportParams:
        """The tracker's thresholds (:data:`~trackref3d.tracking.supports.MIN_WEIGHT`, ``MIN_VISIBLE``)
        at ``support_size`` (imported here: naming the stage loads no torch)."""
        from trackref3d.tracking.supports import MIN_VISIBLE, MIN_WEIGHT

        return cls(support_size, MIN_WEIGHT, MIN_VISIBLE, method)

    def options(self) -> dict[str, Any]:
        """The keyword options of :func:`~trackref3d.tracking.supports.iter_scene_supports`."""
        return {
            "support_size": self.support_size,
            "min_weight": self.min_weight,
            "min_visible": self.min_visible,
            "method": self.method,
        }


@dataclass(frozen=True)
class SceneHandle:
    """A scene for the supports workers: its content hash and either a Ray object ref to it (the
    prepare task's return, so every worker reads the one copy in the object store) or the scene."""

    scene_hash: str
    ref: Any

    def get(self):
        ray = sys.modules.get("ray")  # never imported here: a handle outside Ray holds the scene itself
        if ray is not None and isinstance(self.ref, ray.ObjectRef):
            return ray.get(self.ref)
        return self.ref


@dataclass
class SupportsOutput:
    """A worker's answer for a chunk: the cache entry of each view with masks (view id -> URI), how
    many views it computed and how many it found cached, its seconds of supports work, and which
    process answered (:func:`~trackref3d.pipeline.stages.worker_identity`)."""

    entries: dict[str, str]
    computed: int
    cached: int
    seconds: float = 0.0
    worker: tuple[str, int] = ("", 0)


def needs_supports(det: ViewDetections) -> bool:
    """Whether the tracker asks for this view's supports: it has masks (a view without detections
    holds nothing to associate)."""
    return len(det) > 0


class SupportsWorker:
    """Computes and caches the supports of chunks of views (what a perception actor runs for the
    supports stage). ``cache_root``: the job's ``<out>/<dataset>/_cache``."""

    def __init__(self, cache_root: str):
        self.cache_root = cache_root
        self._scenes: OrderedDict[str, Any] = OrderedDict()
        self.scene_reads = 0  # scenes fetched from the handle (once per scene while it is kept)

    def scene(self, handle: SceneHandle):
        got = self._scenes.get(handle.scene_hash)
        if got is None:
            got = handle.get()
            self.scene_reads += 1
            self._scenes[handle.scene_hash] = got
            while len(self._scenes) > KEEP_SCENES:
                self._scenes.popitem(last=False)
        self._scenes.move_to_end(handle.scene_hash)
        return got

    def __call__(self, detections: Sequence[ViewDetections], handle: SceneHandle, params: SupportParams) -> SupportsOutput:
        """The supports of every view of ``detections`` with masks: read from the cache where there,
        else computed from the scene (once, for all missing views) and written."""
        from trackref3d.tracking.supports import iter_scene_supports, support_method

        cache = SupportsCache(self.cache_root, handle.scene_hash, support_method(params.method), params)
        entries: dict[str, str] = {}
        missing: dict[str, ViewDetections] = {}
        for det in detections:
            if not needs_supports(det):
                continue
            uri = cache.uri(det)
            entries[det.view_id] = uri
            if not cache.has(uri):
                missing[det.view_id] = det
        t0 = time.perf_counter()
        if missing:
            scene = self.scene(handle)
            for sup in iter_scene_supports(scene, missing, view_ids=list(missing), **params.options()):
                cache.put(entries[sup.view_id], sup)
        return SupportsOutput(entries, len(missing), len(entries) - len(missing), time.perf_counter() - t0)


class SupportsReader:
    """Each view's supports for the tracker (the ``supports`` source of
    :meth:`~trackref3d.tracking.GaussianIdTracker.track_scene`): read from the cache entry the
    supports stage wrote, or, for a view without a readable entry, computed here from ``scene``
    (counted in :attr:`computed`; :attr:`read` counts the others).

    Args:
        scene: the scene (with Gaussians).
        detections: view id -> detections with masks.
        entries: view id -> cache URI (:attr:`SupportsOutput.entries`).
        params: the settings the entries were made with.
    """

    def __init__(self, scene, detections: dict[str, ViewDetections], entries: dict[str, str], params: SupportParams):
        self.scene, self.detections, self.entries, self.params = scene, detections, dict(entries), params
        self.read = self.computed = 0

    def __call__(self, view_id: str):
        from trackref3d.pipeline.cache import read_supports
        from trackref3d.tracking.supports import iter_scene_supports

        uri = self.entries.get(view_id)
        got = read_supports(uri, view_id) if uri is not None else None
        if got is not None:
            self.read += 1
            return got
        self.computed += 1
        return next(iter_scene_supports(self.scene, self.detections, view_ids=[view_id], **self.params.options()))
