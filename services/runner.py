"""The service's side of Ray: submit queued jobs through the Jobs API, follow them, cancel them.

One background thread (:meth:`Runner.run`) does, every ``poll_interval`` seconds:

1. submit the oldest ``queued`` jobs while fewer than ``max_running_jobs`` are submitted or running
   (Ray's ``submission_id`` is the job's id, so a submission retried after a crash cannot start a
   second Ray job);
2. ask Ray about every submitted or running job, copy the progress snapshot the job writes to its
   summary URI, and record the final state (with the failed scenes, or the job's last error line).

The API threads only read records, and cancel through :meth:`Runner.cancel`.
"""

from __future__ import annotations

import logging
import sys
import threading

from services.jobs import entrypoint, failure_of, progress_of
from services.settings import ServiceSettings
from services.store import CANCELLED, FAILED, QUEUED, RUNNING, SUBMITTED, SUCCEEDED, JobRecord, Store, now
from trackref3d import storage

log = logging.getLogger("trackref3d.service")
_RAY_STATES = {"PENDING": SUBMITTED, "RUNNING": RUNNING, "SUCCEEDED": SUCCEEDED, "FAILED": FAILED, "STOPPED": CANCELLED}


class RayUnavailable(Exception):
    pass


class Runner:
    """Moves jobs from ``queued`` through Ray to a final state (see the module docstring)."""

    def __init__(self, store: Store, settings: ServiceSettings, *, python: str | None = None):
        self.store, self.settings = store, settings
        self.python = python or settings.job_python or sys.executable
        self._client = None
        self._client_lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.last_error: str | None = None  # the last failure to reach Ray, for /v1/health

    # -- Ray client

    def client(self):
        """A JobSubmissionClient for ``settings.ray_dashboard`` (made on first use, remade after a failure)."""
        with self._client_lock:
            if self._client is None:
                if not self.settings.ray_dashboard:
                    raise RayUnavailable("the service has no Ray cluster (start it with --ray-dashboard URL)")
                from ray.job_submission import JobSubmissionClient

                try:
                    self._client = JobSubmissionClient(self.settings.ray_dashboard)
                except Exception as exc:  # noqa: BLE001 - refused, timed out, wrong version
                    raise RayUnavailable(f"Ray's Jobs API at {self.settings.ray_dashboard} does not answer: {exc}") from None
            return self._client

    def _drop_client(self, exc: BaseException) -> None:
        self.last_error = f"{type(exc).__name__}: {exc}"
        with self._client_lock:
            self._client = None

    # -- the loop

    def start(self) -> None:
        self._thread = threading.Thread(target=self.run, name="trackref3d-runner", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 10.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)

    def run(self) -> None:
        while not self._stop.is_set():
            try:
                self.tick()
            except Exception:  # noqa: BLE001 - keep following jobs whatever one tick hit
                log.exception("runner tick failed")
            self._stop.wait(self.settings.poll_interval)

    def tick(self) -> None:
        """One pass: follow the active jobs, then submit queued ones into the free slots."""
        for job in self.store.list_jobs([SUBMITTED, RUNNING]):
            self.follow(job)
        free = self.settings.max_running_jobs - self.store.count_jobs(SUBMITTED, RUNNING)
        if free <= 0:
            return
        for job in self.store.list_jobs([QUEUED], oldest_first=True, limit=free):
            if not self.submit(job):
                break

    def submit(self, job: JobRecord) -> bool:
        """Hand ``job`` to Ray; False when Ray cannot be reached (the job stays queued)."""
        try:
            client = self.client()
            env = {"OMP_NUM_THREADS": "1", **dict(self.settings.job_env)}
            try:
                client.submit_job(
                    entrypoint=entrypoint(job, self.python),
                    submission_id=job.id,
                    runtime_env={"env_vars": env},
                    metadata={"trackref3d_job": job.id, "kind": job.kind},
                )
            except RuntimeError as exc:
                if "already exists" not in str(exc):
                    raise
        except RayUnavailable as exc:
            self.last_error = str(exc)
            return False
        except Exception as exc:  # noqa: BLE001 - the Jobs API refused or failed
            self._drop_client(exc)
            log.warning("submitting %s failed: %s", job.id, exc)
            return False
        self.last_error = None
        # Only a queued job moves on: a cancel that came meanwhile wins (and the Ray job is stopped).
        if not self.store.update_job(job.id, only_if=[QUEUED], state=SUBMITTED, ray_submission_id=job.id):
            self._stop_ray_job(job.id)
        return True

    def follow(self, job: JobRecord) -> None:
        """Update ``job`` from Ray and from the summary its Ray job writes."""
        try:
            info = self.client().get_job_info(job.id)
        except RayUnavailable as exc:
            self.last_error = str(exc)
            return
        except Exception as exc:  # noqa: BLE001
            if "does not exist" in str(exc) or "404" in str(exc):
                self.store.update_job(
                    job.id,
                    only_if=[SUBMITTED, RUNNING],
                    state=FAILED,
                    finished_at=now(),
                    progress=_lost(job.progress),
                    error="Ray no longer knows this job (was the Ray cluster restarted?); "
                    "submit it again: finished views are taken from the cache",
                )
            else:
                self._drop_client(exc)
            return
        state = _RAY_STATES.get(str(getattr(info.status, "value", info.status)), RUNNING)
        summary = self._summary(job)
        values: dict = {}
        if summary is not None:
            values["progress"] = progress_of(summary)
        if state in (RUNNING, SUCCEEDED, FAILED, CANCELLED) and job.started_at is None:
            values["started_at"] = now()
        if state in (SUCCEEDED, FAILED, CANCELLED):
            values["finished_at"] = now()
            values["progress"] = _settled(values.get("progress") or job.progress, state)
            if state == FAILED:
                values["error"] = failure_of(summary) or self._last_error_line(job.id) or info.message or "the Ray job failed"
        if state != job.state or values:
            self.store.update_job(job.id, only_if=[SUBMITTED, RUNNING], state=state, **values)

    def _summary(self, job: JobRecord) -> dict | None:
        uri = job.outputs.get("summary_uri")
        try:
            return storage.read_json(uri) if uri and storage.exists(uri) else None
        except Exception:  # noqa: BLE001 - mid-write or unreadable: next tick
            return None

    def _last_error_line(self, job_id: str) -> str | None:
        try:
            lines = self.client().get_job_logs(job_id).splitlines()
        except Exception:  # noqa: BLE001
            return None
        errors = [ln for ln in lines if ln.startswith("error:")]
        return errors[-1][len("error:") :].strip() if errors else (lines[-1].strip() if lines else None)

    # -- the API's calls

    def cancel(self, job: JobRecord) -> None:
        """Cancel ``job``: a queued one at once; a submitted or running one by stopping its Ray job."""
        if self.store.update_job(job.id, only_if=[QUEUED], state=CANCELLED, finished_at=now()):
            return
        if job.state in (SUBMITTED, RUNNING):
            self._stop_ray_job(job.id)
            self.store.update_job(
                job.id,
                only_if=[SUBMITTED, RUNNING],
                state=CANCELLED,
                finished_at=now(),
                error="cancelled by request",
                progress=_settled(job.progress, CANCELLED),
            )

    def _stop_ray_job(self, job_id: str) -> None:
        try:
            self.client().stop_job(job_id)
        except Exception as exc:  # noqa: BLE001 - already finished, or Ray gone
            log.warning("stopping Ray job %s: %s", job_id, exc)

    def logs(self, job: JobRecord, tail: int) -> str:
        """The last ``tail`` lines of the job's driver log ('' before it was submitted)."""
        if job.ray_submission_id is None:
            return ""
        try:
            text = self.client().get_job_logs(job.id)
        except Exception as exc:  # noqa: BLE001
            from services.auth import ApiError

            raise ApiError(503, "ray_unavailable", f"cannot read the logs of {job.id} from Ray: {exc}") from None
        lines = text.splitlines()
        return "\n".join(lines[-tail:]) + ("\n" if lines else "")


def _settled(progress: dict | None, state: str) -> dict | None:
    """A final job's progress: scenes it left pending or running are ``cancelled`` / ``failed``
    (a stopped or crashed job writes no last summary to say so)."""
    if not progress or state == SUCCEEDED:
        return progress
    ended = "cancelled" if state == CANCELLED else "failed"
    scenes = [s | {"status": ended} if s.get("status") in ("pending", "running") else s for s in progress.get("scenes", [])]
    return {**progress, "scenes": scenes}


def _lost(progress: dict | None) -> dict | None:
    """The progress of a job whose driver is gone with Ray itself: its unfinished scenes are ``lost``."""
    if not progress:
        return progress
    scenes = [s | {"status": "lost"} if s.get("status") in ("pending", "running") else s for s in progress.get("scenes", [])]
    return {**progress, "state": "lost", "scenes": scenes}
