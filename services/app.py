"""The HTTP API (``/v1/...``, OpenAPI at ``/openapi.json``, docs at ``/docs``) and the dashboard (``/dashboard/``).

Every error is JSON ``{"error": {"code", "message"}}``: 400 bad URI / malformed JSON, 401 no or
unknown token, 403 outside the token's prefixes, 404, 409 (idempotency key reused with another
request, dataset name taken, job already final), 413 body too large, 422 invalid fields.
Routes are plain functions (FastAPI runs them in its thread pool): storage and the database block.
"""

from __future__ import annotations

import logging
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Annotated

from fastapi import Body, Depends, FastAPI, Header, Query, Request, Response
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, PlainTextResponse, RedirectResponse
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from fastapi.staticfiles import StaticFiles
from starlette.exceptions import HTTPException as StarletteHTTPException

from services import models
from services.auth import ApiError, Caller
from services.fields import FieldQueries, field_id, parse_field_id, trained_scenes
from services.jobs import plan_job, request_hash
from services.runner import Runner
from services.scenes import load_scene_dataset, overlay, png, scene_detail, thumbnail, view_image
from services.settings import ServiceSettings
from services.store import FINAL, STATES, DatasetNameTaken, IdempotencyConflict, JobRecord, Store
from trackref3d import __version__, storage
from trackref3d.errors import TrackRef3DError

log = logging.getLogger("trackref3d.service")
STATIC = Path(__file__).parent / "static"
ERRORS = {code: {"model": models.ErrorBody} for code in (400, 401, 403, 404, 413, 422)}
# Routes answering PNG or text still answer errors as JSON: say so (a bare model would be listed
# under the route's own media type).
_JSON_ERROR = {"application/json": {"schema": {"$ref": "#/components/schemas/ErrorBody"}}}
ERRORS_AS_JSON = {code: {"description": "Error", "content": _JSON_ERROR} for code in (400, 401, 403, 404, 413, 422, 503)}
PNG = {200: {"content": {"image/png": {}}, "description": "A PNG image."}}


def _error(status: int, code: str, message: str, headers: dict | None = None) -> JSONResponse:
    headers = {**(headers or {}), **({"WWW-Authenticate": "Bearer"} if status == 401 else {})}
    return JSONResponse({"error": {"code": code, "message": message}}, status_code=status, headers=headers or None)


class BodyLimit:
    """Refuse request bodies over ``max_bytes`` with 413 before the app reads them (by Content-Length,
    or while a chunked body arrives: it is buffered up to the limit, then handed on)."""

    def __init__(self, app, max_bytes: int):
        self.app, self.max_bytes = app, max_bytes

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http" or scope["method"] in ("GET", "HEAD", "OPTIONS"):
            return await self.app(scope, receive, send)
        headers = dict(scope.get("headers") or [])

        def too_large():
            return _error(413, "body_too_large", f"the request body is larger than {self.max_bytes} bytes")

        declared = headers.get(b"content-length")
        if declared is not None and declared.isdigit() and int(declared) > self.max_bytes:
            return await too_large()(scope, receive, send)
        body, more = b"", True
        while more:
            message = await receive()
            if message["type"] == "http.disconnect":
                return
            body += message.get("body", b"")
            more = message.get("more_body", False)
            if len(body) > self.max_bytes:
                return await too_large()(scope, receive, send)
        pending = [{"type": "http.request", "body": body, "more_body": False}]

        async def replay():
            return pending.pop() if pending else await receive()

        await self.app(scope, replay, send)


_bearer = HTTPBearer(auto_error=False, description="A token from `trackref3d token create`.")


def _caller(request: Request, credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)]) -> Caller:
    if credentials is None:
        raise ApiError(401, "unauthenticated", "no bearer token: send 'Authorization: Bearer <token>' "
                                               "(make one with 'trackref3d token create --prefix URI')")  # fmt: skip
    token = request.app.state.store.token_for_secret(credentials.credentials)
    if token is None:
        raise ApiError(401, "unauthenticated", "the token is not accepted (unknown or revoked)")
    return Caller(token)


#: The caller of a route (401 without a valid token).
Who = Annotated[Caller, Depends(_caller)]


#: On every response: the dashboard keeps a token in localStorage, so no script but its own may run.
SECURITY_HEADERS = {
    "Content-Security-Policy": "default-src 'self'; img-src 'self' blob: data:; object-src 'none'; frame-ancestors 'none'; "
    "base-uri 'none'",
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",
    "X-Frame-Options": "DENY",
}


class SecurityHeaders:
    def __init__(self, app):
        self.app = app

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)

        async def with_headers(message):
            if message["type"] == "http.response.start":
                path = scope.get("path", "")
                if not path.startswith(("/docs", "/redoc")):  # FastAPI's docs pages load their own CDN assets
                    headers = list(message.get("headers", []))
                    headers += [(k.lower().encode(), v.encode()) for k, v in SECURITY_HEADERS.items()]
                    message = {**message, "headers": headers}
            await send(message)

        await self.app(scope, receive, with_headers)


def create_app(settings: ServiceSettings, *, store: Store | None = None, runner: Runner | None = None) -> FastAPI:
    """The service: its records at ``settings.database_url``, jobs through ``settings.ray_dashboard``."""
    store = store or Store(settings.database_url)
    runner = runner or Runner(store, settings)
    queries = FieldQueries(settings.field_cache)

    @asynccontextmanager
    async def lifespan(_app):
        runner.start()
        try:
            yield
        finally:
            runner.stop()

    app = FastAPI(
        title="trackref3d job service", version=__version__, lifespan=lifespan,
        description="Submit scene-labeling and field-training jobs to Ray, follow them, browse the referring "
        "datasets they write and query trained fields. Authenticate with `Authorization: Bearer <token>` "
        "(`trackref3d token create --prefix URI`). The dashboard is at `/dashboard/`.",
    )  # fmt: skip
    app.state.store, app.state.runner, app.state.settings = store, runner, settings
    app.add_middleware(BodyLimit, max_bytes=settings.max_body_bytes)
    app.add_middleware(SecurityHeaders)

    # -- errors

    @app.exception_handler(ApiError)
    async def _api_error(_request, exc: ApiError):
        return _error(exc.status, exc.code, exc.message)

    @app.exception_handler(RequestValidationError)
    async def _invalid(_request, exc: RequestValidationError):
        errors = exc.errors()
        bad_json = next((e for e in errors if e.get("type") == "json_invalid"), None)
        if bad_json is not None:
            where = bad_json.get("ctx", {}).get("error", "")
            return _error(400, "malformed_json", f"the request body is not valid JSON ({where})".replace(" ()", ""))
        parts, uris = [], 0
        for e in errors[:10]:
            loc = ".".join(str(p) for p in e.get("loc", ()) if p not in ("body",)) or "body"
            if e.get("type") == "string_pattern_mismatch" and e.get("ctx", {}).get("pattern") == models.URI_PATTERN:
                uris += 1
                parts.append(f"{loc}: {e.get('input')!r} is not an absolute path, file:///path or s3://bucket/key")
            else:
                parts.append(f"{loc}: {e.get('msg')}")
        if uris == len(errors):
            return _error(400, "bad_uri", "; ".join(parts))
        return _error(422, "invalid_request", "; ".join(parts))

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException):
        code = {404: "not_found", 405: "method_not_allowed"}.get(exc.status_code, "http_error")
        message = str(exc.detail)
        if exc.status_code in (404, 405) and message in ("Not Found", "Method Not Allowed"):
            message = f"{message.lower()}: {request.method} {request.url.path} (the API is described at /openapi.json)"
        headers = dict(exc.headers or {})
        if exc.status_code == 405:  # Starlette lists only the first route's methods; a path may have several routes
            methods = {m for r in app.routes if getattr(r, "methods", None) and r.path_regex.match(request.url.path)
                       for m in r.methods}  # fmt: skip
            headers["Allow"] = ", ".join(sorted(methods))
        return _error(exc.status_code, code, message, headers)

    @app.exception_handler(TrackRef3DError)
    async def _input(_request, exc: TrackRef3DError):
        return _error(422, "unprocessable", str(exc))

    @app.exception_handler(Exception)
    async def _bug(_request, exc: Exception):
        log.exception("unhandled error")
        return _error(500, "internal", f"internal error ({type(exc).__name__}); the service log has the details")

    def primary_uri(job: JobRecord) -> str:
        return job.outputs["dataset"]["uri"] if job.kind == "label" else job.outputs["fields_uri"]

    def visible_job(who: Caller, job_id: str) -> JobRecord:
        job = store.get_job(job_id)
        if job is None or not who.can(primary_uri(job)):
            raise ApiError(404, "not_found", f"no job {job_id!r}")
        return job

    def dataset_uri(who: Caller, name: str) -> str:
        uri = store.datasets().get(name)
        if uri is None:
            raise ApiError(404, "not_found", f"no dataset {name!r} (GET /v1/datasets lists them)")
        return who.require(uri, f"dataset {name!r}")

    # -- routes

    @app.get("/", include_in_schema=False)
    def root():
        return RedirectResponse("/dashboard/")

    @app.get("/v1/health", response_model=models.Health, tags=["service"])
    def health():
        """Whether the service runs and reaches Ray; jobs by state. No token needed."""
        counts = {s: store.count_jobs(s) for s in STATES}
        ray = {"dashboard": settings.ray_dashboard, "address": settings.ray_address, "error": runner.last_error}
        return {"status": "degraded" if runner.last_error else "ok", "version": __version__, "ray": ray, "jobs": counts}

    @app.get("/v1/whoami", response_model=models.WhoAmI, responses=ERRORS, tags=["service"])
    def whoami(who: Who):
        """The token's id, name and storage prefixes."""
        t = who.token
        return {"token_id": t.id, "name": t.name, "prefixes": [{"prefix": g.prefix, "write": g.write} for g in t.grants]}

    @app.post("/v1/jobs", response_model=models.Job, status_code=201, responses={200: {"model": models.Job,
              "description": "The job this idempotency key already made."}, 409: {"model": models.ErrorBody}, **ERRORS},
              tags=["jobs"])  # fmt: skip
    def submit_job(
        who: Who,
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
                    raise ApiError(409, "idempotency_conflict", f"idempotency key {key!r} was used for job {existing.id} "
                                                                "with a different request")  # fmt: skip
                response.status_code = 200
                return _job_out(existing)
        plan = plan_job(request, who, store.datasets(), key)
        try:
            for name, uri in plan.datasets.items():
                store.register_dataset(name, uri, who.token.id)
            job, created = store.create_job(plan.job)
        except DatasetNameTaken as exc:
            raise ApiError(409, "dataset_name_taken", f"dataset name {exc.name!r} is already the dataset at {exc.uri}") from None
        except IdempotencyConflict as exc:
            raise ApiError(409, "idempotency_conflict", f"idempotency key {key!r} was used for job {exc.job_id} with a "
                                                        "different request") from None  # fmt: skip
        response.status_code = 201 if created else 200
        return _job_out(job)

    @app.get("/v1/jobs", response_model=models.JobList, responses=ERRORS, tags=["jobs"])
    def list_jobs(who: Who, q: Annotated[models.JobsQuery, Query()]):
        """The jobs whose outputs the token may read, newest first."""
        jobs = [j for j in store.list_jobs([q.state] if q.state else None) if who.can(primary_uri(j))]
        return {"jobs": [_job_out(j) for j in jobs[q.offset : q.offset + q.limit]], "total": len(jobs)}

    @app.get("/v1/jobs/{job_id}", response_model=models.Job, responses=ERRORS, tags=["jobs"])
    def get_job(who: Who, job_id: str):
        """A job: state, progress per scene, errors, outputs."""
        return _job_out(visible_job(who, job_id))

    @app.get("/v1/jobs/{job_id}/logs", response_class=PlainTextResponse, tags=["jobs"],
             responses={200: {"content": {"text/plain": {}}}, **ERRORS_AS_JSON})  # fmt: skip
    def job_logs(who: Who, job_id: str, q: Annotated[models.LogsQuery, Query()]):
        """The last ``tail`` lines of the job's log (empty while it is queued)."""
        return PlainTextResponse(runner.logs(visible_job(who, job_id), q.tail))

    @app.post("/v1/jobs/{job_id}/cancel", response_model=models.Job, responses={409: {"model": models.ErrorBody}, **ERRORS},
              tags=["jobs"])  # fmt: skip
    def cancel_job(who: Who, job_id: str):
        """Cancel a queued job, or stop a running one (views done so far stay in the cache)."""
        job = visible_job(who, job_id)
        who.require(primary_uri(job), f"job {job_id}", write=True)
        if job.state in FINAL:
            raise ApiError(409, "job_final", f"job {job_id} is already {job.state}")
        runner.cancel(job)
        return _job_out(store.get_job(job_id))

    @app.get("/v1/datasets", response_model=models.DatasetList, responses=ERRORS, tags=["datasets"])
    def list_datasets(who: Who):
        """The datasets the token may read, with their published scenes and trained fields."""
        out = []
        for name, uri in store.datasets().items():
            if not who.can(uri):
                continue
            out.append(_dataset_info(name, uri))
        return {"datasets": out}

    @app.post("/v1/datasets", response_model=models.DatasetInfo, status_code=201,
              responses={409: {"model": models.ErrorBody}, **ERRORS}, tags=["datasets"])  # fmt: skip
    def register_dataset(who: Who, body: models.RegisterDataset):
        """Make an existing dataset folder (``<root>/<dataset>``, e.g. written by the CLI) browsable under ``name``."""
        uri = who.require(body.uri, "uri")
        if not storage.is_dir(uri):
            raise ApiError(404, "not_found", f"{uri} is not a folder")
        try:
            store.register_dataset(body.name, uri, who.token.id)
        except DatasetNameTaken as exc:
            raise ApiError(409, "dataset_name_taken", f"{exc.name!r} is already the dataset at {exc.uri}") from None
        return _dataset_info(body.name, uri)

    @app.get("/v1/datasets/{name}/{scene}", response_model=models.SceneDetail, responses=ERRORS, tags=["datasets"])
    def get_scene(who: Who, name: str, scene: str):
        """A published scene: tracks (canonical label, agreement, label histogram, keyframe, descriptions),
        views with links to their PNG overlays, and its trained field if any."""
        uri = dataset_uri(who, name)
        detail = scene_detail(name, uri, scene)  # 404 unless a published scene (its name is checked there)
        if trained_scenes(uri, [scene]):
            fid = field_id(name, scene)
            detail["field"] = {"id": fid, "query_url": f"/v1/fields/{fid}/query"}
        return detail

    @app.get("/v1/datasets/{name}/{scene}/views/{view}/overlay.png", response_class=Response,
             responses={**PNG, **ERRORS_AS_JSON}, tags=["datasets"])  # fmt: skip
    def view_overlay(who: Who, name: str, scene: str, view: str, q: Annotated[models.OverlayQuery, Query()]):
        """The view with its masks coloured by track and labelled with canonical labels."""
        ds = load_scene_dataset(dataset_uri(who, name), scene)
        return Response(png(overlay(ds, view, highlight=q.track, labels=q.labels)), media_type="image/png")

    @app.get("/v1/datasets/{name}/{scene}/views/{view}/image.png", response_class=Response, responses={**PNG, **ERRORS_AS_JSON},
             tags=["datasets"])  # fmt: skip
    def view_picture(who: Who, name: str, scene: str, view: str):
        """The view's image."""
        ds = load_scene_dataset(dataset_uri(who, name), scene)
        return Response(png(view_image(ds, view)), media_type="image/png")

    @app.get("/v1/datasets/{name}/{scene}/tracks/{track}/thumbnail.png", response_class=Response,
             responses={**PNG, **ERRORS_AS_JSON}, tags=["datasets"])  # fmt: skip
    def track_thumbnail(who: Who, name: str, scene: str, track: int):
        """The track's keyframe, cropped around its mask."""
        ds = load_scene_dataset(dataset_uri(who, name), scene)
        return Response(png(thumbnail(ds, track)), media_type="image/png")

    @app.get("/v1/fields", response_model=models.FieldList, responses=ERRORS, tags=["fields"])
    def list_fields(who: Who):
        """Trained fields the token may read (id ``<dataset>:<scene id>``)."""
        from trackref3d.dataset.store import field_uri

        out = []
        for name, uri in store.datasets().items():
            if who.can(uri):
                for s in trained_scenes(uri, _scenes(uri)):
                    out.append({"id": field_id(name, s), "dataset": name, "scene_id": s, "uri": field_uri(uri, s)})
        return {"fields": out}

    @app.post("/v1/fields/{fid}/query", response_model=models.QueryResult, responses=ERRORS, tags=["fields"])
    def query_field(who: Who, fid: str, body: models.QueryRequest):
        """Render the mask of a text query (short or long) on one of the scene's views, with probability stats."""
        name, scene = parse_field_id(fid)
        return queries.query(fid, dataset_uri(who, name), scene, body.text, body.view, body.threshold)

    app.mount("/dashboard", StaticFiles(directory=STATIC, html=True, check_dir=False), name="dashboard")
    return app


def _scenes(uri: str) -> list[str]:
    from trackref3d.dataset.store import list_scenes

    return list_scenes(uri) if storage.exists(uri) else []


def _dataset_info(name: str, uri: str) -> dict:
    """The API's ``DatasetInfo``: the dataset's published scenes and its trained fields."""
    scenes = _scenes(uri)
    return {"name": name, "uri": uri, "scenes": scenes,
            "fields": [{"id": field_id(name, s), "scene_id": s} for s in trained_scenes(uri, scenes)]}  # fmt: skip


def _job_out(job: JobRecord) -> dict:
    return {
        "id": job.id, "kind": job.kind, "state": job.state, "created_at": job.created_at, "updated_at": job.updated_at,
        "started_at": job.started_at, "finished_at": job.finished_at, "idempotency_key": job.idempotency_key,
        "inputs": job.inputs, "config": job.config, "outputs": job.outputs, "error": job.error,
        "progress": job.progress or {},
    }  # fmt: skip
