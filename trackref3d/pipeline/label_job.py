"""The bulk label job on Ray: perception in actor pools, tracking + consensus per scene as tasks.

:func:`run_label_job` is the driver behind ``trackref3d label-bulk``, ``trackref3d label
--ray-address`` and ``jobs/label_scenes.py``. What runs where:

- ``prepare_scene`` (a task per scene): read the scene, hash it, fingerprint the backends, read the
  cache. Its Scene stays in the object store for the scene's last task.
- Perception pools: ``workers`` :class:`~.stages.DetectStage` actors, as many
  :class:`~.stages.SegmentStage` actors (when a segmenter is given) and as many
  :class:`~.stages.CaptionStage` actors (when a captioner is given), each with ``cpus_per_worker``
  CPUs and ``gpus_per_worker`` (fractional) GPUs, each loading its model once. Chunks of every
  scene stream through the same pools; each actor holds at most two calls so none idles.
- ``finish_scene`` (a task per scene, submitted as soon as the scene's last chunk is done):
  :func:`~trackref3d.labeling.label_detections` (tracking, consensus; keyframe captioning goes back
  to the captioner pool) and the atomic publish of the dataset.

Failures: actors restart (``actor_restarts``) and Ray retries the call that was running; a chunk that
raises is split into single views, and a view is tried ``retries`` more times before it is
quarantined. A scene publishes with its quarantined views listed in the manifest, unless more than
``max_failed_views`` failed; a scene that fails (unreadable poses, too many bad views, nothing
detected) is reported and the others go on.
"""

from __future__ import annotations

import collections
import contextlib
import math
import os
import time
import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

from trackref3d import storage
from trackref3d.errors import ConfigError
from trackref3d.pipeline.summary import FAILED, PUBLISHED, SKIPPED, JobSummary, Log, SceneReport, error_message, write_snapshot

#: Calls queued per actor: one running, one waiting, so an actor never waits for the driver.
CALLS_PER_ACTOR = 2
#: Seconds between the progress snapshots written to the summary URI while a job runs.
LIVE_SUMMARY_EVERY_S = 2.0
Progress = Callable[[str, int, int], None]


@dataclass(frozen=True)
class LabelJobConfig:
    """A bulk label job's parameters.

    Attributes:
        out: dataset root (local path or ``s3://``); scenes publish at ``<out>/<dataset>/<scene id>``.
        detector, segmenter, captioner, text_encoder: backend specs (see :mod:`trackref3d.perception.registry`);
            a bare ``simulated`` means each SynthRef scene's own ground truth.
        tracker: ``gaussian``, ``flow``, ``none`` or ``oracle``.
        consensus: a :class:`~trackref3d.consensus.ConsensusConfig` (None: the paper's defaults).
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
    """

    out: str
    detector: str
    dataset: str = "default"
    segmenter: str | None = None
    captioner: str | None = None
    tracker: str = "gaussian"
    text_encoder: str = "minilm"
    consensus: Any = None
    batch_size: int = 4
    device: str | None = None
    workers: int = 1
    pipeline_depth: int = 1
    cpus_per_worker: float = 1.0
    gpus_per_worker: float = 0.0
    max_failed_views: int | str = "10%"
    retries: int = 2
    actor_restarts: int = 3
    cache: bool = True
    overwrite: bool = False
    max_active_scenes: int = 4
    scene_cpus: float = 1.0
    ready_timeout: float = 900.0

    def __post_init__(self) -> None:
        if self.workers < 1:
            raise ConfigError("--workers", f"must be at least 1, got {self.workers}")
        if self.pipeline_depth < 1:
            raise ConfigError("--pipeline-depth", f"must be at least 1, got {self.pipeline_depth}")
        if self.batch_size < 1:
            raise ConfigError("--batch-size", f"must be at least 1, got {self.batch_size}")
        if self.cpus_per_worker < 0 or self.gpus_per_worker < 0:
            raise ConfigError("--cpus-per-worker/--gpus-per-worker", "resource requests cannot be negative")
        if self.retries < 0 or self.actor_restarts < 0:
            raise ConfigError("--retries", "retries and restarts cannot be negative")
        failed_view_limit(self.max_failed_views, 10)  # validates

    @property
    def pools(self) -> list[str]:
        return ["detect"] + (["segment"] if self.segmenter else []) + (["caption"] if self.captioner else [])

    def cluster_cpus(self) -> float:
        """Logical CPUs the job's actors and two scene tasks need at once (a local Ray gets at least this many)."""
        return self.workers * self.cpus_per_worker * len(self.pools) + 2 * self.scene_cpus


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


# --------------------------------------------------------------------------- scene tasks (run as Ray tasks)


def prepare_scene(uri: str, config: LabelJobConfig) -> tuple[dict, Any]:
    """Read and check a scene; returns ``(meta, scene)``. Runs where the scene is readable (a worker)."""
    from trackref3d.dataset.store import scene_uri as dataset_scene_uri
    from trackref3d.labeling import check_tracker
    from trackref3d.perception.registry import spec_for_scene
    from trackref3d.pipeline.cache import StageCache, backend_fingerprint, cache_root
    from trackref3d.scene import load_scene

    t0 = time.perf_counter()
    scene = load_scene(uri)
    check_tracker(scene, config.tracker)
    views = [v for v in scene.views if v.image_uri is not None]
    if not views:
        from trackref3d.labeling import NothingToLabelError

        raise NothingToLabelError(scene.uri, "the scene has no views with images")
    dest = dataset_scene_uri(config.out, config.dataset, scene.scene_id)
    meta = {"scene_id": scene.scene_id, "dataset_uri": dest, "views": views, "cached": {}, "fingerprints": {}}
    if storage.is_published(dest) and not config.overwrite:
        meta["published"] = True
        return meta, None
    meta["scene_hash"] = scene.content_hash()
    det_spec = spec_for_scene(config.detector, scene.uri).text
    fps = {"detect": backend_fingerprint(det_spec, batch_size=config.batch_size, device=config.device)}
    if config.segmenter:
        seg_spec = spec_for_scene(config.segmenter, scene.uri).text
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

        refs, out = {}, {}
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


def finish_scene(scene, detections: dict, quarantined: dict, config: LabelJobConfig, captioners: Sequence[Any],
                 timings: dict) -> dict:  # fmt: skip
    """Tracking, consensus and descriptions on a scene's detections, then the atomic publish.
    Returns the dataset's URI and counts."""
    from trackref3d.dataset import write_dataset
    from trackref3d.labeling import label_detections
    from trackref3d.perception.registry import spec_for_scene

    t0 = time.perf_counter()
    ordered = {v.view_id: detections[v.view_id] for v in scene.views if v.view_id in detections}
    names = {
        "detector": spec_for_scene(config.detector, scene.uri).text,
        "segmenter": spec_for_scene(config.segmenter, scene.uri).text if config.segmenter else None,
        "captioner": spec_for_scene(config.captioner, scene.uri).text if config.captioner else None,
    }
    describer = PoolDescriber(captioners, scene.uri) if captioners else None
    result = label_detections(
        scene, ordered, tracker=config.tracker, text_encoder=config.text_encoder, describer=describer,
        config=config.consensus, device=config.device, backends=names, timings=timings, quarantined=quarantined,
    )  # fmt: skip
    ds = result.to_dataset(config.dataset)
    uri = write_dataset(ds, config.out, overwrite=config.overwrite)
    counts = {**ds.counts(), "captioner_calls": describer.calls if describer is not None else 0}
    return {"dataset_uri": uri, "counts": counts, "seconds": time.perf_counter() - t0}


# --------------------------------------------------------------------------- the driver


@dataclass
class _Scene:
    report: SceneReport
    scene_ref: Any = None
    meta: dict | None = None
    pending: set = field(default_factory=set)
    results: dict = field(default_factory=dict)
    started: float = 0.0
    perception_started: float | None = None
    holds_slot: bool = False  # counts towards max_active_scenes (read or in perception)


@dataclass
class _Work:
    stage: str  # "detect" or "segment"
    scene: _Scene
    chunk: Any
    attempt: int = 0
    detections: list | None = None  # the detect stage's output, for "segment"
    counted: bool = False  # holds one of the workers x pipeline_depth perception slots


class _Pool:
    """A perception pool: ``size`` actors of one stage class, replaced when one dies for good."""

    def __init__(self, stage: str, factory: Callable[[], Any], size: int):
        self.stage, self.factory = stage, factory
        self.actors = [factory() for _ in range(size)]
        self.busy = [0] * size

    def free(self) -> int | None:
        best = min(range(len(self.actors)), key=lambda i: self.busy[i])
        return best if self.busy[best] < CALLS_PER_ACTOR else None

    def replace(self, i: int) -> None:
        self.actors[i] = self.factory()
        self.busy[i] = 0


def _pools(config: LabelJobConfig, cache_root: str | None) -> dict[str, _Pool]:
    import ray

    from trackref3d.pipeline.stages import CaptionStage, DetectStage, SegmentStage

    classes = {"detect": (DetectStage, config.detector), "segment": (SegmentStage, config.segmenter),
               "caption": (CaptionStage, config.captioner)}  # fmt: skip
    pools = {}
    for stage in config.pools:
        cls, spec = classes[stage]
        remote = ray.remote(cls).options(
            num_cpus=config.cpus_per_worker, num_gpus=config.gpus_per_worker,
            max_restarts=config.actor_restarts, max_task_retries=config.actor_restarts,
        )  # fmt: skip
        kwargs = {"device": config.device, "batch_size": config.batch_size, "cache_root": cache_root,
                  "num_cpus": config.cpus_per_worker}  # fmt: skip

        def factory(remote=remote, spec=spec, kwargs=kwargs):
            return remote.remote(spec, **kwargs)

        pools[stage] = _Pool(stage, factory, config.workers)
    return pools


def run_label_job(
    scenes: Sequence[str],
    config: LabelJobConfig,
    *,
    ray_address: str | None = None,
    job_id: str | None = None,
    summary_uri: str | None = None,
    progress: Progress | None = None,
    log: Log | None = None,
) -> JobSummary:
    """Label ``scenes`` (URIs) on Ray and publish each as ``<out>/<dataset>/<scene id>``.

    Connects with :func:`~trackref3d.pipeline.cluster.connect` (``ray_address`` None: the current Ray
    job's cluster, else a local Ray on 127.0.0.1 sized for the pools). ``progress(stage, done, total)``
    is told ``views`` and ``scenes``; ``log`` gets a line per finished scene. The summary is written
    to ``summary_uri`` (default ``<out>/<dataset>/_jobs/<job id>.json``) and returned.

    Raises ConfigError for bad parameters; a scene's own failure is reported in the summary instead.
    """
    from trackref3d.dataset.store import check_name
    from trackref3d.pipeline.cache import cache_root
    from trackref3d.pipeline.cluster import connect

    if not scenes:
        raise ConfigError("--scenes", "no scenes to label")
    check_name(config.dataset, "dataset name")
    config = replace(config, out=storage.normalize(config.out))
    job_id = job_id or f"{time.strftime('%Y%m%dT%H%M%S')}-{uuid.uuid4().hex[:6]}"
    summary_uri = summary_uri or storage.join(config.out, config.dataset, "_jobs", f"{job_id}.json")
    say: Log = log or (lambda line: None)
    user_report: Progress = progress or (lambda stage, done, total: None)
    t_job = time.perf_counter()
    local_cpus = max(os.cpu_count() or 1, math.ceil(config.cluster_cpus()))
    backends = {"detector": config.detector, "segmenter": config.segmenter, "captioner": config.captioner,
                "tracker": config.tracker, "text_encoder": config.text_encoder}  # fmt: skip
    live: dict[str, Any] = {"driver": None, "written": 0.0, "ray": {}}

    def summarise(reports: list[SceneReport], state: str) -> JobSummary:
        first, last = live["driver"].perception_span if live["driver"] else (None, None)
        return JobSummary(job_id, config.dataset, config.out, reports, config.workers, backends,
                          time.perf_counter() - t_job, summary_uri,
                          perception_seconds=(last - first) if first is not None and last is not None else 0.0,
                          ray=live["ray"], state=state)  # fmt: skip

    def report(stage: str, done: int, total: int) -> None:
        user_report(stage, done, total)
        # A snapshot for whoever watches the job (the service): every scene's progress so far.
        now = time.perf_counter()
        if live["driver"] is not None and (stage == "scenes" or now - live["written"] >= LIVE_SUMMARY_EVERY_S):
            live["written"] = now
            write_snapshot(summary_uri, summarise([s.report for s in live["driver"].scenes], "running"), say)

    with connect(ray_address, num_cpus=local_cpus) as cluster:
        live["ray"] = {"address": cluster["address"], "started_here": cluster["started"]}
        driver = _Driver(list(scenes), config, cache_root(config.out, config.dataset) if config.cache else None, report, say)
        live["driver"] = driver
        reports = driver.run()
    summary = summarise(reports, "finished")
    storage.write_json(summary_uri, summary.to_dict())
    return summary


class _Driver:
    """The scheduling loop of :func:`run_label_job` (one instance per job, on the driver)."""

    def __init__(self, uris: list[str], config: LabelJobConfig, cache_root: str | None, report: Progress, say: Log):
        import ray

        self.ray = ray
        self.config, self.cache_root, self.report, self.say = config, cache_root, report, say
        self.scenes = [_Scene(SceneReport(uri)) for uri in uris]
        self.waiting = collections.deque(self.scenes)  # not yet prepared
        self.queues: dict[str, collections.deque] = {"detect": collections.deque(), "segment": collections.deque()}
        self.inflight: dict[Any, tuple] = {}
        self.active = 0
        self.views_total = self.views_done = self.scenes_done = 0
        self.scene_ids: dict[str, str] = {}
        self.perception_span: list[float | None] = [None, None]  # first perception call sent, last answered
        self.in_perception = 0  # chunks holding a perception slot
        opts = {"num_cpus": config.scene_cpus, "max_retries": config.retries}
        self.prepare_task = ray.remote(prepare_scene).options(num_returns=2, **opts)
        self.finish_task = ray.remote(finish_scene).options(**opts)
        self.pools = _pools(config, cache_root)

    def _await_ready(self, timeout: float) -> None:
        """Wait until every actor has loaded its model; ConfigError naming the backend otherwise."""
        specs = {"detect": self.config.detector, "segment": self.config.segmenter, "caption": self.config.captioner}
        for stage, pool in self.pools.items():
            try:
                self.ray.get([a.ready.remote() for a in pool.actors], timeout=timeout)
            except self.ray.exceptions.GetTimeoutError:
                raise ConfigError(
                    specs[stage],
                    f"{len(pool.actors)} {stage} actors ({self.config.cpus_per_worker} CPUs, {self.config.gpus_per_worker} GPUs "
                    f"each) were not ready after {timeout:.0f} s: the cluster has {self.ray.available_resources()} available",
                ) from None
            except Exception as exc:  # noqa: BLE001 - a backend that does not load
                raise ConfigError(specs[stage], f"the {stage} backend does not load: {error_message(exc)}") from exc

    # -- bookkeeping

    def _end(self, s: _Scene, status: str, error: str | None = None) -> None:
        s.report.status, s.report.error = status, error
        s.report.timings["total"] = time.perf_counter() - s.started
        self._release(s)
        s.scene_ref = s.results = None  # let the object store drop the scene
        self.scenes_done += 1
        self.report("scenes", self.scenes_done, len(self.scenes))
        if status == FAILED:
            self.say(f"FAILED {s.report.uri}: {error}")
        elif status == SKIPPED:
            self.say(f"skipped {s.report.uri}: already published at {s.report.dataset_uri}")
        else:
            r = s.report
            q = f", {len(r.quarantined)} quarantined" if r.quarantined else ""
            self.say(f"published {r.dataset_uri}: {r.views} views ({r.computed} computed, {r.cached} cached{q}), "
                     f"{r.counts.get('tracks', 0)} tracks in {r.timings['total']:.1f} s")  # fmt: skip

    def _release(self, s: _Scene) -> None:
        if s.holds_slot:
            s.holds_slot = False
            self.active -= 1

    def _admit(self) -> None:
        while self.waiting and self.active < self.config.max_active_scenes:
            s = self.waiting.popleft()
            s.started = time.perf_counter()
            s.holds_slot = True
            self.active += 1
            meta_ref, scene_ref = self.prepare_task.remote(s.report.uri, self.config)
            s.scene_ref = scene_ref
            self.inflight[meta_ref] = ("prepare", s)

    def _prepared(self, s: _Scene, meta: dict) -> None:
        from trackref3d.pipeline.stages import Chunk

        r = s.report
        r.scene_id, r.dataset_uri = meta["scene_id"], meta["dataset_uri"]
        other = self.scene_ids.get(r.scene_id)
        if other is not None:
            return self._end(
                s, FAILED, f"scene id {r.scene_id!r} is also the id of {other} in this job (one would overwrite the other)"
            )
        self.scene_ids[r.scene_id] = r.uri
        if meta.get("published"):
            return self._end(s, SKIPPED)
        views = meta["views"]
        s.meta = meta
        r.views, r.cached = len(views), len(meta["cached"])
        r.timings["prepare"] = meta["seconds"]
        s.results = dict(meta["cached"])
        self.views_total += len(views)
        self.views_done += len(s.results)
        self.report("views", self.views_done, self.views_total)
        s.perception_started = time.perf_counter()
        bs = self.config.batch_size
        for i in range(0, len(views), bs):
            chunk = Chunk(r.uri, meta["scene_hash"], i // bs, tuple(views[i : i + bs]))
            if all(v in s.results for v in chunk.view_ids):
                continue
            s.pending.add(chunk.index)
            self.queues["detect"].append(_Work("detect", s, chunk))
        if not s.pending:
            self._perceived(s)

    def _perceived(self, s: _Scene) -> None:
        """All chunks of ``s`` are done: publish unless too many views failed."""
        r = s.report
        r.timings["perception"] = time.perf_counter() - (s.perception_started or s.started)
        limit = failed_view_limit(self.config.max_failed_views, r.views)
        if len(r.quarantined) > limit:
            first = next(iter(r.quarantined.items()))
            return self._end(s, FAILED, f"{len(r.quarantined)} of {r.views} views failed (limit {limit}); "
                                        f"first: view {first[0]}: {first[1]}")  # fmt: skip
        captioners = self.pools["caption"].actors if "caption" in self.pools else []
        timings = {"prepare": r.timings.get("prepare", 0.0), "perception": r.timings["perception"]}
        ref = self.finish_task.remote(s.scene_ref, s.results, dict(r.quarantined), self.config, captioners, timings)
        self._release(s)  # finishing does not hold a perception slot: the next scene may start
        self.inflight[ref] = ("finish", s)

    def _chunk_done(self, s: _Scene, chunk) -> None:
        s.pending.discard(chunk.index)
        if not s.pending and s.report.status == "pending":
            self._perceived(s)

    def _free_slot(self, work: _Work) -> None:
        if work.counted:
            work.counted = False
            self.in_perception -= 1

    def _failed(self, work: _Work, exc: BaseException) -> None:
        s, chunk = work.scene, work.chunk
        if len(chunk.views) > 1:  # find the bad view(s): retry the chunk's views one by one
            self._free_slot(work)
            s.pending.discard(chunk.index)
            for k, v in enumerate(chunk.views):
                single = replace(chunk, index=(chunk.index, k), views=(v,))
                s.pending.add(single.index)
                self.queues["detect"].appendleft(_Work("detect", s, single))
            return
        if work.attempt < self.config.retries:
            self.queues[work.stage].appendleft(replace(work, attempt=work.attempt + 1))
            return
        self._free_slot(work)
        vid = chunk.views[0].view_id
        s.report.quarantined[vid] = f"{work.stage}: {error_message(exc)}"
        self.say(f"quarantined view {vid} of {s.report.uri} after {work.attempt + 1} attempts: {error_message(exc)}")
        self.views_done += 1
        self.report("views", self.views_done, self.views_total)
        self._chunk_done(s, chunk)

    # -- dispatch

    def _dispatch(self) -> None:
        limit = self.config.workers * self.config.pipeline_depth
        for stage, queue in self.queues.items():
            pool = self.pools.get(stage)
            while queue and pool is not None:
                if not queue[0].counted and self.in_perception >= limit:
                    break  # enough chunks in flight: the next one waits for a worker
                i = pool.free()
                if i is None:
                    break
                work = queue.popleft()
                fp = work.scene.meta["fingerprints"].get(stage)
                fp = fp if self.cache_root else None
                actor = pool.actors[i]
                if stage == "detect":
                    ref = actor.run.remote(work.chunk, fp)
                else:
                    ref = actor.run.remote(work.chunk, work.detections, fp)
                pool.busy[i] += 1
                if stage == "detect" and not work.counted:
                    work.counted = True  # in perception until its last stage answers (or it is given up)
                    self.in_perception += 1
                self.inflight[ref] = ("stage", work, i)
                if self.perception_span[0] is None:
                    self.perception_span[0] = time.perf_counter()

    def _stage_done(self, work: _Work, actor_index: int, ref) -> None:
        pool = self.pools[work.stage]
        pool.busy[actor_index] = max(0, pool.busy[actor_index] - 1)
        try:
            out = self.ray.get(ref)
        except self.ray.exceptions.ActorDiedError as exc:  # restarts used up: a fresh actor takes its place
            pool.replace(actor_index)
            return self._failed(work, exc)
        except (self.ray.exceptions.RayError, Exception) as exc:  # noqa: BLE001 - the view's own failure
            return self._failed(work, exc)
        s = work.scene
        self.perception_span[1] = time.perf_counter()
        if work.stage == "detect" and "segment" in self.pools:
            self.queues["segment"].append(replace(work, stage="segment", attempt=0, detections=out.detections))
            return
        self._free_slot(work)
        for d in out.detections:
            s.results[d.view_id] = d
        s.report.computed += out.computed
        s.report.cached += out.cached
        self.views_done += len(out.detections)
        self.report("views", self.views_done, self.views_total)
        self._chunk_done(s, work.chunk)

    def run(self) -> list[SceneReport]:
        self.report("scenes", 0, len(self.scenes))
        cpus = float(self.ray.cluster_resources().get("CPU", 0.0))
        pools = self.config.cluster_cpus() - 2 * self.config.scene_cpus
        if cpus < pools + self.config.scene_cpus:
            # Not an error: an autoscaling cluster adds nodes on demand. A fixed one would wait forever.
            self.say(f"warning: the cluster has {cpus:g} CPUs now; the perception actors take {pools:g} and each scene "
                     f"task {self.config.scene_cpus:g}: scene tasks wait until nodes are added (lower --cpus-per-worker "
                     f"or --workers on a fixed cluster)")  # fmt: skip
        self._admit()
        self._await_ready(self.config.ready_timeout)
        while True:
            self._admit()
            self._dispatch()
            if not self.inflight:
                break
            ready, _ = self.ray.wait(list(self.inflight), num_returns=1, timeout=1.0)
            for ref in ready:
                what = self.inflight.pop(ref)
                if what[0] == "stage":
                    self._stage_done(what[1], what[2], ref)
                elif what[0] == "prepare":
                    s = what[1]
                    try:
                        self._prepared(s, self.ray.get(ref))
                    except Exception as exc:  # noqa: BLE001 - the scene's own failure
                        with contextlib.suppress(Exception):  # its second return holds the same error:
                            self.ray.get(s.scene_ref, timeout=0)  # fetched, so Ray does not log it as unhandled
                        self._end(s, FAILED, error_message(exc))
                else:
                    s = what[1]
                    try:
                        done = self.ray.get(ref)
                    except Exception as exc:  # noqa: BLE001
                        self._end(s, FAILED, error_message(exc))
                    else:
                        s.report.dataset_uri, s.report.counts = done["dataset_uri"], done["counts"]
                        s.report.timings["finish"] = done["seconds"]
                        self._end(s, PUBLISHED)
        return [s.report for s in self.scenes]
