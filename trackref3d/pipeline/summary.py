"""What a bulk job reports: per scene its status, counts and timings; for the job, totals.

:class:`SceneReport` and :class:`JobSummary` are plain records; ``to_dict`` gives the JSON the
job writes (``<out>/<dataset>/_jobs/<job id>.json`` by default) and the service reads.
:func:`error_message`, :func:`write_snapshot` and :class:`LiveSummary` are what the label and the
train job share to report failures and progress; a snapshot names its driver (host, pid, heartbeat),
so :func:`observed_state` reads one whose driver died as ``lost``, not ``running``.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

from trackref3d import storage
from trackref3d.liveness import HEARTBEAT_S, is_alive, owner

#: A scene's possible outcomes.
PUBLISHED, FAILED, SKIPPED = "published", "failed", "skipped"
#: A train job's field while its task runs.
RUNNING = "running"
#: A job summary's state when its snapshot says ``running`` but its driver is gone (:func:`observed_state`).
LOST = "lost"
Log = Callable[[str], None]
#: ``progress(stage, done, total)``: ``stage`` is ``views`` or ``scenes``.
Progress = Callable[[str, int, int], None]


def error_message(exc: BaseException) -> str:
    """The message of an exception from a Ray call, unwrapped from RayTaskError: its last line, at
    most 500 characters (the exception's class name when it has no message)."""
    cause = getattr(exc, "cause", None)
    if isinstance(cause, BaseException):
        exc = cause
    text = str(exc).strip().splitlines()
    return (text[-1] if text else type(exc).__name__)[:500]


def write_snapshot(uri: str, summary: Any, log: Log) -> None:
    """Write a running job's summary (anything with ``to_dict()``, or a dict) to ``uri``; a failed
    write is logged, never fatal (the job's final summary is written with :func:`storage.write_json`,
    whose failure is)."""
    try:
        storage.write_json(uri, summary if isinstance(summary, dict) else summary.to_dict())
    except Exception as exc:  # noqa: BLE001 - progress reporting must not fail the job
        log(f"warning: could not write the progress snapshot to {uri}: {exc}")


def observed_state(summary: dict) -> str:
    """A job summary's ``state`` as its reader should take it: ``lost`` for a ``running`` snapshot whose
    driver is gone (:func:`trackref3d.liveness.is_alive` on its ``driver`` record), else as written.
    A running snapshot without a driver record (written before snapshots carried one) stays ``running``."""
    state = str(summary.get("state", "finished"))
    if state == "running" and "driver" in summary and not is_alive(summary["driver"]):
        return LOST
    return state


class LiveSummary:
    """A job's summary at ``uri`` while the job runs: :meth:`running` writes a snapshot (state
    ``running``, with the driver's :func:`~trackref3d.liveness.owner` record), a thread rewrites the
    last one with a fresh heartbeat every ``every`` seconds, and :meth:`finish` stops it and writes
    the final summary (whose failure is fatal). Use as a context manager around the job's run."""

    def __init__(self, uri: str, log: Log, every: float = HEARTBEAT_S):
        self.uri, self.log, self.every = uri, log, every
        self._last: dict | None = None
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._beat, name="trackref3d-summary-heartbeat", daemon=True)

    def __enter__(self) -> LiveSummary:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(timeout=self.every + 5)

    def running(self, summary: Any) -> None:
        """Write ``summary`` (with ``to_dict()``) as the running snapshot."""
        snapshot = {**summary.to_dict(), "state": "running"}
        with self._lock:
            if self._stop.is_set():
                return
            self._last = snapshot
            write_snapshot(self.uri, {**snapshot, "driver": owner()}, self.log)

    def finish(self, summary: Any) -> None:
        """Stop the heartbeat and write the final ``summary``."""
        with self._lock:
            self._stop.set()
            storage.write_json(self.uri, summary.to_dict())

    def _beat(self) -> None:
        while not self._stop.wait(self.every):
            with self._lock:
                if self._last is not None and not self._stop.is_set():
                    write_snapshot(self.uri, {**self._last, "driver": owner()}, self.log)


@dataclass
class SceneReport:
    """The outcome of one scene of a job.

    Attributes:
        uri: the scene as given.
        status: ``published``, ``failed`` or ``skipped`` (already published, not overwritten).
        scene_id: the scene's id (None when it could not even be read).
        dataset_uri: where it was published (or already was).
        error: for a failed scene, what went wrong (the file and the problem).
        views: views with images.
        computed: views whose perception ran in this job.
        cached: views whose perception came from the cache.
        supports_computed: views whose Gaussian supports were computed in this job (by the perception
            workers or the finishing task).
        supports_cached: views whose supports came from the cache (computed by an earlier run).
        supports_in_finish: of ``supports_computed``, those the finishing task computed itself (views
            without a cache entry: every view with ``--no-cache``).
        quarantined: views left out after repeated failures, by id with the error.
        fit: with ``--fit``, what the fit stage did (:func:`~trackref3d.pipeline.fitting.fit_stage`):
            None before it ran, ``{"fitted": False}`` for a scene labelled with its own model, else
            the fit's record (``cached``: an earlier job's fit was reused).
        counts: the dataset's counts (masks, tracks, labels, descriptions) when published.
        timings: seconds: ``prepare`` (read + hash), ``perception`` (first view submitted to last view
            done), ``finish`` (tracking, consensus, descriptions, publish), ``total``.
    """

    uri: str
    status: str = "pending"
    scene_id: str | None = None
    dataset_uri: str | None = None
    error: str | None = None
    views: int = 0
    computed: int = 0
    cached: int = 0
    supports_computed: int = 0
    supports_cached: int = 0
    supports_in_finish: int = 0
    quarantined: dict[str, str] = field(default_factory=dict)
    fit: dict | None = None
    counts: dict = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class JobSummary:
    """A bulk label job's result: one :class:`SceneReport` per scene, in the order given.

    ``seconds`` is the whole job (connecting, loading models, every scene); ``perception_seconds``
    the span from the first perception call sent to the last one answered, over all scenes: the
    pools' throughput is ``computed / perception_seconds`` (``totals()["perception_views_per_second"]``).
    """

    job_id: str
    dataset: str
    out: str
    scenes: list[SceneReport]
    workers: int
    backends: dict
    seconds: float = 0.0
    summary_uri: str | None = None
    perception_seconds: float = 0.0
    ray: dict = field(default_factory=dict)  # the cluster's GCS address, and whether this job started it
    #: ``running`` for the snapshots written while the job runs, ``finished`` for the last one.
    state: str = "finished"
    #: The job's options record (:func:`trackref3d.pipeline.options.as_dict`): what ran, as it was asked for.
    options: dict = field(default_factory=dict)
    #: What went wrong and was recovered, in order (:attr:`~trackref3d.pipeline.driver.LabelDriver.retries`).
    retries: list[dict] = field(default_factory=list)

    def by_status(self, status: str) -> list[SceneReport]:
        return [s for s in self.scenes if s.status == status]

    @property
    def ok(self) -> bool:
        """True when no scene failed."""
        return not self.by_status(FAILED)

    def totals(self) -> dict:
        views = sum(s.views for s in self.scenes)
        computed = sum(s.computed for s in self.scenes)
        return {
            "scenes": len(self.scenes),
            **{status: len(self.by_status(status)) for status in (PUBLISHED, FAILED, SKIPPED)},
            "views": views,
            "computed": computed,
            "cached": sum(s.cached for s in self.scenes),
            "quarantined": sum(len(s.quarantined) for s in self.scenes),
            "supports_computed": sum(s.supports_computed for s in self.scenes),
            "supports_cached": sum(s.supports_cached for s in self.scenes),
            "fitted": sum(1 for s in self.scenes if s.fit and s.fit.get("fitted") and not s.fit.get("cached")),
            "fit_cached": sum(1 for s in self.scenes if s.fit and s.fit.get("fitted") and s.fit.get("cached")),
            "views_per_second": computed / self.seconds if self.seconds > 0 else 0.0,
            "perception_seconds": self.perception_seconds,
            "perception_views_per_second": computed / self.perception_seconds if self.perception_seconds > 0 else 0.0,
        }

    def to_dict(self) -> dict:
        return {
            "job_id": self.job_id,
            "state": self.state,
            "dataset": self.dataset,
            "out": self.out,
            "workers": self.workers,
            "backends": self.backends,
            "seconds": self.seconds,
            "ray": self.ray,
            "options": self.options,
            "totals": self.totals(),
            "retries": self.retries,
            "scenes": [s.to_dict() for s in self.scenes],
        }
