"""The service itself: ``/v1/health`` (no token) and ``/v1/whoami`` (the caller's token)."""

from __future__ import annotations

from fastapi import APIRouter

from services import models
from services.deps import RunnerDep, SettingsDep, StoreDep, Who
from services.errors import ERRORS
from services.store import STATES
from trackref3d import __version__

router = APIRouter(tags=["service"])


@router.get("/v1/health", response_model=models.Health)
def health(store: StoreDep, runner: RunnerDep, settings: SettingsDep):
    """Whether the service runs and reaches Ray; jobs by state. No token needed."""
    counts = {s: store.count_jobs(s) for s in STATES}
    ray = {"dashboard": settings.ray_dashboard, "address": settings.ray_address, "error": runner.last_error}
    return {"status": "degraded" if runner.last_error else "ok", "version": __version__, "ray": ray, "jobs": counts}


@router.get("/v1/whoami", response_model=models.WhoAmI, responses=ERRORS)
def whoami(who: Who):
    """The token's id, name and storage prefixes."""
    t = who.token
    return {"token_id": t.id, "name": t.name, "prefixes": [{"prefix": g.prefix, "write": g.write} for g in t.grants]}
