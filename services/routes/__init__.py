"""The API's routes, one :class:`fastapi.APIRouter` per resource (``create_app`` includes them in this order).

- :mod:`services.routes.service`: ``/v1/health`` and ``/v1/whoami``.
- :mod:`services.routes.jobs`: ``/v1/jobs``: submit, list, read, logs, cancel.
- :mod:`services.routes.datasets`: ``/v1/datasets``: list, register, and a published scene's detail.
- :mod:`services.routes.scenes`: a scene's PNG renders (view overlays and images, track thumbnails).
- :mod:`services.routes.fields`: ``/v1/fields``: list trained fields, query one.

Routes are plain functions (FastAPI runs them in its thread pool): storage and the database block.
"""
