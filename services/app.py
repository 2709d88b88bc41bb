"""The HTTP API (``/v1/...``, OpenAPI at ``/openapi.json``, docs at ``/docs``) and the dashboard (``/dashboard/``).

:func:`create_app` assembles the service: its store, runner and field queries on ``app.state`` (read
by the routes through :mod:`services.deps`), the middleware (:mod:`services.middleware`), the JSON
error handlers (:mod:`services.errors`), the routers (:mod:`services.routes`) and the dashboard.
"""

from __future__ import annotations

from contextlib import asynccontextmanager
from pathlib import Path

from fastapi import FastAPI
from fastapi.responses import RedirectResponse
from fastapi.staticfiles import StaticFiles

from services.errors import install_handlers
from services.fields import FieldQueries
from services.middleware import BodyLimit, SecurityHeaders
from services.routes import datasets, fields, jobs, scenes, service
from services.runner import Runner
from services.settings import ServiceSettings
from services.store import Store
from trackref3d import __version__

STATIC = Path(__file__).parent / "static"


@asynccontextmanager
async def _lifespan(app: FastAPI):
    app.state.runner.start()
    try:
        yield
    finally:
        app.state.runner.stop()


def create_app(settings: ServiceSettings, *, store: Store | None = None, runner: Runner | None = None) -> FastAPI:
    """The service: its records at ``settings.database_url``, jobs through ``settings.ray_dashboard``."""
    store = store or Store(settings.database_url)
    runner = runner or Runner(store, settings)
    app = FastAPI(
        title="trackref3d job service",
        version=__version__,
        lifespan=_lifespan,
        description="Submit scene-labeling and field-training jobs to Ray, follow them, browse the referring "
        "datasets they write and query trained fields. Authenticate with `Authorization: Bearer <token>` "
        "(`trackref3d token create --prefix URI`). The dashboard is at `/dashboard/`.",
    )
    app.state.store, app.state.runner, app.state.settings = store, runner, settings
    app.state.queries = FieldQueries(settings.field_cache)
    app.add_middleware(BodyLimit, max_bytes=settings.max_body_bytes)
    app.add_middleware(SecurityHeaders)
    install_handlers(app)

    @app.get("/", include_in_schema=False)
    def root():
        return RedirectResponse("/dashboard/")

    for module in (service, jobs, datasets, scenes, fields):  # the order of the OpenAPI paths
        app.include_router(module.router)
    app.mount("/dashboard", StaticFiles(directory=STATIC, html=True, check_dir=False), name="dashboard")
    return app
