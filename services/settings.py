"""The service's settings: explicit fields with defaults, overridable from ``TRACKREF3D_SERVICE_*`` variables."""

from __future__ import annotations

import os
from dataclasses import dataclass, fields, replace
from pathlib import Path

from trackref3d.errors import ConfigError


def default_database_url() -> str:
    """``sqlite:///<state dir>/service.db``: ``$TRACKREF3D_HOME`` or ``~/.trackref3d``."""
    home = Path(os.environ.get("TRACKREF3D_HOME") or Path.home() / ".trackref3d")
    return f"sqlite:///{home / 'service.db'}"


@dataclass(frozen=True)
class ServiceSettings:
    """How the service runs.

    Attributes:
        database_url: SQLAlchemy URL of the job/token store (default SQLite under ``~/.trackref3d``;
            e.g. ``postgresql+psycopg://...`` for a shared one, with its driver installed).
        ray_dashboard: the Ray cluster's Jobs API (``http://HEAD:8265``); None: not connected yet
            (``trackref3d serve`` starts a local Ray and fills it in).
        ray_address: the cluster's GCS address, for the record (shown by ``/v1/health``).
        max_running_jobs: Ray jobs submitted at once; further jobs wait in ``queued``. 0 holds every
            job queued (maintenance: the API still accepts and answers).
        poll_interval: seconds between looks at queued and running jobs.
        max_body_bytes: larger request bodies are refused (413).
        job_env: environment variables set in every Ray job (e.g. ``OMP_NUM_THREADS``).
        field_cache: trained fields kept loaded for queries.
        job_python: the Python that runs a job's command on the Ray head (default: the service's
            own, right when the service and the head run the same image).
    """

    database_url: str = ""
    ray_dashboard: str | None = None
    ray_address: str | None = None
    max_running_jobs: int = 2
    poll_interval: float = 1.0
    max_body_bytes: int = 1 << 20
    job_env: tuple[tuple[str, str], ...] = ()
    field_cache: int = 4
    job_python: str | None = None

    def __post_init__(self) -> None:
        if not self.database_url:
            object.__setattr__(self, "database_url", default_database_url())
        if self.max_running_jobs < 0:
            raise ConfigError("max_running_jobs", f"must be >= 0, got {self.max_running_jobs}")
        if self.poll_interval <= 0:
            raise ConfigError("poll_interval", f"must be > 0, got {self.poll_interval}")
        if self.max_body_bytes < 1024:
            raise ConfigError("max_body_bytes", f"must be at least 1024, got {self.max_body_bytes}")

    @classmethod
    def from_env(cls, **overrides) -> ServiceSettings:
        """Settings from ``TRACKREF3D_SERVICE_<FIELD>`` variables (upper case), then ``overrides``."""
        values: dict = {}
        for f in fields(cls):
            raw = os.environ.get(f"TRACKREF3D_SERVICE_{f.name.upper()}")
            if raw is None or f.name == "job_env":
                continue
            kind = f.type if isinstance(f.type, str) else f.type.__name__
            try:
                values[f.name] = int(raw) if kind == "int" else float(raw) if kind == "float" else raw
            except ValueError:
                raise ConfigError(f"TRACKREF3D_SERVICE_{f.name.upper()}", f"{raw!r} is not a number") from None
        return replace(cls(**values), **{k: v for k, v in overrides.items() if v is not None})
