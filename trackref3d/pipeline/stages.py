"""The per-view stages as callable classes: what each actor of a perception pool runs.

Each class loads its model in ``__init__`` (once per actor) and is called on a :class:`Chunk`:
a fixed run of consecutive views of one scene (capture order, ``batch_size`` views; the chunking
is a function of the scene and the batch size alone, so batch composition, and with it every
float, is the same in every run). The classes are Ray-free: :mod:`trackref3d.pipeline.driver`
wraps them in actors, tests call them directly.

The detector and segmenter stages read and write the per-view cache (:mod:`.cache`): a chunk
whose views are all cached costs no model call; a chunk with some views missing is run whole
(same batch as an uninterrupted run) and only the missing views are written and counted as computed.

Every stage also answers :meth:`_BackendStage.supports`: the Gaussian supports of a chunk's views
(:mod:`.supports`), which the driver asks of the pool that made the chunk's masks.
"""

from __future__ import annotations

import os
import sys
from collections import OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from trackref3d.errors import ConfigError
from trackref3d.perception.base import segment_views
from trackref3d.perception.records import ViewDetections
from trackref3d.pipeline.cache import StageCache
from trackref3d.pipeline.supports import SceneHandle, SupportParams, SupportsOutput, SupportsWorker

#: Backends kept per actor. Real models have one resolved spec for every scene; the simulated
#: backends (one per SynthRef scene) are cheap to rebuild.
_KEEP_BACKENDS = 2


@dataclass(frozen=True)
class Chunk:
    """Consecutive views of one scene, processed as one batch.

    Attributes:
        scene_uri: where the scene lives (the simulated backends read its ground truth from there).
        scene_hash: the scene's content hash (cache keys).
        index: the chunk's position in its scene (``(position, k)`` for the k-th view of a chunk
            split after a failure).
        views: :class:`~trackref3d.scene.View` records (id, camera, image URI).
    """

    scene_uri: str
    scene_hash: str
    index: int | tuple[int, int]
    views: tuple

    @property
    def view_ids(self) -> list[str]:
        return [v.view_id for v in self.views]


@dataclass
class StageOutput:
    """One stage's answer for a chunk: ``detections`` in the chunk's view order, how many views it
    computed and how many it took from the cache, and which process answered (:func:`worker_identity`)."""

    detections: list[ViewDetections]
    computed: int
    cached: int
    worker: tuple[str, int] = ("", 0)


def worker_identity() -> tuple[str, int]:
    """(Ray node id, process id) of this process; the node id is ``""`` outside a Ray worker. A
    perception actor answering from another process than before was restarted (on that node)."""
    ray = sys.modules.get("ray")  # never imported here: the stages are Ray-free
    node = ray.get_runtime_context().get_node_id() if ray is not None and ray.is_initialized() else ""
    return node, os.getpid()


def limit_threads(num_cpus: float | None) -> int:
    """Give torch as many threads as the actor's CPU request (at least 1): actors sharing a node
    must not each start one thread per core."""
    n = max(1, int(num_cpus or 1))
    try:
        import torch

        torch.set_num_threads(n)
    except ImportError:  # pragma: no cover - torch is a dependency
        pass
    os.environ["OMP_NUM_THREADS"] = str(n)
    return n


class _BackendStage:
    kind = ""

    def __init__(
        self,
        spec: str,
        *,
        device: str | None = None,
        batch_size: int = 4,
        cache_root: str | None = None,
        num_cpus: float | None = None,
    ):
        self.spec = spec
        self.device = device
        self.batch_size = int(batch_size)
        self.cache_root = cache_root
        self.threads = limit_threads(num_cpus)
        self._backends: OrderedDict[str, object] = OrderedDict()
        self._supports: SupportsWorker | None = None
        self.loads = 0  # model loads of this stage (once per actor for real models)
        if not self.per_scene:  # load now: the pool is ready when its models are, and a bad spec fails here
            self.backend("")

    @property
    def per_scene(self) -> bool:
        """True for a bare ``simulated`` spec: each SynthRef scene gets its own backend."""
        from trackref3d.perception.registry import parse_spec

        parsed = parse_spec(self.spec)
        return parsed.name == "simulated" and parsed.path is None

    def run(self, *args, **kwargs):
        """``self(*args, **kwargs)``: the method a Ray actor of this stage is called through."""
        return self(*args, **kwargs)

    def supports(self, detections: Sequence[ViewDetections], handle: SceneHandle, support_size: int | None) -> SupportsOutput:
        """The supports stage on this worker: the supports of ``detections``' views with masks at the
        working resolution ``support_size`` (the tracker's thresholds, :meth:`SupportParams.of`), from
        the scene of ``handle`` (fetched once per scene), written to the cache (:class:`SupportsWorker`)."""
        if self.cache_root is None:
            raise ConfigError("supports", "the supports stage writes to the stage cache, and this worker has none")
        if self._supports is None:
            self._supports = SupportsWorker(self.cache_root)
        out = self._supports(detections, handle, SupportParams.of(support_size))
        out.worker = worker_identity()
        return out

    def ready(self) -> dict:
        """What this worker holds (models loaded, threads, process id, scenes its supports stage fetched:
        once per scene it keeps): answers once ``__init__`` is done."""
        scenes = self._supports.scene_reads if self._supports is not None else 0
        return {"loads": self.loads, "threads": self.threads, "pid": os.getpid(), "scene_reads": scenes}

    def backend(self, scene_uri: str):
        from trackref3d.perception.registry import load_captioner, load_detector, load_segmenter, spec_for_scene

        spec = spec_for_scene(self.spec, scene_uri)
        got = self._backends.get(spec.text)
        if got is None:
            loader = {"detector": load_detector, "segmenter": load_segmenter, "captioner": load_captioner}[self.kind]
            # batch_size is views per call: the detector's and segmenter's, not the captioner's
            options = (
                {"device": self.device} if self.kind == "captioner" else {"device": self.device, "batch_size": self.batch_size}
            )
            got = loader(spec, **options)
            self.loads += 1
            self._backends[spec.text] = got
            while len(self._backends) > _KEEP_BACKENDS:
                self._backends.popitem(last=False)
        self._backends.move_to_end(spec.text)
        return got

    def cache(self, stage: str, chunk: Chunk, fingerprint: str | None) -> StageCache | None:
        if self.cache_root is None or fingerprint is None:
            return None
        return StageCache(self.cache_root, stage, chunk.scene_hash, fingerprint)

    @staticmethod
    def cached(cache: StageCache | None, chunk: Chunk, compute: Callable[[], list[ViewDetections]]) -> StageOutput:
        """The chunk's outputs: all from ``cache`` when it has every view; else ``compute()`` over the
        whole chunk (the batch of an uninterrupted run), keeping cached views as they were and
        writing and counting only the missing ones."""
        have = cache.get_many(chunk.view_ids) if cache is not None else {}
        n_cached = len(have)
        if n_cached < len(chunk.views):
            for d in compute():
                if d.view_id not in have:
                    if cache is not None:
                        cache.put(d)
                    have[d.view_id] = d
        return StageOutput([have[v] for v in chunk.view_ids], len(chunk.views) - n_cached, n_cached, worker_identity())


def _images(chunk: Chunk) -> list[np.ndarray]:
    from trackref3d.scene.scene import read_view_image

    return [read_view_image(v, chunk.scene_uri) for v in chunk.views]


def _check_views(found: Sequence[ViewDetections], chunk: Chunk, where: str) -> None:
    if [d.view_id for d in found] != chunk.view_ids:
        raise ConfigError(where, f"returned views {[d.view_id for d in found]} for views {chunk.view_ids}")


class DetectStage(_BackendStage):
    """``DetectStage(spec, ...)(chunk, fingerprint)`` -> :class:`StageOutput` with boxes, labels, scores
    (and masks, for detectors that make them)."""

    kind = "detector"

    def __call__(self, chunk: Chunk, fingerprint: str | None = None) -> StageOutput:
        def detect() -> list[ViewDetections]:
            found = list(self.backend(chunk.scene_uri).detect(_images(chunk), chunk.view_ids))
            _check_views(found, chunk, self.spec)
            return found

        return self.cached(self.cache("detect", chunk, fingerprint), chunk, detect)


class SegmentStage(_BackendStage):
    """``SegmentStage(spec, ...)(chunk, detections, fingerprint)`` -> :class:`StageOutput`: the
    detections with one mask per box."""

    kind = "segmenter"

    def __call__(self, chunk: Chunk, detections: Sequence[ViewDetections], fingerprint: str | None = None) -> StageOutput:
        def segment() -> list[ViewDetections]:
            masks = segment_views(self.backend(chunk.scene_uri), _images(chunk), [d.boxes for d in detections])
            return [d.with_masks(m) for d, m in zip(detections, masks)]

        return self.cached(self.cache("segment", chunk, fingerprint), chunk, segment)


class CaptionStage(_BackendStage):
    """``CaptionStage(spec, ...)(scene_uri, image, mask, context)`` -> descriptions, short to long."""

    kind = "captioner"

    def __call__(self, scene_uri: str, image: np.ndarray, mask: np.ndarray, context: str | None = None) -> list[str]:
        return list(self.backend(scene_uri).describe(image, np.asarray(mask, dtype=bool), context=context))
