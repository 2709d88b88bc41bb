"""The trackref3d job service: an HTTP API (FastAPI) over Ray's Jobs API, with token auth and a dashboard.

- :mod:`services.settings`: :class:`ServiceSettings` (database URL, Ray, limits), from options or the environment.
- :mod:`services.store`: job, token and dataset records in SQL (SQLite by default), so they outlive the service.
- :mod:`services.auth`: bearer tokens (stored hashed) and the storage prefixes each may read or write.
- :mod:`services.runner`: turns a job record into a ``trackref3d label-bulk`` / ``train-bulk`` Ray job,
  submits at most ``max_running_jobs`` at a time, follows them and reads their progress snapshots.
- :mod:`services.scenes`: what the API shows of a published scene (tracks, views, PNG overlays).
- :mod:`services.fields`: text queries against trained referring fields.
- :mod:`services.app`: ``create_app`` assembles the service (state, middleware, error handlers, routers,
  the dashboard in ``static/``).
- :mod:`services.routes`: the API's routes, one router per resource (service, jobs, datasets, scenes, fields).
- :mod:`services.deps`: what routes depend on (store, runner, settings, field queries, the caller's token).
- :mod:`services.errors`: the JSON error bodies and their exception handlers.
- :mod:`services.middleware`: the request body limit and the security headers.

``trackref3d serve`` starts it on 127.0.0.1; ``trackref3d token create`` makes a token.
"""

from services.settings import ServiceSettings

__all__ = ["ServiceSettings", "create_app"]


def create_app(settings: ServiceSettings | None = None):
    """The FastAPI application (see :mod:`services.app`)."""
    from services.app import create_app as _create

    return _create(settings or ServiceSettings.from_env())
