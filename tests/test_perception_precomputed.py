"""Bring-your-own detections: COCO JSON (RLE and polygons), per-view folders, Parquet."""

from __future__ import annotations

import json

import numpy as np
import pytest

from trackref3d import storage
from trackref3d.errors import ConfigError, FormatError
from trackref3d.perception import load_detector, to_table
from trackref3d.perception.records import ViewDetections
from trackref3d.rle import encode
from trackref3d.scene import load_scene

from sample_data import sample

H, W = 480, 270


@pytest.fixture(scope="module")
def fox():
    scene = load_scene(str(sample("fox")))
    return [scene.load_image(i) for i in range(2)], [v.view_id for v in scene.views[:2]]


def _rect(x0, y0, x1, y1):
    m = np.zeros((H, W), bool)
    m[y0:y1, x0:x1] = True
    return m


def _coco():
    r1 = encode(_rect(10, 20, 110, 220))
    r2 = encode(_rect(50, 60, 90, 100))
    return {
        "images": [
            {"id": 7, "file_name": "images/0001.jpg", "width": W, "height": H},
            {"id": 8, "file_name": "0002.png", "width": W, "height": H},
        ],
        "annotations": [
            {
                "image_id": 7,
                "category_id": 1,
                "bbox": [10, 20, 100, 200],
                "score": 0.9,
                "segmentation": r1.to_coco(compressed=True),
            },
            {
                "image_id": 7,
                "category_id": 2,
                "bbox": [50, 60, 40, 40],
                "score": 0.4,
                "segmentation": r2.to_coco(compressed=False),
            },
            # the same rectangles as polygons, on the second image
            {"image_id": 8, "category_id": 1, "bbox": [10, 20, 100, 200], "segmentation": [[10, 20, 110, 20, 110, 220, 10, 220]]},
            {"image_id": 8, "category_id": 2, "segmentation": [[50, 60, 90, 60, 90, 100, 50, 100]]},
        ],
        "categories": [{"id": 1, "name": "fox"}, {"id": 2, "name": "ear"}],
    }


def test_coco_rle_and_polygons_decode_to_the_same_masks(tmp_path, fox):
    images, ids = fox
    path = tmp_path / "dets.json"
    path.write_text(json.dumps(_coco()))
    det = load_detector(f"precomputed:{path}")
    a, b = det.detect(images, ids)
    assert (a.view_id, b.view_id) == ("0001", "0002")
    assert a.labels == b.labels == ("fox", "ear")
    assert np.array_equal(a.mask_array(), b.mask_array())
    assert np.array_equal(a.mask_array()[0], _rect(10, 20, 110, 220))
    assert a.boxes.tolist() == [[10, 20, 110, 220], [50, 60, 90, 100]]
    assert b.boxes.tolist() == a.boxes.tolist()  # b's second box comes from its mask
    assert a.scores.tolist() == pytest.approx([0.9, 0.4]) and b.scores.tolist() == [1.0, 1.0]
    with pytest.raises(ConfigError, match="pass view_ids"):
        det.detect(images)


def test_per_view_folder_and_parquet(tmp_path, fox):
    images, ids = fox
    doc = _coco()
    folder = tmp_path / "per_view"
    folder.mkdir()
    for img, vid in zip(doc["images"], ids):
        one = {**doc, "images": [img], "annotations": [a for a in doc["annotations"] if a["image_id"] == img["id"]]}
        (folder / f"{vid}.json").write_text(json.dumps(one))
    from_folder = load_detector(f"precomputed:{folder}").detect(images, ids)
    from_file = (tmp_path / "all.json").write_text(json.dumps(doc))
    from_file = load_detector(f"precomputed:{tmp_path / 'all.json'}").detect(images, ids)
    assert from_folder == from_file
    storage.write_parquet(str(tmp_path / "d.parquet"), to_table(from_file))
    assert load_detector(f"precomputed:{tmp_path / 'd.parquet'}").detect(images, ids) == from_file


@pytest.mark.s3
def test_coco_on_s3(s3_bucket, fox):
    images, ids = fox
    storage.write_json(f"{s3_bucket}/scene/dets.json", _coco())
    a, _ = load_detector(f"precomputed:{s3_bucket}/scene/dets.json").detect(images, ids)
    assert a.labels == ("fox", "ear")


def _broken(mutate):
    doc = _coco()
    mutate(doc)
    return doc


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda d: d.pop("categories"), "has no 'categories'"),
        (lambda d: d["annotations"][0].update(category_id=9), r"annotations\[0\]: unknown category_id 9"),
        (lambda d: d["annotations"][0].update(image_id=99), "image_id 99 is not in images"),
        (
            lambda d: d["annotations"][0]["segmentation"].update(size=[H, W + 1]),
            "the RLE mask is 271x480 but its image is 270x480",
        ),
        (lambda d: d["annotations"][1]["segmentation"].update(counts=[5, 5]), "sum to 10"),
        (lambda d: d["annotations"][2].update(segmentation=[[1, 2]]), "bad polygon"),
        (lambda d: d["annotations"][2].pop("segmentation"), "some annotations have a segmentation and others do not"),
        (lambda d: d["annotations"][3].update(bbox=[0, 0, -1, 4]), "negative"),
        (lambda d: d["annotations"][3].pop("segmentation"), "needs a bbox or a non-empty segmentation"),
        (lambda d: d["images"][1].update(file_name="x/0001.jpg"), "two images map to view '0001'"),
        (lambda d: d["images"][0].pop("width"), r"images\[0\] has no 'width'"),
    ],
)
def test_malformed_coco_names_the_file_and_problem(tmp_path, mutate, message):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(_broken(mutate)))
    with pytest.raises(FormatError, match=message) as err:
        load_detector(f"precomputed:{path}")
    assert str(path) in str(err.value)


def test_other_mistakes(tmp_path, fox):
    images, ids = fox
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(FormatError, match="bad.json: invalid JSON at line 1, column 2"):
        load_detector(f"precomputed:{tmp_path / 'bad.json'}")
    with pytest.raises(ConfigError, match="does not exist"):
        load_detector(f"precomputed:{tmp_path / 'missing.json'}")
    with pytest.raises(ConfigError, match="takes no options"):
        load_detector(f"precomputed:{tmp_path / 'bad.json'}?score=1")
    doc = _coco()
    doc["images"] = doc["images"][:1]
    doc["annotations"] = doc["annotations"][:2]
    (tmp_path / "one.json").write_text(json.dumps(doc))
    det = load_detector(f"precomputed:{tmp_path / 'one.json'}")
    with pytest.raises(FormatError, match="no detections for view '0002'"):
        det.detect(images, ids)
    with pytest.raises(FormatError, match="recorded image size 270x480 but the image is 135x240"):
        det.detect([images[0][::2, ::2].copy()], ids[:1])
    empty = ViewDetections.empty("0001", (H, W))
    storage.write_parquet(str(tmp_path / "e.parquet"), to_table([empty]))
    assert load_detector(f"precomputed:{tmp_path / 'e.parquet'}").detect(images[:1], ids[:1]) == [empty]
