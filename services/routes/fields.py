"""``/v1/fields``: the trained fields a token may read (id ``<dataset>:<scene id>``) and text queries on them."""

from __future__ import annotations

from fastapi import APIRouter

from services import models
from services.deps import QueriesDep, StoreDep, Who
from services.errors import ERRORS
from services.fields import field_id, parse_field_id, trained_scenes
from services.routes.datasets import dataset_uri, published_scenes
from trackref3d.dataset.store import field_uri

router = APIRouter(tags=["fields"])


@router.get("/v1/fields", response_model=models.FieldList, responses=ERRORS)
def list_fields(who: Who, store: StoreDep):
    """Trained fields the token may read (id ``<dataset>:<scene id>``)."""
    out = []
    for name, uri in store.datasets().items():
        if who.can(uri):
            for s in trained_scenes(uri, published_scenes(uri)):
                out.append({"id": field_id(name, s), "dataset": name, "scene_id": s, "uri": field_uri(uri, s)})
    return {"fields": out}


@router.post("/v1/fields/{fid}/query", response_model=models.QueryResult, responses=ERRORS)
def query_field(who: Who, store: StoreDep, queries: QueriesDep, fid: str, body: models.QueryRequest):
    """Render the mask of a text query (short or long) on one of the scene's views, with probability stats."""
    name, scene = parse_field_id(fid)
    return queries.query(
        fid, dataset_uri(store, who, name), scene, body.text, body.view, body.threshold, body.lexicon, body.nearest_text
    )
