"""What the API shows of a published scene: its tracks and views as JSON, its masks as PNG overlays.

Datasets are read with :func:`trackref3d.dataset.read_dataset` and kept in a small cache keyed by
the scene's ``_SUCCESS`` marker, so a re-published scene is read again and an unchanged one is not.
Colours are a function of the track id, the same in every view, overlay and thumbnail.
"""

from __future__ import annotations

import colorsys
import threading
from collections import OrderedDict

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from services.auth import ApiError
from trackref3d import storage
from trackref3d.errors import TrackRef3DError
from trackref3d.language.colors import erode

_CACHE: OrderedDict[tuple[str, bytes], object] = OrderedDict()
_CACHE_LOCK = threading.Lock()
CACHED_SCENES = 8
THUMBNAIL_PX = 160


def track_color(track_id: int) -> tuple[int, int, int]:
    """A distinct, stable colour per track (golden-ratio hues); grey for untracked masks (-1)."""
    if track_id < 0:
        return (150, 150, 150)
    r, g, b = colorsys.hsv_to_rgb((track_id * 0.618033988749895) % 1.0, 0.75, 0.95)
    return (int(r * 255), int(g * 255), int(b * 255))


def hex_color(track_id: int) -> str:
    return "#{:02x}{:02x}{:02x}".format(*track_color(track_id))


def published_scene(dataset_uri: str, scene_id: str) -> tuple[str, bytes]:
    """``<dataset_uri>/<scene_id>`` and its ``_SUCCESS`` marker; ApiError 404 unless a published scene."""
    from trackref3d.dataset.store import check_name

    try:
        check_name(scene_id, "scene id")
    except TrackRef3DError:
        raise ApiError(404, "not_found", f"no scene {scene_id!r} in this dataset") from None
    uri = storage.join(dataset_uri, scene_id)
    try:
        return uri, storage.read_bytes(storage.join(uri, storage.SUCCESS_MARKER))
    except TrackRef3DError:
        raise ApiError(404, "not_found", f"{uri} is not a published scene") from None


def load_scene_dataset(dataset_uri: str, scene_id: str):
    """The ConsensusDataset of ``<dataset_uri>/<scene_id>`` (cached); ApiError 404 if not published."""
    from trackref3d.dataset import read_dataset

    key = published_scene(dataset_uri, scene_id)
    uri = key[0]
    with _CACHE_LOCK:
        if key in _CACHE:
            _CACHE.move_to_end(key)
            return _CACHE[key]
    try:
        ds = read_dataset(uri)
    except TrackRef3DError as exc:
        raise ApiError(422, "unreadable_dataset", str(exc)) from None
    with _CACHE_LOCK:
        _CACHE[key] = ds
        while len(_CACHE) > CACHED_SCENES:
            _CACHE.popitem(last=False)
    return ds


def scene_detail(name: str, dataset_uri: str, scene_id: str) -> dict:
    """The API's ``SceneDetail`` of a published scene (``field`` None: the caller knows about fields);
    tracks by id, each with its place in the least-certain-first order (``certainty_rank``)."""
    from trackref3d.dataset.certainty import certainty_ranks, few_views

    ds = load_scene_dataset(dataset_uri, scene_id)
    base = f"/v1/datasets/{name}/{scene_id}"
    per_view: dict[str, int] = {}
    for m in ds.masks:
        per_view[m.view_id] = per_view.get(m.view_id, 0) + 1
    views = [
        {
            "view_id": v.view_id,
            "width": v.width,
            "height": v.height,
            "masks": per_view.get(v.view_id, 0),
            "image_url": f"{base}/views/{v.view_id}/image.png",
            "overlay_url": f"{base}/views/{v.view_id}/overlay.png",
        }
        for v in ds.views
    ]
    ranks = certainty_ranks(ds.tracks)
    tracks = [
        {
            "track_id": t.track_id,
            "color": hex_color(t.track_id),
            "canonical_label": t.canonical_label,
            "agreement": float(t.agreement),
            "label_histogram": {k: int(n) for k, n in t.label_histogram.items()},
            "keyframe_view": t.keyframe_view,
            "n_views": int(t.n_views),
            "few_views": few_views(t),
            "certainty_rank": ranks[t.track_id],
            "descriptions": list(t.descriptions),
            "thumbnail_url": f"{base}/tracks/{t.track_id}/thumbnail.png" if t.keyframe_view else None,
        }
        for t in ds.tracks
    ]
    return {
        "dataset": name,
        "scene_id": scene_id,
        "uri": storage.join(dataset_uri, scene_id),
        "counts": ds.counts(),
        "backends": ds.backends,
        "views": views,
        "tracks": tracks,
        "field": None,
    }


def _view(ds, view_id: str):
    try:
        return ds.view(view_id)
    except KeyError:
        raise ApiError(404, "not_found", f"scene {ds.scene_id!r} has no view {view_id!r}") from None


def view_image(ds, view_id: str) -> np.ndarray:
    """The view's RGB image ``(H, W, 3)`` uint8; a grey canvas when the image cannot be read."""
    v = _view(ds, view_id)
    if v.image_uri:
        try:
            img = storage.read_image(v.image_uri, mode="RGB")
            if img.shape[:2] == (v.height, v.width):
                return img
        except TrackRef3DError:
            pass
    return np.full((v.height, v.width, 3), 64, np.uint8)


def png(array: np.ndarray) -> bytes:
    return storage.encode_image(array, ".png")


def _font(size: int):
    try:
        return ImageFont.load_default(size=size)
    except (TypeError, OSError):  # a Pillow without FreeType: the bitmap font
        return ImageFont.load_default()


def overlay(ds, view_id: str, *, highlight: int | None = None, labels: bool = True) -> np.ndarray:
    """The view with its masks blended in their tracks' colours and labelled with canonical labels.

    ``highlight``: that track stands out (others dimmed). Returns ``(H, W, 3)`` uint8.
    """
    from trackref3d.dataset.store import mask_array

    image = view_image(ds, view_id).astype(np.float32)
    masks = [m for m in ds.masks_in(view_id) if m.rle is not None]
    if highlight is not None:
        image *= 0.55
    for m in sorted(masks, key=lambda m: -(m.area or 0)):  # small masks last, on top
        mask = mask_array(ds, m)
        alpha = 0.55 if highlight is None or m.track_id == highlight else 0.12
        color = np.array(track_color(m.track_id), np.float32)
        image[mask] = (1 - alpha) * image[mask] + alpha * color
        image[_outline(mask)] = color
    out = Image.fromarray(np.clip(image, 0, 255).astype(np.uint8))
    if labels:
        draw = ImageDraw.Draw(out)
        font = _font(max(10, min(out.size) // 24))
        for m in masks:
            if highlight is not None and m.track_id != highlight:
                continue
            text = m.canonical_label or f"({m.raw_label})"
            x, y = int(m.bbox[0]), int(m.bbox[1])
            box = draw.textbbox((x, y), text, font=font)
            shift = max(0, box[3] - out.size[1]), max(0, box[2] - out.size[0])
            at = x - shift[1], y - shift[0]  # float: a text box may have fractional edges
            box = draw.textbbox(at, text, font=font)
            draw.rectangle((box[0] - 2, box[1] - 1, box[2] + 2, box[3] + 1), fill=track_color(m.track_id))
            draw.text(at, text, fill=(0, 0, 0), font=font)
    return np.asarray(out)


def _outline(mask: np.ndarray) -> np.ndarray:
    """The mask's one-pixel border."""
    return mask & ~erode(mask)


def thumbnail(ds, track_id: int) -> np.ndarray:
    """The track's keyframe, cropped around its mask (outlined), at most 160 px a side."""
    from trackref3d.dataset.store import mask_array

    try:
        track = ds.track(track_id)
    except KeyError:
        track = None
    if track is None or not track.keyframe_view:
        raise ApiError(404, "not_found", f"scene {ds.scene_id!r} has no track {track_id} with a keyframe")
    image = view_image(ds, track.keyframe_view).copy()
    mask_row = next((m for m in ds.masks_in(track.keyframe_view) if m.track_id == track_id), None)
    h, w = image.shape[:2]
    x1, y1, x2, y2 = 0, 0, w, h
    if mask_row is not None:
        mask = mask_array(ds, mask_row)
        image[_outline(mask)] = track_color(track_id)
        ys, xs = np.nonzero(mask)
        if len(xs):
            pad = max(4, int(0.15 * max(xs.max() - xs.min(), ys.max() - ys.min())))
            x1, y1 = max(0, xs.min() - pad), max(0, ys.min() - pad)
            x2, y2 = min(w, xs.max() + pad + 1), min(h, ys.max() + pad + 1)
    crop = Image.fromarray(image[y1:y2, x1:x2])
    crop.thumbnail((THUMBNAIL_PX, THUMBNAIL_PX))
    return np.asarray(crop)
