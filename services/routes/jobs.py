"""``/v1/jobs``: submit label and train jobs, list and read them, their logs, cancel them.

A job is visible to a token that may read its primary output (the label job's dataset, the train
job's fields, the export job's output); cancelling needs write access there. Export jobs are made
by ``POST /v1/datasets/{name}/{scene}/export``.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Body, Header, Query, Response
from fastapi.responses import PlainTextResponse

from services import models
from services.auth import ApiError, Caller
from services.deps import RunnerDep, StoreDep, Who
from services.errors import ERRORS, ERRORS_AS_JSON
from services.jobs import plan_job, request_hash
from services.store import FINAL, DatasetNameTaken, IdempotencyConflict, JobRecord, Store

router = APIRouter(tags=["jobs"])


def primary_uri(job: JobRecord) -> str:
    """The output that decides who sees the job: a label job's dataset, a train job's fields, an export's output."""
    if job.kind == "export":
        return job.outputs["export_uri"]
    return job.outputs["dataset"]["uri"] if job.kind == "label" else job.outputs["fields_uri"]


def visible_job(store: Store, who: Caller, job_id: str) -> JobRecord:
    """The job, if ``who`` may read its primary output (404 otherwise, as for a job that does not exist)."""
    job = store.get_job(job_id)
    if job is None or not who.can(primary_uri(job)):
        raise ApiError(404, "not_found", f"no job {job_id!r}")
    return job


def job_out(job: JobRecord) -> dict:
    """The API's ``Job``."""
    return {
        "id": job.id,
        "kind": job.kind,
        "state": job.state,
        "created_at": job.created_at,
        "updated_at": job.updated_at,
        "started_at": job.started_at,
        "finished_at": job.finished_at,
        "idempotency_key": job.idempotency_key,
        "inputs": job.inputs,
        "config": job.config,
        "outputs": job.outputs,
        "error": job.error,
        "progress": job.progress or {},
    }


@router.post(
    "/v1/jobs",
    response_model=models.Job,
    status_code=201,
    responses={
        200: {"model": models.Job, "description": "The job this idempotency key already made."},
        409: {"model": models.ErrorBody},
        **ERRORS,
    },
)
def submit_job(
    who: Who,
    store: StoreDep,
    response: Response,
    request: Annotated[models.JobRequest, Body()],
    idempotency_key: Annotated[str | None, Header(max_length=200, description="Same as the body's idempotency_key.")] = None,
):
    """Queue a label or train job. With an idempotency key (header or body) a retried submission
    returns the job the first one made (200) instead of making another."""
    key = request.idempotency_key or idempotency_key
    if request.idempotency_key and idempotency_key and request.idempotency_key != idempotency_key:
        raise ApiError(400, "bad_request", "the Idempotency-Key header and the body's idempotency_key differ")
    if key is not None:  # a retry is answered from the record, whatever changed since
        existing = store.job_for_key(who.token.id, key)
        if existing is not None:
            if existing.request_sha256 != request_hash(request):
                raise ApiError(
                    409,
                    "idempotency_conflict",
                    f"idempotency key {key!r} was used for job {existing.id} with a different request",
                )
            response.status_code = 200
            return job_out(existing)
    plan = plan_job(request, who, store.datasets(), key)
    try:
        for name, uri in plan.datasets.items():
            store.register_dataset(name, uri, who.token.id)
        job, created = store.create_job(plan.job)
    except DatasetNameTaken as exc:
        raise ApiError(409, "dataset_name_taken", f"dataset name {exc.name!r} is already the dataset at {exc.uri}") from None
    except IdempotencyConflict as exc:
        raise ApiError(
            409, "idempotency_conflict", f"idempotency key {key!r} was used for job {exc.job_id} with a different request"
        ) from None
    response.status_code = 201 if created else 200
    return job_out(job)


@router.get("/v1/jobs", response_model=models.JobList, responses=ERRORS)
def list_jobs(who: Who, store: StoreDep, q: Annotated[models.JobsQuery, Query()]):
    """The jobs whose outputs the token may read, newest first."""
    jobs = [j for j in store.list_jobs([q.state] if q.state else None) if who.can(primary_uri(j))]
    return {"jobs": [job_out(j) for j in jobs[q.offset : q.offset + q.limit]], "total": len(jobs)}


@router.get("/v1/jobs/{job_id}", response_model=models.Job, responses=ERRORS)
def get_job(who: Who, store: StoreDep, job_id: str):
    """A job: state, progress per scene, errors, outputs."""
    return job_out(visible_job(store, who, job_id))


@router.get(
    "/v1/jobs/{job_id}/logs", response_class=PlainTextResponse, responses={200: {"content": {"text/plain": {}}}, **ERRORS_AS_JSON}
)
def job_logs(who: Who, store: StoreDep, runner: RunnerDep, job_id: str, q: Annotated[models.LogsQuery, Query()]):
    """The last ``tail`` lines of the job's log (empty while it is queued)."""
    return PlainTextResponse(runner.logs(visible_job(store, who, job_id), q.tail))


@router.post("/v1/jobs/{job_id}/cancel", response_model=models.Job, responses={409: {"model": models.ErrorBody}, **ERRORS})
def cancel_job(who: Who, store: StoreDep, runner: RunnerDep, job_id: str):
    """Cancel a queued job, or stop a running one (views done so far stay in the cache)."""
    job = visible_job(store, who, job_id)
    who.require(primary_uri(job), f"job {job_id}", write=True)
    if job.state in FINAL:
        raise ApiError(409, "job_final", f"job {job_id} is already {job.state}")
    runner.cancel(job)
    cancelled = store.get_job(job_id)
    if cancelled is None:  # the store never deletes a job
        raise RuntimeError(f"job {job_id} is no longer in the store")
    return job_out(cancelled)
