"""The bulk label job on Ray: perception in actor pools, tracking + consensus per scene as tasks.

:func:`run_label_job` is the driver behind ``trackref3d label-bulk``, ``trackref3d label
--ray-address`` and ``jobs/label_scenes.py``; :class:`LabelJobConfig` holds its parameters. What
runs where:

- ``prepare_scene`` (a task per scene, :mod:`~trackref3d.pipeline.scene_tasks`): read the scene,
  hash it, fingerprint the backends, read the cache. Its Scene stays in the object store for the
  scene's last task.
- Perception pools: ``workers`` :class:`~.stages.DetectStage` actors, as many
  :class:`~.stages.SegmentStage` actors (when a segmenter is given) and as many
  :class:`~.stages.CaptionStage` actors (when a captioner is given), each with ``cpus_per_worker``
  CPUs and ``gpus_per_worker`` (fractional) GPUs, each loading its model once. Chunks of every
  scene stream through the same pools; each actor holds at most two calls so none idles
  (the scheduling: :class:`~trackref3d.pipeline.driver.LabelDriver`).
- ``finish_scene`` (a task per scene, submitted as soon as the scene's last chunk is done):
  :func:`~trackref3d.pipeline.local.label_detections` (tracking, consensus; keyframe captioning goes back
  to the captioner pool) and the atomic publish of the dataset.

Failures: actors restart (``actor_restarts``) and Ray retries the call that was running; a chunk that
raises is split into single views, and a view is tried ``retries`` more times before it is
quarantined. A scene publishes with its quarantined views listed in the manifest, unless more than
``max_failed_views`` failed; a scene that fails (unreadable poses, too many bad views, nothing
detected) is reported and the others go on.
"""

from __future__ import annotations

import math
import os
import time
import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import Any

from trackref3d import storage
from trackref3d.errors import ConfigError
from trackref3d.pipeline.summary import JobSummary, Log, SceneReport, write_snapshot

#: Seconds between the progress snapshots written to the summary URI while a job runs.
LIVE_SUMMARY_EVERY_S = 2.0
#: ``progress(stage, done, total)``: ``stage`` is ``views`` or ``scenes``.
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
    from trackref3d.pipeline.driver import LabelDriver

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
            write_snapshot(summary_uri, summarise(live["driver"].reports(), "running"), say)

    with connect(ray_address, num_cpus=local_cpus) as cluster:
        live["ray"] = {"address": cluster["address"], "started_here": cluster["started"]}
        driver = LabelDriver(list(scenes), config, cache_root(config.out, config.dataset) if config.cache else None, report, say)
        live["driver"] = driver
        reports = driver.run()
    summary = summarise(reports, "finished")
    storage.write_json(summary_uri, summary.to_dict())
    return summary
