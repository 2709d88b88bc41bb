"""``/v1/datasets``: the registered datasets (list, register), a published scene's detail and its exports.

A dataset is a name for a dataset folder (``<root>/<dataset>``); a token sees those under its prefixes.
"""

from __future__ import annotations

from fastapi import APIRouter

from services import models
from services.auth import ApiError, Caller
from services.deps import StoreDep, Who
from services.errors import ERRORS
from services.fields import field_id, field_states, trained_scenes, training_of
from services.jobs import plan_export
from services.routes.jobs import job_out
from services.scenes import published_scene, scene_detail
from services.store import DatasetNameTaken, Store
from trackref3d import storage
from trackref3d.field.publish import PUBLISHED

router = APIRouter(tags=["datasets"])


def dataset_uri(store: Store, who: Caller, name: str) -> str:
    """The folder of the dataset registered as ``name`` (404 if none; 403 outside ``who``'s prefixes)."""
    uri = store.datasets().get(name)
    if uri is None:
        raise ApiError(404, "not_found", f"no dataset {name!r} (GET /v1/datasets lists them)")
    return who.require(uri, f"dataset {name!r}")


def published_scenes(uri: str) -> list[str]:
    """The scene ids published in the dataset at ``uri`` (none while the folder does not exist)."""
    from trackref3d.dataset.store import list_scenes

    return list_scenes(uri) if storage.exists(uri) else []


def dataset_info(name: str, uri: str) -> dict:
    """The API's ``DatasetInfo``: the dataset's published scenes, its published fields and those in training."""
    scenes = published_scenes(uri)
    states = field_states(uri, scenes)
    return {
        "name": name,
        "uri": uri,
        "scenes": scenes,
        "fields": [{"id": field_id(name, s), "scene_id": s} for s, st in states.items() if st.status == PUBLISHED],
        "training": [t for s, st in states.items() if (t := training_of(s, st)) is not None],
    }


@router.get("/v1/datasets", response_model=models.DatasetList, responses=ERRORS)
def list_datasets(who: Who, store: StoreDep):
    """The datasets the token may read, with their published scenes and trained fields."""
    out = []
    for name, uri in store.datasets().items():
        if not who.can(uri):
            continue
        out.append(dataset_info(name, uri))
    return {"datasets": out}


@router.post(
    "/v1/datasets", response_model=models.DatasetInfo, status_code=201, responses={409: {"model": models.ErrorBody}, **ERRORS}
)
def register_dataset(who: Who, store: StoreDep, body: models.RegisterDataset):
    """Make an existing dataset folder (``<root>/<dataset>``, e.g. written by the CLI) browsable under ``name``."""
    uri = who.require(body.uri, "uri")
    if not storage.is_dir(uri):
        raise ApiError(404, "not_found", f"{uri} is not a folder")
    try:
        store.register_dataset(body.name, uri, who.token.id)
    except DatasetNameTaken as exc:
        raise ApiError(409, "dataset_name_taken", f"{exc.name!r} is already the dataset at {exc.uri}") from None
    return dataset_info(body.name, uri)


@router.get("/v1/datasets/{name}/{scene}", response_model=models.SceneDetail, responses=ERRORS)
def get_scene(who: Who, store: StoreDep, name: str, scene: str):
    """A published scene: tracks (canonical label, agreement, label histogram, keyframe, descriptions),
    views with links to their PNG overlays, and its trained field if any."""
    uri = dataset_uri(store, who, name)
    detail = scene_detail(name, uri, scene)  # 404 unless a published scene (its name is checked there)
    if trained_scenes(uri, [scene]):
        fid = field_id(name, scene)
        detail["field"] = {"id": fid, "query_url": f"/v1/fields/{fid}/query"}
    return detail


@router.post(
    "/v1/datasets/{name}/{scene}/export",
    response_model=models.Job,
    status_code=201,
    responses={409: {"model": models.ErrorBody}, **ERRORS},
)
def export_scene(who: Who, store: StoreDep, name: str, scene: str, body: models.ExportRequest):
    """Export a published scene as COCO instances or in the Ref-LERF layout: a job (kind ``export``,
    followed at ``/v1/jobs/{id}``) that runs ``trackref3d dataset export`` on the Ray cluster and
    publishes atomically to ``out``.

    A job rather than a download: a scene of a big capture has thousands of masks (a COCO file of
    tens of MB, a Ref-LERF folder of one PNG per mask), which belong beside the data in storage
    (S3 for a team), not in one long HTTP response a proxy may cut, and not in the service's own
    threads, which answer every other request. The job survives a client that goes away, can be
    cancelled, keeps its log, and writes the counts to ``outputs.summary_uri``. Reading the
    dataset needs read access; ``out`` and its folder (where the summary goes) need write access.
    An existing ``out`` is a 409 unless ``overwrite``.
    """
    uri = dataset_uri(store, who, name)
    scene_uri, _marker = published_scene(uri, scene)
    job, _created = store.create_job(plan_export(body, who, scene_uri))
    return job_out(job)
