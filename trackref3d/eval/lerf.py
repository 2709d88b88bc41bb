"""LERF-OVS-style ground truth: one JSON per test frame, evaluated with category queries.

Each file (LangSplat's ``label/<scene>/frame_XXXXX.json``, labelme-like)::

    {"info": {"name": "frame_00041.jpg", "width": 986, "height": 728},
     "objects": [{"category": "cookies", "bbox": [x1, y1, x2, y2],
                  "segmentation": [[x, y], [x, y], ...]}, ...]}

``segmentation`` may also be COCO polygons (``[[x0, y0, x1, y1, ...], ...]``) or a list of
point lists. Polygons are filled at pixel centres and united per category; the frame is the
scene view whose id (or image file name) is the stem of ``info.name``. When the frame's size
differs from the view's but the aspect ratio agrees (within 1%), polygons are scaled to the view.
Each category becomes one query, evaluated in the frames that annotate it.
"""

from __future__ import annotations

import posixpath

import numpy as np

from trackref3d import storage
from trackref3d.errors import FormatError
from trackref3d.eval.base import Query
from trackref3d.eval.groundtruth import fill_polygons
from trackref3d.scene import Scene

GROUP = "category"


def _stem(name: str) -> str:
    return posixpath.splitext(posixpath.basename(name.replace("\\", "/")))[0]


def frame_views(scene: Scene) -> dict[str, str]:
    """``frame name stem -> view id``: view ids and the stems of the views' image files."""
    out: dict[str, str] = {}
    for v in scene.views:
        if v.image_uri:
            out.setdefault(_stem(v.image_uri), v.view_id)
    out.update({v.view_id: v.view_id for v in scene.views})
    return out


def read_lerf_frame(uri: str, raw: object, scene: Scene, views: dict[str, str]) -> tuple[str, dict[str, np.ndarray]]:
    """One frame file: ``(view id, {category: (H, W) bool union})``; FormatError naming ``uri`` and the entry."""
    if not isinstance(raw, dict) or not isinstance(raw.get("info"), dict) or not isinstance(raw.get("objects"), list):
        raise FormatError(uri, 'expected {"info": {"name", "width", "height"}, "objects": [...]}')
    info = raw["info"]
    name, w, h = info.get("name"), info.get("width"), info.get("height")
    if not isinstance(name, str) or not name:
        raise FormatError(uri, "info.name must be the frame's file name")
    if not all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in (w, h)):
        raise FormatError(uri, f"info.width and info.height must be positive integers, got {w!r} x {h!r}")
    view_id = views.get(_stem(name))
    if view_id is None:
        raise FormatError(uri, f"frame {name!r} matches no view of scene {scene.scene_id!r} (by view id or image name)")
    cam = scene.view(view_id).camera
    if abs((w / h) / (cam.width / cam.height) - 1) > 0.01:
        raise FormatError(uri, f"frame is {w}x{h} but view {view_id} is {cam.width}x{cam.height} (a different aspect ratio)")
    masks: dict[str, np.ndarray] = {}
    for k, obj in enumerate(raw["objects"]):
        what = f"objects[{k}]"
        if not isinstance(obj, dict):
            raise FormatError(uri, f"{what}: expected an object with 'category' and 'segmentation'")
        cat = obj.get("category")
        if not isinstance(cat, str) or not cat.strip():
            raise FormatError(uri, f"{what}: 'category' must be a non-empty string")
        box = obj.get("bbox")
        if box is not None:
            flat = np.asarray(box, dtype=object).ravel() if isinstance(box, list) else None
            if flat is None or len(flat) != 4 or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in flat):
                raise FormatError(uri, f"{what} ({cat!r}): 'bbox' must be [x1, y1, x2, y2]")
        if "segmentation" not in obj:
            raise FormatError(uri, f"{what} ({cat!r}): no 'segmentation'")
        try:
            m = fill_polygons(obj["segmentation"], cam.height, cam.width, source_size=(w, h))
        except ValueError as exc:
            raise FormatError(uri, f"{what} ({cat!r}): bad segmentation: {exc}") from exc
        masks[cat] = masks[cat] | m if cat in masks else m
    return view_id, masks


def read_lerf_ovs(uri: str, scene: Scene) -> list[Query]:
    """Every ``*.json`` frame file of a LERF-OVS label folder, as one category query per category.

    Raises:
        FormatError: a malformed file, a frame that matches no view, two files for one view.
        StorageError: the folder cannot be read or holds no JSON file.
    """
    uri = storage.normalize(uri)
    names = [n for n in storage.list_dir(uri) if n.lower().endswith(".json")]
    if not names:
        raise FormatError(uri, "holds no frame JSON files (expected frame_XXXXX.json with info and objects)")
    views = frame_views(scene)
    per_cat: dict[str, dict[str, np.ndarray]] = {}
    seen: dict[str, str] = {}
    for name in names:
        file_uri = storage.join(uri, name)
        view_id, masks = read_lerf_frame(file_uri, storage.read_json(file_uri), scene, views)
        if view_id in seen:
            raise FormatError(file_uri, f"view {view_id} is annotated twice (also by {seen[view_id]})")
        seen[view_id] = name
        for cat, m in masks.items():
            per_cat.setdefault(cat, {})[view_id] = m
    order = {v.view_id: i for i, v in enumerate(scene.views)}
    return [
        Query(
            cat,
            GROUP,
            masks=dict(sorted(m.items(), key=lambda kv: order[kv[0]])),
            target=cat,
            category=cat,
            id=f"category:{cat}",
            source=f"{uri} (category {cat!r})",
        )
        for cat, m in per_cat.items()
    ]
