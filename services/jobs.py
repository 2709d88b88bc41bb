"""From an API request to a job record, and from a job record to the Ray job's command line.

:func:`plan_job` checks every URI against the caller's grants, every backend spec against the
registry, a train job's options against its record, and decides the job's outputs (the dataset, the
summary the job writes while it runs); :func:`plan_export` does the same for an export of a
published scene. :func:`entrypoint` is the shell command Ray runs: ``python -m trackref3d.cli
label-bulk ...``, ``train-bulk ...`` or ``dataset export ...``, every argument quoted.
:func:`progress_of` reads a job's summary snapshot.
"""

from __future__ import annotations

import hashlib
import json
import secrets
import shlex
import time
from dataclasses import dataclass

from services.auth import ApiError, Caller
from services.models import ExportRequest, LabelJobRequest, TrainJobRequest
from services.store import QUEUED, JobRecord, now
from trackref3d import storage
from trackref3d.dataset.store import FIELDS_DIR, JOBS_DIR
from trackref3d.errors import ConfigError, TrackRef3DError
from trackref3d.options import as_dict, from_dict
from trackref3d.pipeline.options import TrainJobConfig
from trackref3d.pipeline.summary import LOST, observed_state

#: Backends whose spec path is the caller's data (checked against its grants), not a model folder.
DATA_BACKENDS = ("simulated", "precomputed")


def new_job_id() -> str:
    return f"job-{time.strftime('%Y%m%d-%H%M%S', time.gmtime())}-{secrets.token_hex(4)}"


def request_hash(request: LabelJobRequest | TrainJobRequest | ExportRequest) -> str:
    """What an idempotency key is bound to: the request without its key, canonical JSON."""
    body = request.model_dump(mode="json", exclude={"idempotency_key"})
    return hashlib.sha256(json.dumps(body, sort_keys=True).encode()).hexdigest()


@dataclass
class Plan:
    """A checked job: its record, and the datasets (name -> URI) it makes or reads."""

    job: JobRecord
    datasets: dict[str, str]


def _check_spec(spec: str | None, kind: str, where: str, caller: Caller) -> None:
    from trackref3d.perception.registry import known, parse_spec

    if spec is None:
        return
    try:
        parsed = parse_spec(spec)
    except ConfigError as exc:
        raise ApiError(400, "bad_spec", f"{where}: {exc}") from None
    names = known(kind)
    if parsed.name not in names:
        raise ApiError(400, "bad_spec", f"{where}: unknown {kind} {parsed.name!r} (known: {', '.join(names)})")
    if parsed.name in DATA_BACKENDS and parsed.path:
        caller.require(parsed.path, f"{where} path")


def _settled(record: type, config: dict) -> dict:
    """``config`` as the job's record holds it (a bound given as 0 is null); a 400 for what the
    record refuses beyond the request's schema (``ratio_floor`` above ``ratio_start``)."""
    try:
        return as_dict(from_dict(record, config))
    except ConfigError as exc:
        raise ApiError(400, "bad_request", f"config: {exc}") from None


def plan_job(request: LabelJobRequest | TrainJobRequest, caller: Caller, registered: dict[str, str], key: str | None) -> Plan:
    """Check ``request`` for ``caller`` and build its record (state ``queued``).

    ``registered`` maps the service's dataset names to URIs: a label job's dataset takes its
    ``dataset`` name unless its URI already has a name; a name taken by another URI is a 409.
    """
    job_id, stamp = new_job_id(), now()
    by_uri = {uri: name for name, uri in registered.items()}
    if isinstance(request, LabelJobRequest):
        inputs = [caller.require(uri, f"inputs[{i}]") for i, uri in enumerate(request.inputs)]
        _exist(inputs, "a scene, a scene-list file or a prefix of scenes")
        c = request.config
        out = caller.require(c.out, "config.out", write=True)
        for kind, spec, where in (
            ("detector", c.detector, "config.detector"),
            ("segmenter", c.segmenter, "config.segmenter"),
            ("captioner", c.captioner, "config.captioner"),
            ("text_encoder", c.text_encoder, "config.text_encoder"),
        ):
            _check_spec(spec, kind, where, caller)
        dataset_uri = storage.join(out, c.dataset)
        name = by_uri.get(dataset_uri, c.dataset)
        _name_free(name, dataset_uri, registered)
        config = c.model_dump(mode="json") | {"out": out}
        outputs = {
            "dataset": {"name": name, "uri": dataset_uri},
            "summary_uri": storage.join(dataset_uri, JOBS_DIR, f"{job_id}.json"),
            "fields_uri": None,
        }
        datasets = {name: dataset_uri}
    else:
        inputs, datasets = [], {}
        for i, uri in enumerate(request.inputs):
            canonical = caller.require(uri, f"inputs[{i}]", write=True)  # fields are written inside the dataset
            if canonical in inputs:
                raise ApiError(400, "bad_request", f"inputs[{i}]: {canonical} is listed twice")
            inputs.append(canonical)
            name = by_uri.get(canonical, storage.basename(canonical))
            _name_free(name, canonical, registered)
            datasets[name] = canonical
        _exist(inputs, "a dataset folder <root>/<dataset>")
        _check_spec(request.config.text_encoder, "text_encoder", "config.text_encoder", caller)
        config = request.config.model_dump(mode="json")
        if request.config.out is not None:
            if len(inputs) > 1:
                raise ApiError(
                    400,
                    "bad_request",
                    "config.out is for one dataset; with several, each dataset's fields go to <dataset>/_fields",
                )
            config["out"] = caller.require(request.config.out, "config.out", write=True)
        config = _settled(TrainJobConfig, config)
        fields_uri = config["out"] or storage.join(inputs[0], FIELDS_DIR)
        outputs = {"dataset": None, "summary_uri": storage.join(fields_uri, JOBS_DIR, f"{job_id}.json"), "fields_uri": fields_uri}
    job = JobRecord(
        id=job_id,
        token_id=caller.token.id,
        kind=request.kind,
        state=QUEUED,
        inputs=inputs,
        config=config,
        outputs=outputs,
        created_at=stamp,
        updated_at=stamp,
        idempotency_key=key,
        request_sha256=request_hash(request),
        progress={"views_done": 0, "views_total": 0, "scenes_done": 0, "scenes_total": 0, "scenes": []},
    )
    return Plan(job, datasets)


def plan_export(request: ExportRequest, caller: Caller, scene_uri: str) -> JobRecord:
    """Check an export of the published scene at ``scene_uri`` (already checked for reading) for
    ``caller`` and build its record (state ``queued``).

    ``out`` must be writable by the token, and so must its folder: the job writes its summary to
    ``<out's folder>/_jobs/<job id>.json``. An ``out`` that exists without ``overwrite``, or that
    the export may not replace, is refused here (409 / 422) rather than by a failed job.
    """
    from trackref3d.dataset.export import OutputExistsError, check_output

    job_id, stamp = new_job_id(), now()
    out = caller.require(request.out, "out", write=True)
    folder = caller.require(storage.parent(out), "out's folder (where the job writes its summary)", write=True)
    summary_uri = storage.join(folder, JOBS_DIR, f"{job_id}.json")
    try:
        check_output(out, request.format, overwrite=request.overwrite)
    except OutputExistsError as exc:
        raise ApiError(409, "export_exists", f"out: {exc.where} already exists (send overwrite: true to replace it)") from None
    return JobRecord(
        id=job_id,
        token_id=caller.token.id,
        kind="export",
        state=QUEUED,
        inputs=[scene_uri],
        config={"format": request.format, "out": out, "overwrite": request.overwrite},
        outputs={"dataset": None, "summary_uri": summary_uri, "fields_uri": None, "export_uri": out},
        created_at=stamp,
        updated_at=stamp,
        idempotency_key=None,
        request_sha256=request_hash(request),
        progress={"views_done": 0, "views_total": 0, "scenes_done": 0, "scenes_total": 1, "scenes": []},
    )


def _exist(uris: list[str], what: str) -> None:
    for i, uri in enumerate(uris):
        try:
            found = storage.exists(uri)
        except TrackRef3DError as exc:
            raise ApiError(400, "bad_uri", f"inputs[{i}]: {exc}") from None
        if not found:
            raise ApiError(404, "not_found", f"inputs[{i}]: {uri} does not exist (expected {what})")


def _name_free(name: str, uri: str, registered: dict[str, str]) -> None:
    from trackref3d.dataset.store import check_name

    try:
        check_name(name, "dataset name")
    except ConfigError as exc:
        raise ApiError(400, "bad_request", f"{uri}: {exc.problem}") from None
    if registered.get(name, uri) != uri:
        raise ApiError(
            409,
            "dataset_name_taken",
            f"dataset name {name!r} is already the dataset at {registered[name]}; "
            f"choose another name (config.dataset), or register {uri} under one (POST /v1/datasets)",
        )


def entrypoint(job: JobRecord, python: str = "python") -> str:
    """The shell command of ``job``'s Ray job (every argument quoted): its inputs, then its options
    record as the command line writes it (:func:`trackref3d.pipeline.options.to_argv`)."""
    from trackref3d.options import to_argv
    from trackref3d.pipeline.options import LabelJobConfig

    if job.kind == "export":
        c = job.config
        args = ["dataset", "export", *job.inputs, "--format", c["format"], "--out", c["out"]]
        args += ["--overwrite"] if c["overwrite"] else []
        args += ["--summary", job.outputs["summary_uri"]]
        return " ".join(shlex.quote(a) for a in [python, "-m", "trackref3d.cli", *args])
    command, record, repeat = {
        "label": ("label-bulk", LabelJobConfig, "--scenes"),
        "train": ("train-bulk", TrainJobConfig, "--datasets"),
    }[job.kind]
    args = [command]
    for uri in job.inputs:
        args += [repeat, uri]
    args += to_argv(from_dict(record, job.config)) + ["--summary", job.outputs["summary_uri"]]
    return " ".join(shlex.quote(a) for a in [python, "-m", "trackref3d.cli", *args])


def progress_of(summary: dict) -> dict:
    """The API's ``progress`` from a job's summary (a running snapshot or the final one). ``state`` is
    the summary's (:func:`~trackref3d.pipeline.summary.observed_state`): ``lost`` when a running
    snapshot's driver is gone, and then its unfinished scenes are ``lost`` too."""
    scenes = []
    if summary.get("kind") == "export":  # written once, when the export is published
        views = int(summary["counts"].get("images", summary["counts"].get("frames", 0)))
        scenes.append(
            {
                "uri": summary["dataset_uri"],
                "scene_id": summary["scene_id"],
                "status": "published",
                "views": views,
                "done": views,
                "error": None,
            }
        )
    elif "fields" in summary:  # a train job
        for f in summary["fields"]:
            status = {"published": "trained"}.get(f["status"], f["status"])
            scenes.append(
                {
                    "uri": f["dataset_uri"],
                    "scene_id": f["scene_id"],
                    "status": status,
                    "views": 0,
                    "done": 0,
                    "error": f.get("error"),
                }
            )
    else:
        for s in summary.get("scenes", []):
            views = int(s.get("views") or 0)
            done = min(views, int(s.get("computed", 0)) + int(s.get("cached", 0)) + len(s.get("quarantined") or {}))
            status = s["status"]
            if status == "pending" and views:
                status = "running"
            scenes.append(
                {
                    "uri": s["uri"],
                    "scene_id": s.get("scene_id"),
                    "status": status,
                    "views": views,
                    "done": done,
                    "error": s.get("error"),
                }
            )
    final = ("published", "skipped", "failed", "trained", "lost")
    state = observed_state(summary)
    if state == LOST:  # the driver died with these unfinished: nothing will finish them
        scenes = [sc | {"status": LOST} if sc["status"] in ("pending", "running") else sc for sc in scenes]
    return {
        "state": state,
        "views_done": sum(s["done"] for s in scenes),
        "views_total": sum(s["views"] for s in scenes),
        "scenes_done": sum(s["status"] in final for s in scenes),
        "scenes_total": len(scenes),
        "scenes": scenes,
    }


def failure_of(summary: dict | None) -> str | None:
    """One line naming the failed scenes of a summary, or None."""
    if not summary:
        return None
    items = summary["fields"] if "fields" in summary else summary.get("scenes", [])
    failed = [s for s in items if s.get("status") == "failed"]
    if not failed:
        return None
    first = failed[0]
    where = first.get("uri") or first.get("dataset_uri") or first.get("scene_id")
    more = f" (and {len(failed) - 1} more)" if len(failed) > 1 else ""
    return f"{len(failed)} of {len(items)} scenes failed: {where}: {first.get('error')}{more}"
