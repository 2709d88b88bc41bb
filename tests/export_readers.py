"""Readers of the two export formats, written from their published description (docs/labelling.md,
"Exports") and not from the writer: the COCO file through pycocotools, the reference COCO client,
and the Ref-LERF folder through a small loader of its documented layout.

The tests compare what these readers see with the consensus dataset the export came from.
"""

from __future__ import annotations

import json
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image

from trackref3d.dataset import ConsensusDataset
from trackref3d.rle import from_coco


def check_coco(path: Path, ds: ConsensusDataset) -> dict:
    """Load the COCO file at ``path`` with ``pycocotools.coco.COCO``, check its images, categories and
    annotations against ``ds``, and decode every mask with pycocotools and with ``trackref3d.rle``:
    both must give the mask stored in ``ds``. Returns the counts."""
    from pycocotools.coco import COCO

    coco = COCO(str(path))
    with warnings.catch_warnings():
        # pycocotools 2.0.11 decodes through an __array__ without numpy 2's copy keyword: numpy warns, the masks are right.
        warnings.filterwarnings("ignore", "__array__ implementation", DeprecationWarning)
        return _check_coco(coco, ds)


def _check_coco(coco, ds: ConsensusDataset) -> dict:
    from pycocotools import mask as coco_mask

    tracked = [m for m in ds.masks if m.tracked and m.canonical_label is not None]
    labels = sorted({t.canonical_label for t in ds.tracks})
    assert len(coco.getImgIds()) == len(ds.views)
    assert [coco.cats[i]["name"] for i in sorted(coco.getCatIds())] == labels
    assert len(coco.getAnnIds()) == len(tracked) > 0
    images = {img["view_id"]: img for img in coco.loadImgs(coco.getImgIds())}
    assert [images[v.view_id]["width"] for v in ds.views] == [v.width for v in ds.views]
    by_key = {(m.view_id, m.mask_id): m for m in tracked}
    decoded = 0
    for ann in coco.loadAnns(coco.getAnnIds()):
        img = coco.imgs[ann["image_id"]]
        m = by_key.pop((img["view_id"], ann["mask_id"]))
        assert coco.cats[ann["category_id"]]["name"] == m.canonical_label and ann["track_id"] == m.track_id
        if m.rle is None:
            assert "segmentation" not in ann
            continue
        seg = ann["segmentation"]
        assert seg["size"] == [img["height"], img["width"]]
        theirs = coco.annToMask(ann).astype(bool)  # pycocotools: frPyObjects + decode
        assert np.array_equal(theirs, coco_mask.decode(seg).astype(bool))
        ours = from_coco(seg).decode()
        assert theirs.shape == ours.shape == (img["height"], img["width"])
        assert np.array_equal(theirs, ours) and np.array_equal(ours, m.rle.decode())
        assert ann["area"] == int(coco_mask.area(seg)) == int(ours.sum())
        decoded += 1
    assert not by_key, f"masks without an annotation: {sorted(by_key)}"
    assert decoded > 0
    return {"images": len(coco.imgs), "annotations": len(coco.anns), "categories": len(coco.cats)}


@dataclass
class RefLerfObject:
    frame: str
    view_id: str
    category: str
    sentences: list[str]
    track_id: int
    mask: np.ndarray


def load_ref_lerf(root: Path) -> tuple[dict, list[dict], list[RefLerfObject]]:
    """The ``_SUCCESS`` marker, the frame documents in frame order and every object with its mask,
    read as the layout says: ``json/frame_NNNNN.json`` numbered from 1, each object's
    ``segmentation`` a PNG path relative to the folder, 255 inside."""
    marker = json.loads((root / "_SUCCESS").read_text())
    frames = sorted((root / "json").glob("frame_*.json"))
    assert [p.stem for p in frames] == [f"frame_{k:05d}" for k in range(1, len(frames) + 1)]
    docs, objects = [], []
    for k, path in enumerate(frames, start=1):
        doc = json.loads(path.read_text())
        assert doc["info"]["frame"] == k
        docs.append(doc)
        for obj in doc["objects"]:
            png = Image.open(root / obj["segmentation"])
            assert png.mode == "L" and png.size == (doc["info"]["width"], doc["info"]["height"])
            pixels = np.asarray(png)
            assert set(np.unique(pixels)) <= {0, 255}
            objects.append(
                RefLerfObject(path.stem, doc["info"]["name"], obj["category"], obj["sentence"], obj["track_id"], pixels == 255)
            )
    return marker, docs, objects


def check_ref_lerf(root: Path, ds: ConsensusDataset) -> dict:
    """Read the Ref-LERF folder at ``root`` with :func:`load_ref_lerf` and compare it with ``ds``."""
    marker, docs, objects = load_ref_lerf(root)
    assert [d["info"]["name"] for d in docs] == [v.view_id for v in ds.views]
    tracks = {t.track_id: t for t in ds.tracks}
    masks = {(m.view_id, m.track_id): m for m in ds.masks if m.tracked and m.rle is not None}
    assert len(objects) == len(masks) > 0
    for obj in objects:
        m, t = masks.pop((obj.view_id, obj.track_id)), tracks[obj.track_id]
        assert obj.category == t.canonical_label
        assert obj.sentences == (list(t.descriptions) or [t.canonical_label])
        assert m.rle is not None and np.array_equal(obj.mask, m.rle.decode())
    counts = {"frames": len(docs), "objects": len(objects), "categories": len({o.category for o in objects})}
    assert {k: marker[k] for k in counts} == counts and marker["format"] == "ref-lerf"
    return counts
