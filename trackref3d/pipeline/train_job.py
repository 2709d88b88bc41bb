"""The bulk training job on Ray: one referring field per published scene of a dataset, as parallel tasks.

:func:`run_train_job` is behind ``trackref3d train-bulk`` and ``jobs/train_fields.py``. Each
published scene ``<datasets>/<scene id>`` becomes a Ray task (``cpus_per_task`` CPUs, torch
limited to as many threads, ``gpus_per_task`` GPUs when configured) running
:func:`~trackref3d.field.train_field`; its checkpoint goes to ``<out>/<scene id>/field.pt``
(``out`` defaults to ``<datasets>/_fields``, beside the scenes, which readers of the dataset
ignore). A field already trained for ``config.epochs`` (or ``config.max_steps``) is kept unless
``overwrite``; an interrupted one (fewer) is resumed from its last epoch; a scene whose training fails is
reported and the others go on. Tasks whose worker dies are retried ``retries`` times.
"""

from __future__ import annotations

import math
import os
import time
import uuid
from collections.abc import Sequence
from dataclasses import dataclass, field

from trackref3d import storage
from trackref3d.dataset.store import FIELD_FILE, FIELDS_DIR, JOBS_DIR
from trackref3d.errors import ConfigError
from trackref3d.pipeline.options import TrainJobConfig, as_dict
from trackref3d.pipeline.summary import FAILED, PUBLISHED, RUNNING, SKIPPED, Log, error_message, write_snapshot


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


def _trained(field_uri: str) -> tuple[float, int] | None:
    """``(epochs, steps)`` a checkpoint has trained; None when it cannot be read (it is then trained afresh)."""
    from trackref3d.errors import TrackRef3DError
    from trackref3d.field.checkpoint import load_checkpoint

    try:
        state = load_checkpoint(field_uri)
    except TrackRef3DError:
        return None
    return float(state.get("epoch", 0.0)), int(state.get("step", 0))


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

    ``options.scenes`` limits it to those scene ids; each field trains with ``options.train_config()``.
    Fields go to ``<dataset>/_fields/<scene id>/field.pt``, or ``<options.out>/<scene id>/field.pt``
    (one dataset only). The summary goes to ``summary_uri`` (default ``<out or first dataset's
    _fields>/_jobs/<job id>.json``), also while the job runs (``state`` ``running``, rewritten as each
    field finishes). Raises ConfigError when there is nothing to train; a scene's own failure is
    reported instead.
    """
    from trackref3d.pipeline.cluster import check_reachable, connect

    options = options or TrainJobConfig()
    out, scenes, overwrite = options.out, options.scenes, options.overwrite
    say: Log = log or (lambda line: None)
    uris = [storage.normalize(d) for d in ([datasets] if isinstance(datasets, str) else datasets)]
    if not uris:
        raise ConfigError("--datasets", "no dataset to train on")
    if len(set(uris)) < len(uris):
        raise ConfigError("--datasets", "names the same dataset twice")
    if out and len(uris) > 1:
        raise ConfigError("--out", "is for one dataset; with several, each dataset's fields go to <dataset>/_fields")
    found = _published_scenes(uris, scenes)
    config = options.train_config()
    job_id = f"{time.strftime('%Y%m%dT%H%M%S')}-{uuid.uuid4().hex[:6]}"
    first_out = storage.normalize(out) if out else storage.join(uris[0], FIELDS_DIR)
    summary_at = summary_uri or storage.join(first_out, JOBS_DIR, f"{job_id}.json")
    summary = TrainJobSummary(
        job_id,
        uris[0] if len(uris) == 1 else ",".join(uris),
        first_out,
        summary_uri=summary_at,
        options=as_dict(options),
    )
    t0 = time.perf_counter()
    todo = []
    for dataset_uri, sid in found:
        fields_root = first_out if out else storage.join(dataset_uri, FIELDS_DIR)
        rep = FieldReport(storage.join(dataset_uri, sid), sid, storage.join(fields_root, sid, FIELD_FILE))
        summary.fields.append(rep)
        if storage.exists(rep.field_uri) and not overwrite:
            done = _trained(rep.field_uri)
            capped = config.max_steps is not None and done is not None and done[1] >= config.max_steps
            if done is not None and (done[0] >= config.epochs or capped):
                rep.status = SKIPPED
                say(f"skipped {sid}: a trained field is already at {rep.field_uri}")
                continue
            rep.resumed = done is not None  # an interrupted run's checkpoint: continue it
            if done is None:
                say(f"{sid}: the checkpoint at {rep.field_uri} is unreadable; training afresh")
        todo.append(rep)

    def snapshot(state: str) -> None:
        summary.seconds, summary.state = time.perf_counter() - t0, state
        if state == "finished":
            storage.write_json(summary_at, summary.to_dict())
        else:
            write_snapshot(summary_at, summary, say)

    if todo:
        local_cpus = max(os.cpu_count() or 1, math.ceil(options.cpus_per_task))
        with connect(ray_address, num_cpus=local_cpus):
            import ray

            check_reachable({"--datasets": uris, "--out": [first_out]}, shared_filesystem=options.shared_filesystem)
            snapshot("running")

            task = ray.remote(train_one).options(
                num_cpus=options.cpus_per_task, num_gpus=options.gpus_per_task, max_retries=options.retries
            )
            threads = max(1, int(options.cpus_per_task))
            refs = {}
            for rep in todo:
                if not rep.resumed and storage.exists(rep.field_uri):
                    storage.remove(rep.field_uri)  # train afresh, do not resume an older field
                refs[task.remote(rep.dataset_uri, rep.field_uri, config, options.device, threads, rep.resumed)] = rep
                rep.status = RUNNING
            snapshot("running")
            while refs:
                ready, _ = ray.wait(list(refs), num_returns=1)
                rep = refs.pop(ready[0])
                try:
                    got = ray.get(ready[0])
                except Exception as exc:  # noqa: BLE001 - the scene's own failure
                    rep.status, rep.error = FAILED, error_message(exc)
                    say(f"FAILED {rep.scene_id}: {rep.error}")
                else:
                    rep.status, rep.steps, rep.final_loss, rep.seconds = (
                        PUBLISHED,
                        got["steps"],
                        got["final_loss"],
                        got["seconds"],
                    )
                    say(trained_line(rep))
                snapshot("running")
    snapshot("finished")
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
