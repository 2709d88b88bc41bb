"""2D ground truth from files: polygons (COCO or point lists), mask images, COCO RLE.

Polygons are filled by ``trackref3d.rle.polygons_to_mask``: a pixel is inside when its
centre ``(u + 0.5, v + 0.5)`` is (even-odd rule per polygon, union over polygons).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from trackref3d import storage
from trackref3d.errors import FormatError, StorageError
from trackref3d.rle import decode, from_coco, polygons_to_mask


def _is_number(v: object) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _is_point(v: object) -> bool:
    return isinstance(v, (list, tuple)) and len(v) == 2 and all(_is_number(c) for c in v)


def polygon_list(seg: object) -> list[list[float]]:
    """Flat COCO polygons ``[[x0, y0, x1, y1, ...], ...]`` from any of the accepted forms.

    Accepted: COCO polygons (a list of flat coordinate lists), one polygon as a list of
    ``[x, y]`` points (LERF-OVS, labelme), or a list of such point lists. ValueError otherwise.
    """
    if not isinstance(seg, (list, tuple)) or not seg:
        raise ValueError("a segmentation must be a non-empty list of polygons")
    if all(_is_point(p) for p in seg):
        return [[float(c) for p in seg for c in p]]
    out = []
    for k, poly in enumerate(seg):
        if isinstance(poly, (list, tuple)) and poly and all(_is_point(p) for p in poly):
            out.append([float(c) for p in poly for c in p])
        elif isinstance(poly, (list, tuple)) and all(_is_number(c) for c in poly):
            out.append([float(c) for c in poly])
        else:
            raise ValueError(f"polygon {k} is neither a flat [x0, y0, x1, y1, ...] list nor a list of [x, y] points")
    return out


def fill_polygons(seg: object, height: int, width: int, *, source_size: tuple[int, int] | None = None) -> np.ndarray:
    """(height, width) bool union of the polygons; ``source_size = (w, h)`` they were drawn at, scaled to fit.

    ValueError for a malformed segmentation (wrong nesting, fewer than 3 points, non-finite).
    """
    polys = polygon_list(seg)
    if source_size is not None and source_size != (width, height):
        sx, sy = width / source_size[0], height / source_size[1]
        polys = [[c * (sx if i % 2 == 0 else sy) for i, c in enumerate(p)] for p in polys]
    return polygons_to_mask(polys, height, width)


def read_mask_image(uri: str, height: int, width: int) -> np.ndarray:
    """(H, W) bool mask from an image: non-zero pixels (8-bit images: > 127); the first channel of colour images.

    FormatError naming ``uri`` when it is not an image or not ``width x height``.
    """
    try:
        m = storage.read_image(uri)
    except StorageError as exc:
        raise FormatError(uri, f"cannot read the mask image: {exc.problem}") from exc
    if m.ndim == 3:
        m = m[:, :, 0]
    if m.shape != (height, width):
        raise FormatError(uri, f"mask is {m.shape[1]}x{m.shape[0]}, the view is {width}x{height}")
    if m.dtype == np.uint8 and m.max(initial=0) > 1:
        return m > 127
    return m > 0


def rle_mask(obj: object, height: int, width: int, where: str) -> np.ndarray:
    """(H, W) bool mask of a COCO RLE ``{"size": [h, w], "counts": ...}``; FormatError when malformed or mis-sized."""
    rle = from_coco(obj, where)
    if (rle.height, rle.width) != (height, width):
        raise FormatError(where, f"RLE size is {rle.width}x{rle.height}, the view is {width}x{height}")
    return decode(rle)


def resolve(base_uri: str, path: str) -> str:
    """``path`` relative to the folder of ``base_uri`` unless it is absolute or a URI."""
    if "://" in path or path.startswith("/"):
        return path
    return storage.join(storage.parent(base_uri), path)


def union(masks: Sequence[np.ndarray]) -> np.ndarray:
    out = masks[0].copy()
    for m in masks[1:]:
        out |= m
    return out
