"""``/v1/fields``: the trained fields a token may read (id ``<dataset>:<scene id>``) and text queries on them."""

from __future__ import annotations

from fastapi import APIRouter

from services import models
from services.deps import QueriesDep, StoreDep, Who
from services.errors import ERRORS
from services.fields import field_id, field_states, parse_field_id, training_of
from services.routes.datasets import dataset_uri, published_scenes
from trackref3d.dataset.store import field_uri
from trackref3d.field.publish import PUBLISHED

router = APIRouter(tags=["fields"])


@router.get("/v1/fields", response_model=models.FieldList, responses=ERRORS)
def list_fields(who: Who, store: StoreDep):
    """Published fields the token may read (id ``<dataset>:<scene id>``), and those a run is training
    (``status`` ``training`` until the first one is published; ``training`` gives the run's step)."""
    out = []
    for name, uri in store.datasets().items():
        if who.can(uri):
            for s, state in field_states(uri, published_scenes(uri)).items():
                published = state.status == PUBLISHED
                steps = (state.manifest or {}).get("steps") if published else None
                out.append(
                    {
                        "id": field_id(name, s),
                        "dataset": name,
                        "scene_id": s,
                        "uri": field_uri(uri, s),
                        "status": "published" if published else "training",
                        "steps": steps,
                        "training": training_of(s, state),
                    }
                )
    return {"fields": out}


@router.post("/v1/fields/{fid}/query", response_model=models.QueryResult, responses=ERRORS)
def query_field(who: Who, store: StoreDep, queries: QueriesDep, fid: str, body: models.QueryRequest):
    """Render the mask of a text query (short or long) on one of the scene's views, with probability stats."""
    name, scene = parse_field_id(fid)
    return queries.query(
        fid, dataset_uri(store, who, name), scene, body.text, body.view, body.threshold, body.lexicon, body.nearest_text
    )
