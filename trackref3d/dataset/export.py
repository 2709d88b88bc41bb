"""Exports of a consensus dataset for other tools: COCO instance JSON and the Ref-LERF layout.

**COCO** (:func:`to_coco`, :func:`write_coco`): ``images`` (``id`` 1.. in capture order,
``file_name`` = view id + the image's extension, so ``precomputed:`` and any COCO reader that
matches images by file stem find the view; ``width``, ``height``, plus ``view_id`` and
``image_uri``), ``categories`` (one per canonical label, sorted, ``id`` 1..), ``annotations``
(one per tracked mask: ``segmentation`` as RLE ``{"size": [h, w], "counts"}`` with counts the
compressed string of pycocotools or, with ``compressed=False``, the list of run lengths;
``area``; ``bbox`` ``[x, y, w, h]`` from the detector box; ``iscrowd`` 0; ``score``; and the
extra fields ``track_id``, ``mask_id``, ``raw_label``, ``cluster_label``), and a top-level
``tracks`` list (canonical label, agreement, keyframe view, descriptions, aliases). Untracked
detections have no canonical label and are left out.

**Ref-LERF** (:func:`write_ref_lerf`, published atomically with ``_SUCCESS``)::

    <out>/json/frame_00001.json       one per view, frames numbered 1.. in capture order:
                                      {"info": {"name": view_id, "frame", "width", "height", "image_uri"},
                                       "objects": [{"category", "segmentation", "sentence": [...],
                                                    "track_id", "aliases"}]}
    <out>/gt_mask/frame_00001/track_0003.png   8-bit mask, 255 inside (``segmentation`` is this path,
                                               relative to ``<out>``)

``category`` is the track's canonical label; ``sentence`` its descriptions, short to long (the
canonical label alone when it has none).
"""

from __future__ import annotations

import posixpath
from typing import Any

from trackref3d import __version__, storage
from trackref3d.dataset.records import ConsensusDataset, MaskRecord
from trackref3d.dataset.store import SCHEMA_VERSION

REF_LERF_JSON = "json"
REF_LERF_MASKS = "gt_mask"


def _file_name(view_id: str, image_uri: str | None) -> str:
    ext = posixpath.splitext(str(image_uri))[1] if image_uri else ""
    return f"{view_id}{ext or '.png'}"


def to_coco(ds: ConsensusDataset, *, compressed: bool = True) -> dict:
    """The dataset as one COCO instance-segmentation document (see the module docstring)."""
    images, image_ids = [], {}
    for k, v in enumerate(ds.views, start=1):
        image_ids[v.view_id] = k
        images.append(
            {
                "id": k,
                "file_name": _file_name(v.view_id, v.image_uri),
                "width": v.width,
                "height": v.height,
                "view_id": v.view_id,
                "image_uri": v.image_uri,
            }
        )
    labels = sorted({t.canonical_label for t in ds.tracks})
    category_ids = {name: j for j, name in enumerate(labels, start=1)}
    annotations: list[dict[str, Any]] = []
    for m in ds.masks:
        if not m.tracked or m.canonical_label is None:
            continue
        x1, y1, x2, y2 = m.bbox
        ann = {
            "id": len(annotations) + 1,
            "image_id": image_ids[m.view_id],
            "category_id": category_ids[m.canonical_label],
            "bbox": [x1, y1, x2 - x1, y2 - y1],
            "iscrowd": 0,
            "score": m.score,
            "track_id": m.track_id,
            "mask_id": m.mask_id,
            "raw_label": m.raw_label,
            "cluster_label": m.cluster_label,
        }
        if m.rle is not None:
            ann["segmentation"] = m.rle.to_coco(compressed=compressed)
            ann["area"] = m.rle.area()
        else:
            ann["area"] = float((x2 - x1) * (y2 - y1))
        annotations.append(ann)
    tracks = [
        {
            "track_id": t.track_id,
            "category_id": category_ids[t.canonical_label],
            "canonical_label": t.canonical_label,
            "agreement": t.agreement,
            "keyframe_view": t.keyframe_view,
            "n_views": t.n_views,
            "descriptions": list(t.descriptions),
            "aliases": list(t.aliases),
        }
        for t in ds.tracks
    ]
    return {
        "info": {
            "description": f"trackref3d consensus dataset {ds.name}/{ds.scene_id}",
            "version": str(SCHEMA_VERSION),
            "trackref3d_version": __version__,
            "scene_id": ds.scene_id,
            "scene_hash": ds.scene_hash,
        },
        "images": images,
        "categories": [{"id": category_ids[n], "name": n, "supercategory": ""} for n in labels],
        "annotations": annotations,
        "tracks": tracks,
    }


def write_coco(ds: ConsensusDataset, uri: str, *, compressed: bool = True) -> str:
    """Write :func:`to_coco` as one JSON file at ``uri`` (local: temp file + rename; S3: one PUT)."""
    storage.write_json(uri, to_coco(ds, compressed=compressed), indent=None)
    return uri


def frame_name(index: int) -> str:
    """``frame_00001`` for the first view (Ref-LERF numbering starts at 1)."""
    return f"frame_{index:05d}"


def ref_lerf_documents(ds: ConsensusDataset) -> dict[str, tuple[dict, list[tuple[str, MaskRecord]]]]:
    """Per frame name: its JSON document and the ``(relative mask path, mask)`` pairs it refers to."""
    by_view: dict[str, list[MaskRecord]] = {}
    for m in ds.masks:
        if m.tracked and m.rle is not None:
            by_view.setdefault(m.view_id, []).append(m)
    tracks = {t.track_id: t for t in ds.tracks}
    out = {}
    for k, v in enumerate(ds.views, start=1):
        frame = frame_name(k)
        objects, files = [], []
        for m in by_view.get(v.view_id, []):
            t = tracks[m.track_id]
            path = f"{REF_LERF_MASKS}/{frame}/track_{m.track_id:04d}.png"
            objects.append(
                {
                    "category": t.canonical_label,
                    "segmentation": path,
                    "sentence": list(t.descriptions) or [t.canonical_label],
                    "track_id": t.track_id,
                    "aliases": list(t.aliases),
                }
            )
            files.append((path, m))
        info = {"name": v.view_id, "frame": k, "width": v.width, "height": v.height, "image_uri": v.image_uri}
        out[frame] = ({"info": info, "objects": objects}, files)
    return out


def write_ref_lerf(ds: ConsensusDataset, uri: str, *, overwrite: bool = False) -> str:
    """Publish the Ref-LERF layout of ``ds`` at ``uri`` (atomically: ``_SUCCESS`` last); returns ``uri``."""
    docs = ref_lerf_documents(ds)
    with storage.publish(uri, overwrite=overwrite) as stage:
        for frame, (doc, files) in docs.items():
            storage.write_json(stage.path(REF_LERF_JSON, f"{frame}.json"), doc)
            for path, m in files:
                if m.rle is None:  # ref_lerf_documents lists only masks with an RLE
                    raise ValueError(f"mask {m.mask_id} of view {m.view_id!r} has no RLE")
                storage.write_image(stage.path(*path.split("/")), m.rle.decode())
    return stage.destination
