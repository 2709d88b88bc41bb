"""``trackref3d serve`` (the HTTP job service and dashboard) and ``trackref3d token`` (its bearer tokens).

Both need the ``[service]`` extra (FastAPI, uvicorn, SQLAlchemy); the service itself is :mod:`services`.
"""

from __future__ import annotations

import contextlib
import ipaddress
import os
import signal
from typing import Annotated, Optional

import typer
from rich.markup import escape
from rich.table import Table

from trackref3d.cli._ui import err, out
from trackref3d.errors import ConfigError

#: A label job's pools take a CPU per actor and each scene task one more: on a 2-core machine a
#: local Ray with 2 logical CPUs would leave a job's scene tasks waiting forever.
LOCAL_RAY_MIN_CPUS = 8
token_app = typer.Typer(
    help="Bearer tokens of the job service (stored hashed; each grants storage prefixes).", no_args_is_help=True
)

DatabaseOption = Annotated[
    Optional[str],
    typer.Option(
        "--database",
        help="SQLAlchemy URL of the service's records (default sqlite:///~/.trackref3d/service.db, "
        "or $TRACKREF3D_SERVICE_DATABASE_URL).",
    ),
]


def _service():
    try:
        import fastapi  # noqa: F401
        import sqlalchemy  # noqa: F401
        import uvicorn  # noqa: F401

        import services  # noqa: F401
    except ImportError as exc:
        raise ConfigError(
            "trackref3d serve", f"the service needs the [service] extra ({exc}): pip install 'trackref3d[service]'"
        ) from None


def _settings(database: str | None, **overrides):
    from services.settings import ServiceSettings

    return ServiceSettings.from_env(database_url=database, **overrides)


def serve(
    host: Annotated[str, typer.Option("--host", help="Address to listen on (loopback by default).")] = "127.0.0.1",
    port: Annotated[int, typer.Option("--port", min=0, max=65535, help="Port (0: any free one).")] = 8000,
    database: DatabaseOption = None,
    ray_address: Annotated[
        Optional[str],
        typer.Option(
            "--ray-address",
            help="The Ray cluster's Jobs API, as for 'ray job submit' (http://HEAD:8265). "
            "Default: a local Ray started on 127.0.0.1 for the service's lifetime.",
        ),
    ] = None,
    ray_cpus: Annotated[
        Optional[int],
        typer.Option(
            "--ray-cpus",
            min=1,
            help="Logical CPUs (scheduling slots) of the local Ray. Default: the cores, "
            f"at least {LOCAL_RAY_MIN_CPUS}, so that a job's actors and its scene tasks fit side by side.",
        ),
    ] = None,
    max_running_jobs: Annotated[
        Optional[int], typer.Option("--max-running-jobs", min=0, help="Ray jobs at once; more wait queued (0: hold all).")
    ] = None,
    max_body_bytes: Annotated[Optional[int], typer.Option("--max-body-bytes", min=1024, help="Largest request body.")] = None,
    job_python: Annotated[
        Optional[str],
        typer.Option(
            "--job-python",
            help="The Python that runs jobs on the Ray head (default: this one, as when the "
            "service and the cluster share an image).",
        ),
    ] = None,
    log_level: Annotated[str, typer.Option("--log-level", help="uvicorn's log level.")] = "info",
) -> None:
    """Run the job service (API at /v1, OpenAPI at /openapi.json, dashboard at /dashboard/)."""
    _service()
    import uvicorn

    from services.app import create_app
    from services.local_ray import local_ray

    with contextlib.suppress(ValueError):
        if not ipaddress.ip_address(host).is_loopback:
            err.print(
                f"warning: listening on {escape(host)}: the API is reachable from other machines; put it behind TLS",
                highlight=False,
            )
    limits = {"max_running_jobs": max_running_jobs, "max_body_bytes": max_body_bytes, "job_python": job_python}
    settings = _settings(database, **limits)
    with contextlib.ExitStack() as stack:
        if ray_address is None:
            err.print("starting a local Ray on 127.0.0.1 ...", highlight=False)
            ray = stack.enter_context(local_ray(ray_cpus or max(LOCAL_RAY_MIN_CPUS, os.cpu_count() or 1)))
            settings = _settings(database, **limits, ray_dashboard=ray["dashboard"], ray_address=ray["address"])
        else:
            settings = _settings(database, **limits, ray_dashboard=ray_address.rstrip("/"))
        app = create_app(settings)
        config = uvicorn.Config(app, host=host, port=port, log_level=log_level, access_log=False)
        server = uvicorn.Server(config)
        where = f"http://{host}:{port}" if port else f"http://{host}"
        # uvicorn re-raises the SIGTERM/SIGINT it caught once it has shut down; as SystemExit here
        # (not the default handler's instant death) the local Ray below is stopped too.
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, _exit)
        err.print(
            f"trackref3d service: {where}/dashboard/ (API {where}/v1, docs {where}/docs); Ray Jobs API "
            f"{settings.ray_dashboard}; records in {escape(settings.database_url)}",
            highlight=False,
        )
        server.run()


def _exit(signum, _frame) -> None:
    raise SystemExit(128 + signum)


@token_app.command("create")
def token_create(
    prefix: Annotated[list[str], typer.Option("--prefix", help="A storage prefix the token may read and write; repeatable.")],
    read_prefix: Annotated[
        Optional[list[str]], typer.Option("--read-prefix", help="A prefix it may only read; repeatable.")
    ] = None,
    name: Annotated[Optional[str], typer.Option("--name", help="Who or what it is for (default: the first prefix).")] = None,
    database: DatabaseOption = None,
) -> None:
    """Make a token and print it once (only its hash is kept)."""
    _service()
    from services.auth import ApiError, grants_from
    from services.store import Store

    try:
        grants = grants_from(prefix, read_prefix or [])
    except ApiError as exc:
        raise ConfigError("--prefix", exc.message.partition(": ")[2]) from None
    settings = _settings(database)
    store = Store(settings.database_url)
    token, secret = store.create_token(name or grants[0].prefix, grants)
    store.close()
    err.print(
        f"token {token.id} ({escape(token.name)}) for "
        + ", ".join(escape(g.prefix) + ("" if g.write else " (read-only)") for g in grants)
        + f"; stored in {escape(settings.database_url)}. It is shown once:",
        highlight=False,
    )
    print(secret)


@token_app.command("list")
def token_list(database: DatabaseOption = None) -> None:
    """The tokens (ids, names, prefixes; never the secrets)."""
    _service()
    from services.store import Store

    store = Store(_settings(database).database_url)
    table = Table("id", "name", "prefixes", "created", "revoked")
    for t in store.list_tokens():
        grants = ", ".join(g.prefix + ("" if g.write else " (ro)") for g in t.grants)
        table.add_row(t.id, escape(t.name), escape(grants), t.created_at, t.revoked_at or "")
    out.print(table)


@token_app.command("revoke")
def token_revoke(
    token_id: Annotated[str, typer.Argument(help="The token's id (tok_...).")], database: DatabaseOption = None
) -> None:
    """Revoke a token: requests with it are refused from now on."""
    _service()
    from services.store import Store

    store = Store(_settings(database).database_url)
    if not store.revoke_token(token_id):
        raise ConfigError(token_id, "no such live token (see 'trackref3d token list')")
    err.print(f"revoked {token_id}", highlight=False)


def register(app: typer.Typer) -> None:
    app.command("serve")(serve)
    app.add_typer(token_app, name="token")
