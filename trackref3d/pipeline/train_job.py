"""The bulk training job on Ray: one referring field per published scene of a dataset, as parallel tasks.

:func:`run_train_job` is behind ``trackref3d train-bulk`` and ``jobs/train_fields.py``. It is a plan
and a driver: :func:`plan_train_job` (pure, given what :func:`observe_field` reads at each field's
URI) decides for every published scene ``<datasets>/<scene id>`` whether to train it afresh, resume
it or skip it (:class:`TrainPlan`, one :class:`FieldPlan` per scene: :func:`decide`), and
:class:`TrainDriver` runs the fields to train as Ray tasks (``cpus_per_task`` CPUs, torch limited to
as many threads, ``gpus_per_task`` GPUs when configured) of :func:`~trackref3d.field.train_field`,
which stages checkpoints beside ``<out>/<scene id>/field.pt`` and publishes the field there when it
is done (``out`` defaults to ``<datasets>/_fields``, beside the scenes, which readers of the dataset
ignore). A field already published for ``config.epochs`` (or ``config.max_steps``) is skipped unless
``overwrite``; an interrupted run is resumed from its staged checkpoint; with ``overwrite`` a field
is trained afresh and the old one stays published until the new one replaces it. A scene whose
training fails is reported and the others go on. Tasks whose worker dies are retried ``retries`` times.
"""

from __future__ import annotations

import math
import os
import time
import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

from trackref3d import storage
from trackref3d.dataset.store import FIELD_FILE, FIELDS_DIR, JOBS_DIR
from trackref3d.errors import ConfigError
from trackref3d.options import as_dict
from trackref3d.pipeline.options import TrainJobConfig
from trackref3d.pipeline.summary import FAILED, PUBLISHED, RUNNING, SKIPPED, LiveSummary, Log, error_message


@dataclass
class FieldReport:
    """One scene's training: ``status`` ``pending``, ``running``, then ``published`` (trained and
    written), ``skipped`` (a field was already there) or ``failed`` (``error`` says why)."""

    dataset_uri: str
    scene_id: str
    field_uri: str
    status: str = "pending"
    error: str | None = None
    resumed: bool = False
    steps: int = 0
    final_loss: float | None = None
    seconds: float = 0.0

    def to_dict(self) -> dict:
        return dict(self.__dict__)


@dataclass
class TrainJobSummary:
    job_id: str
    datasets: str
    out: str
    fields: list[FieldReport] = field(default_factory=list)
    seconds: float = 0.0
    summary_uri: str | None = None
    state: str = "finished"  # "running" in the snapshots written while the job runs
    #: The job's options record (:func:`trackref3d.pipeline.options.as_dict`).
    options: dict = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return all(f.status != FAILED for f in self.fields)

    def to_dict(self) -> dict:
        counts = {s: sum(f.status == s for f in self.fields) for s in (PUBLISHED, SKIPPED, FAILED)}
        return {
            "job_id": self.job_id,
            "state": self.state,
            "datasets": self.datasets,
            "out": self.out,
            "seconds": self.seconds,
            "options": self.options,
            "totals": {"fields": len(self.fields), **counts},
            "fields": [f.to_dict() for f in self.fields],
        }


def trained_line(rep: FieldReport) -> str:
    """The log line of a field trained and written; ``final loss n/a`` when ``final_loss`` is None:
    the trainer's history is empty (it took no step, as for training views that hold no texts)."""
    loss = "n/a" if rep.final_loss is None else f"{rep.final_loss:.4f}"
    return f"trained {rep.scene_id}: {rep.steps} steps, final loss {loss} in {rep.seconds:.1f} s; wrote {rep.field_uri}"


def train_one(dataset_uri: str, field_uri: str, config, device: str | None, threads: int, resume: bool) -> dict:
    """Train one field (a Ray task), continuing an interrupted checkpoint when ``resume``; returns
    steps, final loss and seconds."""
    import torch

    from trackref3d.field import train_field

    torch.set_num_threads(max(1, threads))
    t0 = time.perf_counter()
    trainer = train_field(dataset_uri, field_uri, config, device=device, resume=resume)
    last = trainer.history[-1] if trainer.history else {}
    return {"steps": trainer.step, "final_loss": last.get("loss"), "seconds": time.perf_counter() - t0}


#: What a train job does with a scene's field (:attr:`FieldPlan.action`).
TRAIN, RESUME, SKIP = "train", "resume", "skip"


@dataclass(frozen=True)
class FieldSeen:
    """What is at a field's URI when a job plans (:func:`observe_field`).

    ``trained``: ``(epochs, steps)`` of the published field (or of a finished checkpoint written before
    fields were published); ``staged``: an interrupted run's checkpoint is staged beside it; ``busy``:
    a live run is training it now; ``partial``: an unfinished checkpoint of that older kind is there;
    ``unreadable``: a checkpoint is there that cannot be read.
    """

    trained: tuple[float, int] | None = None
    staged: bool = False
    busy: bool = False
    partial: bool = False
    unreadable: bool = False


@dataclass(frozen=True)
class FieldPlan:
    """One scene of a :class:`TrainPlan`: train afresh, resume, or skip it, and why."""

    dataset_uri: str  # the scene's dataset, <root>/<dataset>/<scene id>
    scene_id: str
    field_uri: str
    action: str
    reason: str


@dataclass(frozen=True)
class TrainPlan:
    """What a train job will do (:func:`plan_train_job`), decided before Ray is involved."""

    job_id: str
    datasets: tuple[str, ...]
    out: str  # the first dataset's fields folder (or --out)
    summary_uri: str
    config: Any  # the fields' TrainConfig
    fields: tuple[FieldPlan, ...]

    @property
    def todo(self) -> list[FieldPlan]:
        return [f for f in self.fields if f.action != SKIP]


def decide(seen: FieldSeen, config, overwrite: bool) -> tuple[str, str]:
    """``(action, reason)`` for a field that is as ``seen``, trained with ``config`` (a TrainConfig)."""
    if seen.busy:
        return SKIP, "a live run is training it now"
    if overwrite:
        return TRAIN, "--overwrite: trained afresh; the published field stays until the new one replaces it"
    if seen.staged:
        return RESUME, "continues the interrupted run staged beside it"
    if seen.trained is not None:
        epochs, steps = seen.trained
        if epochs >= config.epochs or (config.max_steps is not None and steps >= config.max_steps):
            return SKIP, "a trained field is already published there"
        return RESUME, f"continues the published field ({epochs:g} epochs) to {config.epochs}"
    if seen.partial:
        return RESUME, "continues the unfinished checkpoint there"
    if seen.unreadable:
        return TRAIN, "the checkpoint there is unreadable: trained afresh"
    return TRAIN, "no field yet"


def observe_field(field_uri: str) -> FieldSeen:
    """Read what is at ``field_uri`` (the marker, manifest and staged progress; a checkpoint without a
    manifest is loaded to see whether its run finished)."""
    from trackref3d.errors import TrackRef3DError
    from trackref3d.field.checkpoint import finished, load_checkpoint
    from trackref3d.field.publish import PUBLISHED as FIELD_PUBLISHED
    from trackref3d.field.publish import FieldPaths, field_state

    state = field_state(field_uri)
    staged = storage.exists(FieldPaths.of(field_uri).staged)
    if state.training:
        return FieldSeen(staged=staged, busy=True)
    if state.status == FIELD_PUBLISHED and state.manifest is not None:
        return FieldSeen((float(state.manifest.get("epochs", 0.0)), int(state.manifest.get("steps", 0))), staged=staged)
    if state.legacy:
        try:
            ckpt = load_checkpoint(field_uri)
        except TrackRef3DError:
            return FieldSeen(staged=staged, unreadable=True)
        if finished(ckpt):
            return FieldSeen((float(ckpt.get("epoch", 0.0)), int(ckpt["step"])), staged=staged)
        return FieldSeen(staged=staged, partial=True)
    return FieldSeen(staged=staged)


def plan_train_job(
    datasets: Sequence[str],
    options: TrainJobConfig,
    found: Sequence[tuple[str, str]],
    seen: Callable[[str], FieldSeen],
    *,
    job_id: str,
    summary_uri: str | None = None,
) -> TrainPlan:
    """The :class:`TrainPlan` for the published scenes ``found`` (``(dataset URI, scene id)``) of
    ``datasets`` (normalised URIs), with ``seen(field URI)`` telling what is at each field's URI."""
    out = storage.normalize(options.out) if options.out else storage.join(datasets[0], FIELDS_DIR)
    config = options.training
    fields = []
    for dataset_uri, sid in found:
        fields_root = out if options.out else storage.join(dataset_uri, FIELDS_DIR)
        uri = storage.join(fields_root, sid, FIELD_FILE)
        action, reason = decide(seen(uri), config, options.overwrite)
        fields.append(FieldPlan(storage.join(dataset_uri, sid), sid, uri, action, reason))
    summary_at = summary_uri or storage.join(out, JOBS_DIR, f"{job_id}.json")
    return TrainPlan(job_id, tuple(datasets), out, summary_at, config, tuple(fields))


def check_datasets(datasets: str | Sequence[str], options: TrainJobConfig) -> list[str]:
    """The normalised dataset URIs of a job; ConfigError for none, a repeated one, or --out with several."""
    uris = [storage.normalize(d) for d in ([datasets] if isinstance(datasets, str) else datasets)]
    if not uris:
        raise ConfigError("--datasets", "no dataset to train on")
    if len(set(uris)) < len(uris):
        raise ConfigError("--datasets", "names the same dataset twice")
    if options.out and len(uris) > 1:
        raise ConfigError("--out", "is for one dataset; with several, each dataset's fields go to <dataset>/_fields")
    return uris


class TrainDriver:
    """Runs a :class:`TrainPlan` on Ray (on the job's driver): one :func:`train_one` task per field to
    train or resume; the summary's snapshot is rewritten as each field finishes."""

    def __init__(
        self, plan: TrainPlan, options: TrainJobConfig, summary: TrainJobSummary, snapshot: Callable[[], None], say: Log
    ):
        self.plan, self.options, self.summary, self.snapshot, self.say = plan, options, summary, snapshot, say
        self.reports = {f.field_uri: r for f, r in zip(plan.fields, summary.fields)}

    def run(self) -> None:
        import ray

        opts = self.options
        task = ray.remote(train_one).options(num_cpus=opts.cpus_per_task, num_gpus=opts.gpus_per_task, max_retries=opts.retries)
        threads = max(1, int(opts.cpus_per_task))
        refs = {}
        for f in self.plan.todo:
            rep = self.reports[f.field_uri]
            refs[task.remote(f.dataset_uri, f.field_uri, self.plan.config, opts.device, threads, f.action == RESUME)] = rep
            rep.status = RUNNING
        self.snapshot()
        while refs:
            ready, _ = ray.wait(list(refs), num_returns=1)
            rep = refs.pop(ready[0])
            try:
                got = ray.get(ready[0])
            except Exception as exc:  # noqa: BLE001 - the scene's own failure
                rep.status, rep.error = FAILED, error_message(exc)
                self.say(f"FAILED {rep.scene_id}: {rep.error}")
            else:
                rep.status, rep.steps, rep.final_loss, rep.seconds = PUBLISHED, got["steps"], got["final_loss"], got["seconds"]
                self.say(trained_line(rep))
            self.snapshot()


def run_train_job(
    datasets: str | Sequence[str],
    options: TrainJobConfig | None = None,
    *,
    ray_address: str | None = None,
    summary_uri: str | None = None,
    log: Log | None = None,
) -> TrainJobSummary:
    """Train a field for every published scene of the dataset(s) at ``datasets`` (``<root>/<dataset>``,
    one URI or several), with ``options`` (a :class:`~trackref3d.pipeline.options.TrainJobConfig`;
    None: the defaults).

    ``options.scenes`` limits it to those scene ids; each field trains with ``options.training``.
    Fields are published at ``<dataset>/_fields/<scene id>/field.pt``, or ``<options.out>/<scene
    id>/field.pt`` (one dataset only); what is done with each is :func:`plan_train_job`'s plan. The
    summary goes to ``summary_uri`` (default ``<out or first dataset's _fields>/_jobs/<job id>.json``),
    also while the job runs (``state`` ``running``, rewritten as each field finishes and every
    :data:`~trackref3d.liveness.HEARTBEAT_S` seconds). Raises ConfigError when there is nothing to
    train; a scene's own failure is reported instead.
    """
    from trackref3d.pipeline.cluster import check_reachable, connect

    options = options or TrainJobConfig()
    say: Log = log or (lambda line: None)
    uris = check_datasets(datasets, options)
    job_id = f"{time.strftime('%Y%m%dT%H%M%S')}-{uuid.uuid4().hex[:6]}"
    plan = plan_train_job(
        uris, options, _published_scenes(uris, options.scenes), observe_field, job_id=job_id, summary_uri=summary_uri
    )
    summary = TrainJobSummary(
        job_id, uris[0] if len(uris) == 1 else ",".join(uris), plan.out, summary_uri=plan.summary_uri, options=as_dict(options)
    )
    for f in plan.fields:
        rep = FieldReport(f.dataset_uri, f.scene_id, f.field_uri, resumed=f.action == RESUME)
        if f.action == SKIP:
            rep.status = SKIPPED
            say(f"skipped {f.scene_id}: {f.reason} ({f.field_uri})")
        elif f.action == RESUME:
            say(f"{f.scene_id}: {f.reason}")
        summary.fields.append(rep)
    t0 = time.perf_counter()
    with LiveSummary(plan.summary_uri, say) as snapshots:

        def snapshot() -> None:
            summary.seconds, summary.state = time.perf_counter() - t0, "running"
            snapshots.running(summary)

        if plan.todo:
            local_cpus = max(os.cpu_count() or 1, math.ceil(options.cpus_per_task))
            with connect(ray_address, num_cpus=local_cpus):
                check_reachable({"--datasets": uris, "--out": [plan.out]}, shared_filesystem=options.shared_filesystem)
                snapshot()
                TrainDriver(plan, options, summary, snapshot, say).run()
        summary.seconds, summary.state = time.perf_counter() - t0, "finished"
        snapshots.finish(summary)
    return summary


def _published_scenes(uris: list[str], scenes: Sequence[str] | None) -> list[tuple[str, str]]:
    """(dataset URI, scene id) of every published scene of ``uris`` (only ``scenes``, when given)."""
    from trackref3d.dataset.store import list_scenes

    found: list[tuple[str, str]] = []
    seen: dict[str, str] = {}
    for uri in uris:
        if not storage.exists(uri):
            raise ConfigError(uri, "does not exist (expected a dataset folder <root>/<dataset>)")
        for sid in list_scenes(uri):
            if scenes and sid not in scenes:
                continue
            if sid in seen:
                raise ConfigError(uri, f"scene {sid!r} is also in {seen[sid]}: train them in separate jobs")
            seen[sid] = uri
            found.append((uri, sid))
    if scenes:
        missing = sorted(set(scenes) - set(seen))
        if missing:
            raise ConfigError(",".join(uris), f"has no published scene(s) {', '.join(missing)}")
    if not found:
        raise ConfigError(",".join(uris), "holds no published scenes to train on")
    return found
