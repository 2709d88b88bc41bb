"""The scheduling loop of a label job, on the job's driver: :class:`LabelDriver`.

It admits at most ``max_active_scenes`` scenes at a time (with ``--fit`` a
:func:`~.fitting.fit_stage` task each first, then a :func:`~.scene_tasks.prepare_scene` task each), cuts each scene's uncached views into chunks and streams them through the perception
pools (``workers`` actors per stage, each holding at most :data:`CALLS_PER_ACTOR` calls), and
submits :func:`~.scene_tasks.finish_scene` once a scene's last chunk is through. Every Ray call in
flight is tracked by a typed record (:class:`PrepareCall`, :class:`StageCall`, :class:`FinishCall`).

Supports: for the Gaussian tracker with the cache on, each chunk whose masks are made (or were
cached) goes on to the ``supports`` stage, run by the pool that makes the masks (the segmenter's,
else the detector's): its actors compute the chunk's Gaussian supports from the scene in the object
store and write them to the stage cache (:mod:`.supports`); the finishing task gets each view's
entry and reads them as the tracker reaches the views. Without the cache the finishing task
computes them itself.

Failures: actors restart (``actor_restarts``) and Ray retries the call that was running; an actor
whose restarts are used up is replaced. A chunk that raises is split into single views, and a view
is tried ``retries`` more times before it is quarantined. A supports call that raises is tried
``retries`` more times; then its views are left to the finishing task, which computes any view
without a cache entry (a deterministic error then fails the scene there, as it fails the
in-process labeller). Each of these is listed in
:attr:`LabelDriver.retries` (an actor's restart is seen when its next answer comes from another
process than its last).
"""

from __future__ import annotations

import collections
import contextlib
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any, cast

from trackref3d.errors import ConfigError
from trackref3d.pipeline.cache import cache_root as job_cache_root
from trackref3d.pipeline.fitting import fit_outcome, fit_stage
from trackref3d.pipeline.options import LabelJobConfig, failed_view_limit
from trackref3d.pipeline.scene_tasks import finish_scene, prepare_scene
from trackref3d.pipeline.summary import FAILED, PUBLISHED, SKIPPED, Log, Progress, SceneReport, error_message
from trackref3d.pipeline.supports import SceneHandle

#: Calls queued per actor: one running, one waiting, so an actor never waits for the driver.
CALLS_PER_ACTOR = 2


# --------------------------------------------------------------------------- scenes and chunks


@dataclass
class _Scene:
    report: SceneReport
    scene_ref: Any = None
    meta: dict | None = None
    pending: set = field(default_factory=set)
    results: dict = field(default_factory=dict)
    supports: dict = field(default_factory=dict)  # view id -> its supports' cache entry
    started: float = 0.0
    perception_started: float | None = None
    holds_slot: bool = False  # counts towards max_active_scenes (read or in perception)


@dataclass
class _Work:
    stage: str  # "detect", "segment" or "supports"
    scene: _Scene
    chunk: Any
    attempt: int = 0
    detections: list | None = None  # the detect stage's output, for "segment"; the masks, for "supports"
    counted: bool = False  # holds one of the workers x pipeline_depth perception slots


# --------------------------------------------------------------------------- the Ray calls in flight


@dataclass(frozen=True)
class PrepareCall:
    """A scene's :func:`~.scene_tasks.prepare_scene` task (its ref: the meta; the scene is ``scene.scene_ref``)."""

    scene: _Scene


@dataclass(frozen=True)
class FitCall:
    """A scene's :func:`~.fitting.fit_stage` task (its ref: the scene to label and the fit's record)."""

    scene: _Scene


@dataclass(frozen=True)
class StageCall:
    """A perception (or supports) call of ``work`` on the actor at ``actor_index`` of its stage's pool."""

    work: _Work
    actor_index: int


@dataclass(frozen=True)
class FinishCall:
    """A scene's :func:`~.scene_tasks.finish_scene` task."""

    scene: _Scene


InFlight = FitCall | PrepareCall | StageCall | FinishCall


# --------------------------------------------------------------------------- the perception pools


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

    classes = {
        "detect": (DetectStage, config.detector),
        "segment": (SegmentStage, config.segmenter),
        "caption": (CaptionStage, config.captioner),
    }
    pools = {}
    for stage in config.pools:
        cls, spec = classes[stage]
        resources = {config.perception_resource: 1} if config.perception_resource else None
        remote = ray.remote(cls).options(
            num_cpus=config.cpus_per_worker,
            num_gpus=config.gpus_per_worker,
            resources=resources,
            max_restarts=config.actor_restarts,
            max_task_retries=config.actor_restarts,
        )
        kwargs = {
            "device": config.device,
            "batch_size": config.batch_size,
            "cache_root": cache_root,
            "num_cpus": config.cpus_per_worker,
        }

        def factory(remote=remote, spec=spec, kwargs=kwargs):
            return remote.remote(spec, **kwargs)

        pools[stage] = _Pool(stage, factory, config.workers)
    return pools


# --------------------------------------------------------------------------- the driver


class LabelDriver:
    """The scheduling loop of :func:`~trackref3d.pipeline.label_job.run_label_job` (one instance per
    job, on the driver): :meth:`run` labels every scene and returns their reports; while it runs,
    :meth:`reports` and :attr:`perception_span` say how far it got."""

    def __init__(self, uris: list[str], config: LabelJobConfig, cache_root: str | None, report: Progress, say: Log):
        import ray

        self.ray = ray
        self.config, self.cache_root, self.report, self.say = config, cache_root, report, say
        self.scenes = [_Scene(SceneReport(uri)) for uri in uris]
        self.waiting = collections.deque(self.scenes)  # not yet prepared
        self.queues: dict[str, collections.deque] = {
            "detect": collections.deque(),
            "segment": collections.deque(),
            "supports": collections.deque(),
        }
        self.inflight: dict[Any, InFlight] = {}  # by Ray ref
        self.active = 0
        self.views_total = self.views_done = self.scenes_done = 0
        self.scene_ids: dict[str, str] = {}
        self.perception_span: list[float | None] = [None, None]  # first perception call sent, last answered
        self.in_perception = 0  # chunks holding a perception slot
        #: What failed and was tried again, in order: ``{"kind", "stage", ...}`` with ``kind``
        #: ``actor restarted`` (``actor``, ``from``/``to`` as ``[node id, pid]``), ``actor replaced``
        #: (restarts used up), ``chunk split`` or ``view retried`` (``scene``, ``views``, ``error``).
        self.retries: list[dict] = []
        self._answered_by: dict[tuple[str, int], tuple[str, int]] = {}  # (stage, actor index) -> worker
        opts = {"num_cpus": config.scene_cpus, "max_retries": config.retries}
        self.prepare_task = ray.remote(prepare_scene).options(num_returns=2, **opts)
        self.finish_task = ray.remote(finish_scene).options(**opts)
        # The fit takes a perception worker's GPU share when the job gives its workers GPUs.
        self.fit_task = ray.remote(fit_stage).options(num_gpus=config.gpus_per_worker, **opts)
        #: Where fitted scenes are cached: the job's cache, also with --no-cache (which refits and
        #: replaces), since the scene's later tasks read the fitted scene from there.
        self.fit_root = job_cache_root(config.out, config.dataset)
        self.pools = _pools(config, cache_root)
        #: The pool that runs the supports stage (the one making the masks), or None: no supports
        #: stage (another tracker, or no cache for the entries; the finishing task computes them).
        self.supports_pool: str | None = None
        if config.tracker == "gaussian" and cache_root is not None:
            self.supports_pool = "segment" if config.segmenter else "detect"

    def _pool(self, stage: str) -> _Pool | None:
        return self.pools.get(self.supports_pool or "") if stage == "supports" else self.pools.get(stage)

    def _await_ready(self, timeout: float) -> None:
        """Wait until every actor has loaded its model; ConfigError naming the backend otherwise."""
        given = {"detect": self.config.detector, "segment": self.config.segmenter, "caption": self.config.captioner}
        specs = {stage: spec for stage, spec in given.items() if spec is not None}  # every stage with a pool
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
        s.scene_ref, s.results, s.supports = None, {}, {}  # let the object store drop the scene
        self.scenes_done += 1
        self.report("scenes", self.scenes_done, len(self.scenes))
        if status == FAILED:
            self.say(f"FAILED {s.report.uri}: {error}")
        elif status == SKIPPED:
            self.say(f"skipped {s.report.uri}: already published at {s.report.dataset_uri}")
        else:
            r = s.report
            q = f", {len(r.quarantined)} quarantined" if r.quarantined else ""
            self.say(
                f"published {r.dataset_uri}: {r.views} views ({r.computed} computed, {r.cached} cached{q}), "
                f"{r.counts.get('tracks', 0)} tracks in {r.timings['total']:.1f} s"
            )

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
            if self.config.fit:
                self.inflight[self.fit_task.remote(s.report.uri, self.config, self.fit_root)] = FitCall(s)
                continue
            self._prepare(s, s.report.uri)

    def _prepare(self, s: _Scene, uri: str, scene_id: str | None = None, fit: dict | None = None) -> None:
        """Submit the scene's prepare task on ``uri`` (the capture, or its fitted scene)."""
        # num_returns=2: a list of two refs, where Ray's stubs say one ObjectRef of the tuple.
        meta_ref, scene_ref = cast("list[Any]", self.prepare_task.remote(uri, self.config, scene_id, fit))
        s.scene_ref = scene_ref
        self.inflight[meta_ref] = PrepareCall(s)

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
        r.views = len(views)
        r.timings["prepare"] = meta["seconds"]
        s.results = dict(meta["cached"])
        self.views_total += len(views)
        s.perception_started = time.perf_counter()
        bs = self.config.batch_size
        for i in range(0, len(views), bs):
            chunk = Chunk(r.uri, meta["scene_hash"], i // bs, tuple(views[i : i + bs]))
            if all(v in s.results for v in chunk.view_ids):
                # Counted here only when the whole chunk is cached: a chunk that runs counts its
                # cached views itself (StageOutput.cached), so none is counted twice.
                r.cached += len(chunk.views)
                if self.supports_pool is not None:  # its supports may be cached too: the stage reads them
                    s.pending.add(chunk.index)
                    self.queues["supports"].append(_Work("supports", s, chunk, detections=[s.results[v] for v in chunk.view_ids]))
                continue
            s.pending.add(chunk.index)
            self.queues["detect"].append(_Work("detect", s, chunk))
        self.views_done += r.cached
        self.report("views", self.views_done, self.views_total)
        if not s.pending:
            self._perceived(s)

    def _perceived(self, s: _Scene) -> None:
        """All chunks of ``s`` are done: publish unless too many views failed."""
        r = s.report
        r.timings["perception"] = time.perf_counter() - (s.perception_started or s.started)
        limit = failed_view_limit(self.config.max_failed_views, r.views)
        if len(r.quarantined) > limit:
            first = next(iter(r.quarantined.items()))
            return self._end(
                s, FAILED, f"{len(r.quarantined)} of {r.views} views failed (limit {limit}); first: view {first[0]}: {first[1]}"
            )
        captioners = self.pools["caption"].actors if "caption" in self.pools else []
        timings = {"prepare": r.timings.get("prepare", 0.0), "perception": r.timings["perception"]}
        supports = dict(s.supports) if self.supports_pool is not None else None
        fit = r.fit if r.fit and r.fit.get("fitted") else None
        ref = self.finish_task.remote(
            s.scene_ref, s.results, dict(r.quarantined), self.config, captioners, timings, supports, fit
        )
        self._release(s)  # finishing does not hold a perception slot: the next scene may start
        self.inflight[ref] = FinishCall(s)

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
        retry = {"stage": work.stage, "scene": s.report.uri, "views": chunk.view_ids, "error": error_message(exc)}
        if work.stage == "supports":
            return self._supports_failed(work, retry)
        if len(chunk.views) > 1:  # find the bad view(s): retry the chunk's views one by one
            self.retries.append({"kind": "chunk split", **retry})
            self._free_slot(work)
            s.pending.discard(chunk.index)
            for k, v in enumerate(chunk.views):
                single = replace(chunk, index=(chunk.index, k), views=(v,))
                s.pending.add(single.index)
                self.queues["detect"].appendleft(_Work("detect", s, single))
            return
        if work.attempt < self.config.retries:
            self.retries.append({"kind": "view retried", **retry, "attempt": work.attempt + 1})
            self.queues[work.stage].appendleft(replace(work, attempt=work.attempt + 1))
            return
        self._free_slot(work)
        vid = chunk.views[0].view_id
        s.report.quarantined[vid] = f"{work.stage}: {error_message(exc)}"
        self.say(f"quarantined view {vid} of {s.report.uri} after {work.attempt + 1} attempts: {error_message(exc)}")
        self.views_done += 1
        self.report("views", self.views_done, self.views_total)
        self._chunk_done(s, chunk)

    def _supports_failed(self, work: _Work, retry: dict) -> None:
        """Retry a failed supports call ``retries`` times, then leave its views to the finishing task."""
        if work.attempt < self.config.retries:
            self.retries.append({"kind": "supports retried", **retry, "attempt": work.attempt + 1})
            self.queues["supports"].appendleft(replace(work, attempt=work.attempt + 1))
            return
        self.retries.append({"kind": "supports left to the finishing task", **retry})
        self.say(f"supports of views {retry['views']} of {retry['scene']} failed: the finishing task computes them")
        self._free_slot(work)
        self._chunk_done(work.scene, work.chunk)

    def _supports_done(self, work: _Work, out) -> None:
        s, r = work.scene, work.scene.report
        self._free_slot(work)
        s.supports.update(out.entries)
        r.supports_computed += out.computed
        r.supports_cached += out.cached
        r.timings["supports"] = r.timings.get("supports", 0.0) + out.seconds  # worker seconds, summed
        self._chunk_done(s, work.chunk)

    # -- dispatch

    def _next(self, queue: collections.deque) -> int | None:
        """The position in ``queue`` of the work to send next: the first one, unless every perception
        slot is taken; then the first that already holds one (a chunk on to its next stage), if any.
        Work that holds a slot never waits behind work that needs one (nothing would free it)."""
        if self.in_perception < self.config.workers * self.config.pipeline_depth:
            return 0
        return next((k for k, work in enumerate(queue) if work.counted), None)

    def _dispatch(self) -> None:
        for stage, queue in self.queues.items():
            pool = self._pool(stage)
            while queue and pool is not None:
                k = self._next(queue)
                if k is None:
                    break  # enough chunks in flight: the next one waits for a worker
                i = pool.free()
                if i is None:
                    break
                work = queue[k]
                del queue[k]
                fp = work.scene.meta["fingerprints"].get(stage)
                fp = fp if self.cache_root else None
                actor = pool.actors[i]
                if stage == "detect":
                    ref = actor.run.remote(work.chunk, fp)
                elif stage == "supports":
                    handle = SceneHandle(work.scene.meta["scene_hash"], work.scene.scene_ref)
                    ref = actor.supports.remote(work.detections, handle, self.config.support_size)
                else:
                    ref = actor.run.remote(work.chunk, work.detections, fp)
                pool.busy[i] += 1
                if stage in ("detect", "supports") and not work.counted:  # a chunk entering (a cached one: its supports)
                    work.counted = True  # in perception until its last stage answers (or it is given up)
                    self.in_perception += 1
                self.inflight[ref] = StageCall(work, i)
                if self.perception_span[0] is None:
                    self.perception_span[0] = time.perf_counter()

    def _stage_done(self, work: _Work, actor_index: int, ref) -> None:
        pool = self._pool(work.stage)
        assert pool is not None  # a call is only sent to a pool that exists
        pool.busy[actor_index] = max(0, pool.busy[actor_index] - 1)
        try:
            out = self.ray.get(ref)
        except self.ray.exceptions.ActorDiedError as exc:  # restarts used up: a fresh actor takes its place
            pool.replace(actor_index)
            self._answered_by.pop((pool.stage, actor_index), None)
            self.retries.append(
                {"kind": "actor replaced", "stage": pool.stage, "actor": actor_index, "error": error_message(exc)}
            )
            return self._failed(work, exc)
        except (self.ray.exceptions.RayError, Exception) as exc:  # noqa: BLE001 - the view's own failure
            return self._failed(work, exc)
        self._note_worker(pool.stage, actor_index, out.worker)
        s = work.scene
        self.perception_span[1] = time.perf_counter()
        if work.stage == "supports":
            return self._supports_done(work, out)
        if work.stage == "detect" and "segment" in self.pools:
            self.queues["segment"].append(replace(work, stage="segment", attempt=0, detections=out.detections))
            return
        for d in out.detections:
            s.results[d.view_id] = d
        s.report.computed += out.computed
        s.report.cached += out.cached
        self.views_done += len(out.detections)
        self.report("views", self.views_done, self.views_total)
        if self.supports_pool is not None:  # the chunk keeps its perception slot until its supports are in
            self.queues["supports"].append(replace(work, stage="supports", attempt=0, detections=list(out.detections)))
            return
        self._free_slot(work)
        self._chunk_done(s, work.chunk)

    def _note_worker(self, stage: str, actor_index: int, worker: tuple[str, int]) -> None:
        """Record an actor's restart: its answer came from another process than its last one."""
        node, pid = worker  # hashable and comparable with the last even when it arrives as a list
        worker = (node, pid)
        before = self._answered_by.get((stage, actor_index))
        self._answered_by[(stage, actor_index)] = worker
        if before is not None and before != worker:
            self.retries.append(
                {"kind": "actor restarted", "stage": stage, "actor": actor_index, "from": list(before), "to": list(worker)}
            )
            self.say(f"{stage} actor {actor_index} was restarted (node {before[0][:8]} -> {worker[0][:8]})")

    def _fit_done(self, s: _Scene, ref) -> None:
        try:
            stage = self.ray.get(ref)
        except Exception as exc:  # noqa: BLE001 - the scene's own failure
            return self._end(s, FAILED, f"fit: {error_message(exc)}")
        fit = stage["fit"]
        if not stage.get("published"):  # a published dataset: the prepare task skips the scene
            s.report.fit = fit or {"fitted": False}
            self.say(fit_outcome(s.report.uri, fit))
        if fit is not None and not fit["cached"]:
            s.report.timings["fit"] = fit["seconds"]["total"]
        self._prepare(s, stage["uri"], stage["scene_id"], fit)

    def _prepare_done(self, s: _Scene, ref) -> None:
        try:
            self._prepared(s, self.ray.get(ref))
        except Exception as exc:  # noqa: BLE001 - the scene's own failure
            with contextlib.suppress(Exception):  # its second return holds the same error:
                self.ray.get(s.scene_ref, timeout=0)  # fetched, so Ray does not log it as unhandled
            self._end(s, FAILED, error_message(exc))

    def _finish_done(self, s: _Scene, ref) -> None:
        try:
            done = self.ray.get(ref)
        except Exception as exc:  # noqa: BLE001 - the scene's own failure
            self._end(s, FAILED, error_message(exc))
        else:
            s.report.dataset_uri, s.report.counts = done["dataset_uri"], done["counts"]
            s.report.timings["finish"] = done["seconds"]
            s.report.supports_in_finish = done["supports_computed"]
            s.report.supports_computed += done["supports_computed"]
            self._end(s, PUBLISHED)

    def run(self) -> list[SceneReport]:
        self.report("scenes", 0, len(self.scenes))
        cpus = float(self.ray.cluster_resources().get("CPU", 0.0))
        pools = self.config.cluster_cpus() - 2 * self.config.scene_cpus
        if cpus < pools + self.config.scene_cpus:
            # Not an error: an autoscaling cluster adds nodes on demand. A fixed one would wait forever.
            self.say(
                f"warning: the cluster has {cpus:g} CPUs now; the perception actors take {pools:g} and each scene "
                f"task {self.config.scene_cpus:g}: scene tasks wait until nodes are added (lower --cpus-per-worker "
                f"or --workers on a fixed cluster)"
            )
        self._admit()
        self._await_ready(self.config.ready_timeout)
        while True:
            self._admit()
            self._dispatch()
            if not self.inflight:
                if any(self.queues.values()):  # a scheduling bug, not a scene's failure: say so, never hang
                    queued = {stage: len(q) for stage, q in self.queues.items() if q}
                    raise RuntimeError(f"label driver: work queued ({queued}) but nothing in flight to free a slot")
                break
            ready, _ = self.ray.wait(list(self.inflight), num_returns=1, timeout=1.0)
            for ref in ready:
                match self.inflight.pop(ref):
                    case StageCall(work=work, actor_index=actor_index):
                        self._stage_done(work, actor_index, ref)
                    case FitCall(scene=s):
                        self._fit_done(s, ref)
                    case PrepareCall(scene=s):
                        self._prepare_done(s, ref)
                    case FinishCall(scene=s):
                        self._finish_done(s, ref)
        return self.reports()

    def reports(self) -> list[SceneReport]:
        """Every scene's report, in the order given (``pending`` for those not finished yet)."""
        return [s.report for s in self.scenes]
