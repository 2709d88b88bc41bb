"""The bulk label job on Ray: perception in actor pools, tracking + consensus per scene as tasks.

:func:`run_label_job` is the driver behind ``trackref3d label-bulk``, ``trackref3d label
--ray-address`` and ``jobs/label_scenes.py``; :class:`~trackref3d.pipeline.options.LabelJobConfig` holds its options. What
runs where:

- ``fit_stage`` (with ``--fit``, a task per scene first, :mod:`~trackref3d.pipeline.fitting`): a
  scene without a 3DGS model is fitted (or its fit is read from the job's cache); the rest of the
  job labels the fitted scene. It requests ``scene_cpus`` CPUs and ``gpus_per_worker`` GPUs.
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
from collections.abc import Sequence
from dataclasses import replace
from typing import Any

from trackref3d import storage
from trackref3d.errors import ConfigError
from trackref3d.options import as_dict
from trackref3d.pipeline.options import LabelJobConfig
from trackref3d.pipeline.summary import JobSummary, LiveSummary, Log, Progress, SceneReport

#: Seconds between the progress snapshots written to the summary URI while a job runs.
LIVE_SUMMARY_EVERY_S = 2.0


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
    from trackref3d.dataset.store import JOBS_DIR, check_name
    from trackref3d.pipeline.cache import cache_root
    from trackref3d.pipeline.cluster import check_reachable, connect
    from trackref3d.pipeline.driver import LabelDriver

    if not scenes:
        raise ConfigError("--scenes", "no scenes to label")
    check_name(config.dataset, "dataset name")
    config = replace(config, out=storage.normalize(config.out))
    job_id = job_id or f"{time.strftime('%Y%m%dT%H%M%S')}-{uuid.uuid4().hex[:6]}"
    summary_uri = summary_uri or storage.join(config.out, config.dataset, JOBS_DIR, f"{job_id}.json")
    say: Log = log or (lambda line: None)
    user_report: Progress = progress or (lambda stage, done, total: None)
    t_job = time.perf_counter()
    local_cpus = max(os.cpu_count() or 1, math.ceil(config.cluster_cpus()))
    backends = {
        "detector": config.detector,
        "segmenter": config.segmenter,
        "captioner": config.captioner,
        "tracker": config.tracker,
        "text_encoder": config.text_encoder,
    }
    live: dict[str, Any] = {"driver": None, "written": 0.0, "ray": {}}

    def summarise(reports: list[SceneReport], state: str) -> JobSummary:
        first, last = live["driver"].perception_span if live["driver"] else (None, None)
        return JobSummary(
            job_id,
            config.dataset,
            config.out,
            reports,
            config.workers,
            backends,
            time.perf_counter() - t_job,
            summary_uri,
            options=as_dict(config),
            perception_seconds=(last - first) if first is not None and last is not None else 0.0,
            ray=live["ray"],
            state=state,
            retries=list(live["driver"].retries) if live["driver"] else [],
        )

    def report(stage: str, done: int, total: int) -> None:
        user_report(stage, done, total)
        # A snapshot for whoever watches the job (the service): every scene's progress so far.
        now = time.perf_counter()
        if live["driver"] is not None and (stage == "scenes" or now - live["written"] >= LIVE_SUMMARY_EVERY_S):
            live["written"] = now
            snapshots.running(summarise(live["driver"].reports(), "running"))

    with LiveSummary(summary_uri, say) as snapshots, connect(ray_address, num_cpus=local_cpus) as cluster:
        check_reachable({"--scenes": list(scenes), "--out": [config.out]}, shared_filesystem=config.shared_filesystem)
        live["ray"] = {"address": cluster["address"], "started_here": cluster["started"]}
        driver = LabelDriver(list(scenes), config, cache_root(config.out, config.dataset) if config.cache else None, report, say)
        live["driver"] = driver
        reports = driver.run()
        summary = summarise(reports, "finished")
        snapshots.finish(summary)
    return summary
