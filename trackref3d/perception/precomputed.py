"""Bring-your-own detections: ``precomputed:PATH`` reads what another detector produced.

``PATH`` (local, ``file://`` or ``s3://``) is one of:

- a **Parquet** file (``.parquet``) as written by ``trackref3d detect`` (see
  :mod:`trackref3d.perception.records`);
- a **COCO JSON** file for the whole scene: ``images`` (``id``, ``file_name``, ``width``,
  ``height``), ``annotations`` (``image_id``, ``category_id``, ``bbox`` ``[x, y, w, h]``,
  optional ``segmentation`` as RLE ``{"size", "counts"}`` with counts a list or a compressed
  string, or polygons ``[[x0, y0, ...], ...]``, optional ``score``, default 1.0) and
  ``categories`` (``id``, ``name``). Images are matched to scene views by the stem of
  ``file_name`` (``images/0001.jpg`` -> view ``0001``);
- a **folder of COCO JSON files**, one per view, named ``<view_id>.json``, each with exactly
  one entry in ``images``.

Within one image, either every annotation has a segmentation or none has (masks None).
Anything malformed raises :class:`~trackref3d.errors.FormatError` naming the file and the
problem. ``detect`` checks that each view's recorded size matches its image.
"""

from __future__ import annotations

import posixpath
from collections.abc import Sequence

import numpy as np

from trackref3d import storage
from trackref3d.errors import ConfigError, FormatError
from trackref3d.perception.base import check_image
from trackref3d.perception.records import ViewDetections, from_table
from trackref3d.rle import RLE, encode, from_coco, polygons_to_mask


def _stem(name: str) -> str:
    base = posixpath.basename(str(name).replace("\\", "/"))
    return base.rsplit(".", 1)[0] if "." in base else base


def _need(obj: dict, key: str, types, where: str, what: str):
    if not isinstance(obj, dict) or key not in obj:
        raise FormatError(where, f"{what} has no '{key}'")
    value = obj[key]
    if not isinstance(value, types) or isinstance(value, bool):
        raise FormatError(where, f"{what}: '{key}' has the wrong type ({type(value).__name__})")
    return value


def parse_coco(doc: object, where: str, *, single_view: str | None = None) -> dict[str, ViewDetections]:
    """Views by id from a parsed COCO document; ``single_view`` names the only image's view."""
    if not isinstance(doc, dict):
        raise FormatError(where, "a COCO file must be a JSON object with images, annotations and categories")
    images = _need(doc, "images", list, where, "the file")
    annotations = _need(doc, "annotations", list, where, "the file")
    categories = _need(doc, "categories", list, where, "the file")
    names: dict[int, str] = {}
    for k, c in enumerate(categories):
        cid = _need(c, "id", int, where, f"categories[{k}]")
        names[cid] = str(_need(c, "name", str, where, f"categories[{k}]"))
    if single_view is not None and len(images) != 1:
        raise FormatError(where, f"a per-view file must list exactly one image, found {len(images)}")
    by_id: dict[int, tuple[str, int, int]] = {}
    for k, im in enumerate(images):
        what = f"images[{k}]"
        iid = _need(im, "id", int, where, what)
        w, h = _need(im, "width", int, where, what), _need(im, "height", int, where, what)
        if w <= 0 or h <= 0:
            raise FormatError(where, f"{what}: width and height must be positive, got {w}x{h}")
        view = single_view if single_view is not None else _stem(_need(im, "file_name", str, where, what))
        if iid in by_id:
            raise FormatError(where, f"{what}: image id {iid} appears twice")
        if view in {v for v, _, _ in by_id.values()}:
            raise FormatError(where, f"{what}: two images map to view {view!r}")
        by_id[iid] = (view, h, w)
    grouped: dict[int, list[tuple[list[float], str, float, RLE | None]]] = {iid: [] for iid in by_id}
    for k, a in enumerate(annotations):
        what = f"annotations[{k}]"
        iid = _need(a, "image_id", int, where, what)
        if iid not in by_id:
            raise FormatError(where, f"{what}: image_id {iid} is not in images")
        cid = _need(a, "category_id", int, where, what)
        if cid not in names:
            raise FormatError(where, f"{what}: unknown category_id {cid}")
        _, h, w = by_id[iid]
        mask = _segmentation(a.get("segmentation"), h, w, where, what)
        if "bbox" in a:
            bbox = a["bbox"]
            if not (
                isinstance(bbox, list)
                and len(bbox) == 4
                and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in bbox)
            ):
                raise FormatError(where, f"{what}: bbox must be [x, y, width, height] numbers, got {bbox!r}")
            if not all(np.isfinite(bbox)) or bbox[2] < 0 or bbox[3] < 0:
                raise FormatError(where, f"{what}: bbox {bbox} has a negative or non-finite size")
            box = [float(bbox[0]), float(bbox[1]), float(bbox[0] + bbox[2]), float(bbox[1] + bbox[3])]
        elif mask is not None and mask.area():
            x, y, bw, bh = mask.bbox()
            box = [float(x), float(y), float(x + bw), float(y + bh)]
        else:
            raise FormatError(where, f"{what}: needs a bbox or a non-empty segmentation")
        score = a.get("score", 1.0)
        if not isinstance(score, (int, float)) or isinstance(score, bool) or not np.isfinite(score):
            raise FormatError(where, f"{what}: score must be a number, got {score!r}")
        grouped[iid].append((box, names[cid], float(score), mask))
    out: dict[str, ViewDetections] = {}
    for iid, (view, h, w) in by_id.items():
        dets = grouped[iid]
        has = [d[3] is not None for d in dets]
        masks = [d[3] for d in dets if d[3] is not None]  # all of them when all(has)
        if any(has) and not all(has):
            raise FormatError(where, f"image id {iid} ({view}): some annotations have a segmentation and others do not")
        out[view] = ViewDetections(
            view,
            (h, w),
            np.array([d[0] for d in dets], dtype=np.float32).reshape(-1, 4),
            tuple(d[1] for d in dets),
            np.array([d[2] for d in dets], dtype=np.float32),
            tuple(masks) if dets and all(has) else None,
        )
    return out


def _segmentation(seg: object, h: int, w: int, where: str, what: str) -> RLE | None:
    if seg is None:
        return None
    if isinstance(seg, dict):
        size = seg.get("size")
        if isinstance(size, list) and len(size) == 2 and list(size) != [h, w]:
            raise FormatError(where, f"{what}: the RLE mask is {size[1]}x{size[0]} but its image is {w}x{h}")
        return from_coco(seg, f"{where} ({what})")
    if isinstance(seg, list):
        try:
            return encode(polygons_to_mask(seg, h, w))
        except (ValueError, TypeError) as exc:
            raise FormatError(where, f"{what}: bad polygon segmentation ({exc})") from exc
    raise FormatError(where, f"{what}: segmentation must be an RLE object or a list of polygons")


def read_precomputed(path: str, where: str | None = None) -> dict[str, ViewDetections]:
    """All views of a Parquet file, COCO JSON file or folder of per-view COCO files."""
    where = where or f"precomputed:{path}"
    if not path:
        raise ConfigError(where, "needs the path of a detections file or folder (precomputed:PATH)")
    if not storage.exists(path):
        raise ConfigError(where, f"{path} does not exist")
    if storage.is_dir(path):
        files = [n for n in storage.list_dir(path) if n.lower().endswith(".json")]
        if not files:
            raise ConfigError(where, f"{path} holds no .json files")
        out: dict[str, ViewDetections] = {}
        for name in files:
            uri = storage.join(path, name)
            out.update(parse_coco(storage.read_json(uri), uri, single_view=_stem(name)))
        return out
    if path.lower().endswith(".parquet"):
        return from_table(storage.read_parquet(path), path)
    return parse_coco(storage.read_json(path), path)


class PrecomputedDetections:
    """A Detector that returns detections read from a file; it needs the view ids.

    ``device``, ``dtype`` and ``batch_size`` are accepted and ignored, so one command line
    serves every detector; any other option is a ConfigError."""

    def __init__(self, path: str, *, where: str | None = None, device=None, dtype=None, batch_size=None, **options):
        self.where = where or f"precomputed:{path}"
        if options:
            raise ConfigError(self.where, f"precomputed takes no options, got {', '.join(sorted(options))}")
        self.path = path
        self.views = read_precomputed(path, self.where)

    def detect(self, images: Sequence[np.ndarray], view_ids: Sequence[str] | None = None) -> list[ViewDetections]:
        if view_ids is None:
            raise ConfigError(self.where, "precomputed detections are matched by view id: pass view_ids")
        if len(view_ids) != len(images):
            raise ValueError(f"{self.where}: {len(images)} images but {len(view_ids)} view ids")
        out = []
        for image, vid in zip(images, view_ids):
            image = check_image(image, f"{self.where} view {vid}")
            det = self.views.get(str(vid))
            if det is None:
                raise FormatError(self.path, f"has no detections for view {vid!r} (it lists {len(self.views)} views)")
            if det.image_size != image.shape[:2]:
                h, w = det.image_size
                raise FormatError(
                    self.path, f"view {vid}: recorded image size {w}x{h} but the image is {image.shape[1]}x{image.shape[0]}"
                )
            out.append(det)
        return out

    __call__ = detect
