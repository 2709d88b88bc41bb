"""The service's records (jobs, tokens, datasets) in SQL: SQLite by default, any SQLAlchemy URL.

Every write is one short statement in its own transaction, and writes from this process are
serialised by a lock, so SQLite's single writer never makes a request wait on ``database is
locked``. Idempotent job creation relies on the unique ``(token_id, idempotency_key)`` index: of two
racing submissions with the same key exactly one inserts, the other reads the winner.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import json
import secrets
import threading
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import sqlalchemy as sa

from trackref3d.errors import ConfigError

metadata = sa.MetaData()

tokens = sa.Table(
    "tokens",
    metadata,
    sa.Column("id", sa.String(32), primary_key=True),
    sa.Column("name", sa.String(200), nullable=False),
    sa.Column("secret_sha256", sa.String(64), nullable=False, unique=True),
    sa.Column("grants", sa.Text, nullable=False),  # JSON: [{"prefix": str, "write": bool}]
    sa.Column("created_at", sa.String(32), nullable=False),
    sa.Column("revoked_at", sa.String(32)),
)

jobs = sa.Table(
    "jobs",
    metadata,
    sa.Column("id", sa.String(64), primary_key=True),
    sa.Column("token_id", sa.String(32), nullable=False),
    sa.Column("idempotency_key", sa.String(200)),
    sa.Column("request_sha256", sa.String(64), nullable=False),
    sa.Column("kind", sa.String(16), nullable=False),
    sa.Column("state", sa.String(16), nullable=False, index=True),
    sa.Column("inputs", sa.Text, nullable=False),  # JSON list of URIs
    sa.Column("config", sa.Text, nullable=False),  # JSON object
    sa.Column("outputs", sa.Text, nullable=False),  # JSON object
    sa.Column("progress", sa.Text),  # JSON object, from the job's summary snapshots
    sa.Column("error", sa.Text),
    sa.Column("ray_submission_id", sa.String(64)),
    sa.Column("created_at", sa.String(32), nullable=False, index=True),
    sa.Column("updated_at", sa.String(32), nullable=False),
    sa.Column("started_at", sa.String(32)),
    sa.Column("finished_at", sa.String(32)),
    sa.UniqueConstraint("token_id", "idempotency_key", name="uq_jobs_token_key"),
)

datasets = sa.Table(
    "datasets",
    metadata,
    sa.Column("name", sa.String(200), primary_key=True),
    sa.Column("uri", sa.Text, nullable=False, unique=True),
    sa.Column("token_id", sa.String(32), nullable=False),
    sa.Column("created_at", sa.String(32), nullable=False),
)

#: A job's states; the last three are final.
QUEUED, SUBMITTED, RUNNING, SUCCEEDED, FAILED, CANCELLED = "queued", "submitted", "running", "succeeded", "failed", "cancelled"
STATES = (QUEUED, SUBMITTED, RUNNING, SUCCEEDED, FAILED, CANCELLED)
FINAL = (SUCCEEDED, FAILED, CANCELLED)
_JSON_COLUMNS = ("inputs", "config", "outputs", "progress")


def now() -> str:
    """The current UTC time as ISO 8601 with microseconds (sorts as text)."""
    return dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%S.%fZ")


def secret_hash(secret: str) -> str:
    return hashlib.sha256(secret.encode()).hexdigest()


class IdempotencyConflict(Exception):
    """An idempotency key was used before with a different request."""

    def __init__(self, job_id: str):
        self.job_id = job_id
        super().__init__(job_id)


class DatasetNameTaken(Exception):
    def __init__(self, name: str, uri: str):
        self.name, self.uri = name, uri
        super().__init__(name)


@dataclass(frozen=True)
class Grant:
    """A storage prefix a token may read, and write when ``write``."""

    prefix: str
    write: bool = True


@dataclass(frozen=True)
class Token:
    id: str
    name: str
    grants: tuple[Grant, ...]
    created_at: str
    revoked_at: str | None = None


@dataclass
class JobRecord:
    """One job as the service keeps it (the API's ``Job``)."""

    id: str
    token_id: str
    kind: str
    state: str
    inputs: list[str]
    config: dict
    outputs: dict
    created_at: str
    updated_at: str
    idempotency_key: str | None = None
    request_sha256: str = ""
    progress: dict | None = None
    error: str | None = None
    ray_submission_id: str | None = None
    started_at: str | None = None
    finished_at: str | None = None


def _job(row: Any) -> JobRecord:
    values = dict(row._mapping)
    for key in _JSON_COLUMNS:
        values[key] = json.loads(values[key]) if values[key] is not None else None
    return JobRecord(**values)


def _token(row: Any) -> Token:
    grants = tuple(Grant(g["prefix"], bool(g["write"])) for g in json.loads(row.grants))
    return Token(row.id, row.name, grants, row.created_at, row.revoked_at)


class Store:
    """The records behind the service, at ``database_url`` (tables are created when missing)."""

    def __init__(self, database_url: str):
        try:
            url = sa.engine.make_url(database_url)
        except sa.exc.ArgumentError as exc:
            raise ConfigError("database URL", f"{database_url!r} is not a database URL ({exc})") from None
        self.url = url
        options: dict = {}
        if url.get_backend_name() == "sqlite":
            if url.database and url.database != ":memory:":
                Path(url.database).expanduser().parent.mkdir(parents=True, exist_ok=True)
            options["connect_args"] = {"timeout": 30, "check_same_thread": False}
        try:
            self.engine = sa.create_engine(url, **options)
        except Exception as exc:  # noqa: BLE001 - a missing driver, a bad option
            raise ConfigError("database URL", f"cannot use {url.render_as_string(hide_password=True)}: {exc}") from None
        if url.get_backend_name() == "sqlite":
            sa.event.listen(self.engine, "connect", _sqlite_pragmas)
        self._write = threading.Lock()
        try:
            metadata.create_all(self.engine)
        except sa.exc.SQLAlchemyError as exc:
            raise ConfigError("database URL", f"cannot open {url.render_as_string(hide_password=True)}: {exc}") from None

    def close(self) -> None:
        self.engine.dispose()

    def _exec(self, statement) -> Any:
        with self._write, self.engine.begin() as conn:
            return conn.execute(statement)

    # -- tokens

    def create_token(self, name: str, grants: Iterable[Grant]) -> tuple[Token, str]:
        """A new token; returns it and its secret (shown once: only its hash is stored)."""
        grants = tuple(grants)
        if not grants:
            raise ConfigError("--prefix", "a token needs at least one storage prefix")
        secret = f"tr3d_{secrets.token_urlsafe(32)}"
        token = Token(f"tok_{secrets.token_hex(6)}", name, grants, now())
        self._exec(
            tokens.insert().values(
                id=token.id,
                name=name,
                secret_sha256=secret_hash(secret),
                created_at=token.created_at,
                grants=json.dumps([{"prefix": g.prefix, "write": g.write} for g in grants]),
            )
        )
        return token, secret

    def token_for_secret(self, secret: str) -> Token | None:
        """The live (not revoked) token whose secret this is."""
        with self.engine.connect() as conn:
            row = conn.execute(tokens.select().where(tokens.c.secret_sha256 == secret_hash(secret))).first()
        token = _token(row) if row is not None else None
        return token if token is not None and token.revoked_at is None else None

    def list_tokens(self) -> list[Token]:
        with self.engine.connect() as conn:
            return [_token(r) for r in conn.execute(tokens.select().order_by(tokens.c.created_at))]

    def revoke_token(self, token_id: str) -> bool:
        result = self._exec(
            tokens.update().where(tokens.c.id == token_id, tokens.c.revoked_at.is_(None)).values(revoked_at=now())
        )
        return result.rowcount == 1

    # -- jobs

    def create_job(self, job: JobRecord) -> tuple[JobRecord, bool]:
        """Insert ``job``; with an idempotency key already used by the same token, return that job
        instead (``created`` False), or raise IdempotencyConflict when its request differs."""
        values = dict(job.__dict__)
        for key in _JSON_COLUMNS:
            values[key] = json.dumps(values[key]) if values[key] is not None else None
        try:
            self._exec(jobs.insert().values(**values))
            return job, True
        except sa.exc.IntegrityError:
            existing = self.job_for_key(job.token_id, job.idempotency_key) if job.idempotency_key is not None else None
            if existing is None:  # another constraint (an id clash): not ours to hide
                raise
        if existing.request_sha256 != job.request_sha256:
            raise IdempotencyConflict(existing.id)
        return existing, False

    def job_for_key(self, token_id: str, key: str) -> JobRecord | None:
        """The job ``token_id`` made with idempotency key ``key``, if any."""
        with self.engine.connect() as conn:
            row = conn.execute(jobs.select().where(jobs.c.token_id == token_id, jobs.c.idempotency_key == key)).first()
        return _job(row) if row is not None else None

    def get_job(self, job_id: str) -> JobRecord | None:
        with self.engine.connect() as conn:
            row = conn.execute(jobs.select().where(jobs.c.id == job_id)).first()
        return _job(row) if row is not None else None

    def list_jobs(
        self, states: Iterable[str] | None = None, *, oldest_first: bool = False, limit: int | None = None
    ) -> list[JobRecord]:
        """Jobs in ``states`` (all when None), newest first (or oldest), at most ``limit``."""
        order = (jobs.c.created_at, jobs.c.id) if oldest_first else (jobs.c.created_at.desc(), jobs.c.id.desc())
        query = jobs.select().order_by(*order).limit(limit)
        if states is not None:
            query = query.where(jobs.c.state.in_(list(states)))
        with self.engine.connect() as conn:
            return [_job(r) for r in conn.execute(query)]

    def count_jobs(self, *states: str) -> int:
        """Jobs in any of ``states``."""
        query = sa.select(sa.func.count()).select_from(jobs).where(jobs.c.state.in_(states))
        with self.engine.connect() as conn:
            return int(conn.execute(query).scalar_one())

    def update_job(self, job_id: str, *, only_if: Iterable[str] | None = None, **values) -> bool:
        """Set ``values`` on a job (JSON columns from Python objects), only while its state is one of
        ``only_if`` when given; True when it was changed."""
        for key in _JSON_COLUMNS:
            if key in values and values[key] is not None:
                values[key] = json.dumps(values[key])
        values["updated_at"] = now()
        statement = jobs.update().where(jobs.c.id == job_id)
        if only_if is not None:
            statement = statement.where(jobs.c.state.in_(list(only_if)))
        return self._exec(statement.values(**values)).rowcount == 1

    # -- datasets

    def register_dataset(self, name: str, uri: str, token_id: str) -> None:
        """Record dataset ``name`` at ``uri``; DatasetNameTaken when the name (or the URI) is already
        another dataset's. Registering the same pair again is a no-op."""
        for existing_name, existing_uri in self.datasets().items():
            if existing_name == name or existing_uri == uri:
                if (existing_name, existing_uri) == (name, uri):
                    return
                raise DatasetNameTaken(existing_name, existing_uri)
        try:
            self._exec(datasets.insert().values(name=name, uri=uri, token_id=token_id, created_at=now()))
        except sa.exc.IntegrityError:  # registered meanwhile by another request
            taken = self.datasets().get(name)
            if taken != uri:
                raise DatasetNameTaken(name, taken or uri) from None

    def datasets(self) -> dict[str, str]:
        """Every dataset's name and URI, by name."""
        with self.engine.connect() as conn:
            return {r.name: r.uri for r in conn.execute(datasets.select().order_by(datasets.c.name))}


def _sqlite_pragmas(dbapi_connection, _record) -> None:
    cursor = dbapi_connection.cursor()
    cursor.execute("PRAGMA journal_mode=WAL")  # readers do not block the writer
    cursor.execute("PRAGMA busy_timeout=30000")
    cursor.execute("PRAGMA synchronous=NORMAL")
    cursor.close()
