"""A published scene's PNG renders, under ``/v1/datasets/{name}/{scene}/``: a view's image and its
track overlay, a track's keyframe thumbnail. Errors are still JSON."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Query, Response

from services import models
from services.deps import StoreDep, Who
from services.errors import ERRORS_AS_JSON
from services.routes.datasets import dataset_uri
from services.scenes import load_scene_dataset, overlay, png, thumbnail, view_image

router = APIRouter(tags=["datasets"])
PNG: dict[int | str, dict[str, Any]] = {200: {"content": {"image/png": {}}, "description": "A PNG image."}}


@router.get("/v1/datasets/{name}/{scene}/views/{view}/overlay.png", response_class=Response, responses={**PNG, **ERRORS_AS_JSON})
def view_overlay(who: Who, store: StoreDep, name: str, scene: str, view: str, q: Annotated[models.OverlayQuery, Query()]):
    """The view with its masks coloured by track and labelled with canonical labels."""
    ds = load_scene_dataset(dataset_uri(store, who, name), scene)
    return Response(png(overlay(ds, view, highlight=q.track, labels=q.labels)), media_type="image/png")


@router.get("/v1/datasets/{name}/{scene}/views/{view}/image.png", response_class=Response, responses={**PNG, **ERRORS_AS_JSON})
def view_picture(who: Who, store: StoreDep, name: str, scene: str, view: str):
    """The view's image."""
    ds = load_scene_dataset(dataset_uri(store, who, name), scene)
    return Response(png(view_image(ds, view)), media_type="image/png")


@router.get(
    "/v1/datasets/{name}/{scene}/tracks/{track}/thumbnail.png", response_class=Response, responses={**PNG, **ERRORS_AS_JSON}
)
def track_thumbnail(who: Who, store: StoreDep, name: str, scene: str, track: int):
    """The track's keyframe, cropped around its mask."""
    ds = load_scene_dataset(dataset_uri(store, who, name), scene)
    return Response(png(thumbnail(ds, track)), media_type="image/png")
