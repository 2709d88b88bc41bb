"""The service's error bodies: every error is JSON ``{"error": {"code", "message"}}``.

400 bad URI / malformed JSON, 401 no or unknown token, 403 outside the token's prefixes, 404, 405
(with ``Allow``), 409 (idempotency key reused with another request, dataset name taken, job already
final), 413 body too large, 422 invalid fields or unprocessable input, 500 a bug (logged, not shown).
"""

from __future__ import annotations

import logging
from collections.abc import Awaitable, Callable
from typing import Any, TypeVar, cast

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from fastapi.routing import iter_route_contexts
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.responses import Response
from starlette.types import ExceptionHandler

from services import models
from services.auth import ApiError
from trackref3d.errors import TrackRef3DError

log = logging.getLogger("trackref3d.service")

#: The error responses a JSON route declares in OpenAPI.
ERRORS: dict[int | str, dict[str, Any]] = {code: {"model": models.ErrorBody} for code in (400, 401, 403, 404, 413, 422)}
# Routes answering PNG or text still answer errors as JSON: say so (a bare model would be listed
# under the route's own media type).
_JSON_ERROR = {"application/json": {"schema": {"$ref": "#/components/schemas/ErrorBody"}}}
#: The error responses a PNG or text route declares in OpenAPI.
ERRORS_AS_JSON: dict[int | str, dict[str, Any]] = {
    code: {"description": "Error", "content": _JSON_ERROR} for code in (400, 401, 403, 404, 413, 422, 503)
}


def error_response(status: int, code: str, message: str, headers: dict | None = None) -> JSONResponse:
    """The JSON error body (401 adds ``WWW-Authenticate: Bearer``)."""
    headers = {**(headers or {}), **({"WWW-Authenticate": "Bearer"} if status == 401 else {})}
    return JSONResponse({"error": {"code": code, "message": message}}, status_code=status, headers=headers or None)


async def _api_error(_request: Request, exc: ApiError) -> JSONResponse:
    return error_response(exc.status, exc.code, exc.message)


async def _invalid(_request: Request, exc: RequestValidationError) -> JSONResponse:
    errors = exc.errors()
    bad_json = next((e for e in errors if e.get("type") == "json_invalid"), None)
    if bad_json is not None:
        where = bad_json.get("ctx", {}).get("error", "")
        return error_response(400, "malformed_json", f"the request body is not valid JSON ({where})".replace(" ()", ""))
    parts, uris = [], 0
    for e in errors[:10]:
        loc = ".".join(str(p) for p in e.get("loc", ()) if p not in ("body",)) or "body"
        if e.get("type") == "string_pattern_mismatch" and e.get("ctx", {}).get("pattern") == models.URI_PATTERN:
            uris += 1
            parts.append(f"{loc}: {e.get('input')!r} is not an absolute path, file:///path or s3://bucket/key")
        else:
            parts.append(f"{loc}: {e.get('msg')}")
    if uris == len(errors):
        return error_response(400, "bad_uri", "; ".join(parts))
    return error_response(422, "invalid_request", "; ".join(parts))


async def _http(request: Request, exc: StarletteHTTPException) -> JSONResponse:
    code = {404: "not_found", 405: "method_not_allowed"}.get(exc.status_code, "http_error")
    message = str(exc.detail)
    if exc.status_code in (404, 405) and message in ("Not Found", "Method Not Allowed"):
        message = f"{message.lower()}: {request.method} {request.url.path} (the API is described at /openapi.json)"
    headers = dict(exc.headers or {})
    if exc.status_code == 405:  # Starlette lists only the first route's methods; a path may have several routes
        # app.routes holds each included router as one node: iter_route_contexts expands them into their routes.
        methods = {
            m
            for r in iter_route_contexts(request.app.routes)
            if r.methods and r.path_regex.match(request.url.path)
            for m in r.methods
        }
        headers["Allow"] = ", ".join(sorted(methods))
    return error_response(exc.status_code, code, message, headers)


async def _input(_request: Request, exc: TrackRef3DError) -> JSONResponse:
    return error_response(422, "unprocessable", str(exc))


async def _bug(_request: Request, exc: Exception) -> JSONResponse:
    log.exception("unhandled error")
    return error_response(500, "internal", f"internal error ({type(exc).__name__}); the service log has the details")


E = TypeVar("E", bound=Exception)


def _handle(app: FastAPI, exc_class: type[E], handler: Callable[[Request, E], Awaitable[Response]]) -> None:
    """Register ``handler`` for ``exc_class`` (and its subclasses), checking that the two agree."""
    # Starlette calls a handler only with instances of the class it is registered for; its
    # ExceptionHandler type, a handler of any Exception, cannot say so.
    app.add_exception_handler(exc_class, cast(ExceptionHandler, handler))


def install_handlers(app: FastAPI) -> None:
    """Answer every exception a route or FastAPI raises with the JSON error body."""
    _handle(app, ApiError, _api_error)
    _handle(app, RequestValidationError, _invalid)
    _handle(app, StarletteHTTPException, _http)
    _handle(app, TrackRef3DError, _input)
    _handle(app, Exception, _bug)
