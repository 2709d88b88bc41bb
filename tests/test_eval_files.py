"""Ground truth from files: query files (and their errors), LERF-OVS frame JSON, 3D-OVS folders."""

from __future__ import annotations

import json

import numpy as np
import pytest

from trackref3d import storage
from trackref3d.errors import FormatError
from trackref3d.eval import QueryFileError, evaluate, read_3dovs, read_lerf_ovs, read_query_file
from trackref3d.rle import encode
from trackref3d.synth import load_synthref

from synth_fixtures import make_tiny_synthref

W, H = 64, 48


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    return load_synthref(str(make_tiny_synthref(tmp_path_factory.mktemp("tiny"))), load_gaussians=False)


def write(path, obj) -> str:
    path.write_text(obj if isinstance(obj, str) else json.dumps(obj))
    return str(path)


class TruthPredictor:
    """Answers each text with a fixed per-view mask (exactly the ground truth, in these tests)."""

    def __init__(self, scene, answers):
        self.scene, self.answers = scene, answers

    def predict(self, camera, texts):
        view = next(v.view_id for v in self.scene.views if v.camera is camera)
        return np.stack([self.answers[t][view].astype(np.float32) for t in texts])


def test_query_file_targets(tiny, tmp_path):
    inst = tiny.instance_map("0007")
    storage.write_image(str(tmp_path / "bowl.png"), inst == 2)
    rle = encode(inst == 3)
    spec = {
        "format": "trackref3d.queries",
        "version": 1,
        "views": ["0007", "0003"],
        "queries": [
            {"text": "the red mug", "objects": [1], "group": "description"},
            {"text": "mug", "category": "mug", "id": "cat-mug"},
            {"text": "the bowl", "masks": {"0007": "bowl.png"}, "category": "bowl"},
            {"text": "a box", "polygons": {"0007": [[10, 10, 20, 10, 20, 15, 10, 15]]}, "views": ["0007"]},
            {"text": "apple", "rle": {"0007": {"size": [H, W], "counts": rle.counts.tolist()}}},
        ],
    }
    qs = read_query_file(write(tmp_path / "q.json", spec), tiny.scene, tiny)
    assert [q.id for q in qs] == ["q0", "cat-mug", "q2", "q3", "q4"]
    assert qs[0].objects == (1,) and qs[0].group == "description" and qs[0].views == ("0007", "0003")
    assert qs[0].target == "1 red mug" and qs[0].category == "mug"
    assert qs[1].objects == (1,) and qs[1].group == "category"
    assert np.array_equal(qs[2].masks["0007"], inst == 2) and qs[2].category == "bowl"
    assert qs[3].masks["0007"].sum() == 10 * 5  # a box polygon covers exactly w * h pixel centres
    assert np.array_equal(qs[4].masks["0007"], inst == 3)
    # Mask targets are evaluated in the views of their masks, not in the file's default views.
    assert qs[2].views is None and qs[3].views == ("0007",)
    answers = {"the red mug": {v: tiny.instance_map(v) == 1 for v in tiny.view_ids}}
    answers["mug"] = answers["the red mug"]
    answers["the bowl"], answers["a box"], answers["apple"] = qs[2].masks, qs[3].masks, qs[4].masks
    ev = evaluate(TruthPredictor(tiny.scene, answers), qs, instances=tiny.instance_map)
    assert ev.views == ["0003", "0007"]
    assert sorted((p.view_id, qs[p.query].id) for p in ev.pairs) == [
        ("0003", "cat-mug"),
        ("0003", "q0"),
        ("0007", "cat-mug"),
        ("0007", "q0"),
        ("0007", "q2"),
        ("0007", "q3"),
        ("0007", "q4"),
    ]
    assert ev.miou() == 1.0


MALFORMED = [
    ("{not json", None, "invalid JSON at line 1"),
    ('"a string"', None, "expected an object"),
    ({"queries": []}, None, "'queries' must be a non-empty list"),
    ({"queries": [{"text": "x", "objects": [1]}], "view": ["0007"]}, None, "unknown top-level key"),
    ({"format": "other", "queries": [{"text": "x", "objects": [1]}]}, None, "unsupported format"),
    ([{"text": "mug", "objects": [1]}, {"objects": [2]}], 1, "'text' must be a non-empty string"),
    ([{"text": "mug"}], 0, "needs exactly one target"),
    ([{"text": "mug", "objects": [1], "masks": {"0007": "m.png"}}], 0, "needs exactly one target"),
    ([{"text": "mug", "object": [1]}], 0, "unknown key(s) ['object']"),
    ([{"text": "mug", "objects": ["one"]}], 0, "'objects' must be a non-empty list of integer object ids"),
    ([{"text": "mug", "objects": [9]}], 0, "unknown object id(s) [9]"),
    ([{"text": "lamp", "category": "lamp"}], 0, "no object of category 'lamp'"),
    ([{"text": "mug", "objects": [1], "views": ["0007", "9999"]}], 0, "unknown view id(s) '9999'"),
    ([{"text": "mug", "objects": [1], "views": "0007"}], 0, "'views' must be a non-empty list"),
    ([{"text": "mug", "polygons": {"1234": [[0, 0, 5, 0, 5, 5]]}}], 0, "unknown view id(s) '1234'"),
    ([{"text": "mug", "polygons": {"0007": [[0, 0, 5, 0]]}}], 0, "polygons['0007']: a polygon needs at least 3"),
    ([{"text": "mug", "polygons": {"0007": "square"}}], 0, "polygons['0007']"),
    ([{"text": "mug", "masks": {"0007": "missing.png"}}], 0, "missing.png: cannot read the mask image: does not exist"),
    ([{"text": "mug", "masks": {"0007": "small.png"}}], 0, "mask is 8x8, the view is 64x48"),
    ([{"text": "mug", "rle": {"0007": {"size": [4, 4], "counts": [16]}}}], 0, "RLE size is 4x4, the view is 64x48"),
    ([{"text": "mug", "polygons": {"0007": [[0, 0, 5, 0, 5, 5]]}, "views": ["0003"]}], 0, "no ground truth for view(s)"),
    ([{"text": "a", "objects": [1], "id": "x"}, {"text": "b", "objects": [2], "id": "x"}], 1, "id 'x' is already used"),
    ([{"text": "a", "objects": [1], "group": 3}], 0, "'group' must be a non-empty string"),
]


@pytest.mark.parametrize("content, entry, problem", MALFORMED)
def test_malformed_query_files_name_the_file_and_entry(tiny, tmp_path, content, entry, problem):
    storage.write_image(str(tmp_path / "small.png"), np.zeros((8, 8), bool))
    uri = write(tmp_path / "bad.json", content)
    with pytest.raises(QueryFileError) as info:
        read_query_file(uri, tiny.scene, tiny)
    msg = str(info.value)
    assert msg.startswith(uri + ":"), msg
    assert problem in msg, msg
    assert info.value.entry == entry
    if entry is not None:
        assert f"queries[{entry}]" in msg


def test_object_targets_need_a_synthref_scene(tiny, tmp_path):
    uri = write(tmp_path / "q.json", [{"text": "mug", "objects": [1]}])
    with pytest.raises(QueryFileError, match=r"queries\[0\].*need a SynthRef scene"):
        read_query_file(uri, tiny.scene, None)


def frame_json(name="0007.jpg", w=W, h=H, objects=None) -> dict:
    return {"info": {"name": name, "width": w, "height": h}, "objects": objects or []}


def test_lerf_ovs_polygons_are_filled_and_united_per_category(tiny, tmp_path):
    gt = tmp_path / "label"
    gt.mkdir()
    objects = [
        # two "cookie" boxes, one as LERF-OVS [x, y] points and one as a COCO flat polygon: united
        {"category": "cookie", "bbox": [2, 2, 12, 8], "segmentation": [[2, 2], [12, 2], [12, 8], [2, 8]]},
        {"category": "cookie", "bbox": [8, 4, 20, 10], "segmentation": [[8, 4, 20, 4, 20, 10, 8, 10]]},
        # a right triangle: the pixel centres below its diagonal
        {"category": "spoon", "bbox": [30, 20, 40, 30], "segmentation": [[30, 20], [40, 30], [30, 30]]},
    ]
    write(gt / "frame_0007.json", frame_json("0007.jpg", objects=objects))
    # the same boxes drawn at twice the view's size: scaled to the view
    big = [{"category": "cookie", "bbox": [0, 0, 8, 8], "segmentation": [[0, 0], [8, 0], [8, 8], [0, 8]]}]
    write(gt / "frame_0003.json", frame_json("images/0003.png", 2 * W, 2 * H, big))
    qs = read_lerf_ovs(str(gt), tiny.scene)
    by = {q.text: q for q in qs}
    assert set(by) == {"cookie", "spoon"} and all(q.group == "category" for q in qs)
    cookie = by["cookie"].masks
    assert list(cookie) == ["0003", "0007"]  # capture order
    expect = np.zeros((H, W), bool)
    expect[2:8, 2:12] = True
    expect[4:10, 8:20] = True
    assert np.array_equal(cookie["0007"], expect)
    assert cookie["0007"].sum() == 10 * 6 + 12 * 6 - 4 * 4
    assert cookie["0003"].sum() == 4 * 4 and cookie["0003"][:4, :4].all()
    spoon = by["spoon"].masks["0007"]
    ys, xs = np.nonzero(spoon)
    # pixel centres strictly under the diagonal (centres on it lie on the polygon's edge): 0 + 1 + ... + 9
    assert spoon.sum() == 45 and np.all(xs < ys + 10) and xs.min() == 30 and ys.max() == 29
    # evaluated as category queries in the frames that annotate them
    answers = {q.text: q.masks for q in qs}
    ev = evaluate(TruthPredictor(tiny.scene, answers), qs, protocol="lerf-ovs")
    assert ev.views == ["0003", "0007"] and len(ev.pairs) == 3 and ev.miou() == 1.0


@pytest.mark.parametrize(
    "frame, problem",
    [
        (frame_json("frame_99999.jpg"), "frame 'frame_99999.jpg' matches no view"),
        ({"objects": []}, 'expected {"info"'),
        (frame_json(w=0), "info.width and info.height must be positive integers"),
        (frame_json(w=100, h=100), "a different aspect ratio"),
        (frame_json(objects=[{"segmentation": [[0, 0], [1, 0], [1, 1]]}]), "objects[0]: 'category' must be a non-empty string"),
        (frame_json(objects=[{"category": "cup"}]), "objects[0] ('cup'): no 'segmentation'"),
        (frame_json(objects=[{"category": "cup", "segmentation": [[0, 0], [1, 1]]}]), "objects[0] ('cup'): bad segmentation"),
        (frame_json(objects=[{"category": "cup", "bbox": [1, 2], "segmentation": [[0, 0], [1, 0], [1, 1]]}]), "'bbox'"),
    ],
)
def test_malformed_lerf_frames_name_the_file(tiny, tmp_path, frame, problem):
    write(tmp_path / "frame_00001.json", frame)
    with pytest.raises(FormatError) as info:
        read_lerf_ovs(str(tmp_path), tiny.scene)
    assert str(info.value).startswith(str(tmp_path / "frame_00001.json") + ":")
    assert problem in str(info.value)


def test_3dovs_folder(tiny, tmp_path):
    seg = tmp_path / "segmentations"
    (seg / "0007").mkdir(parents=True)
    (seg / "classes.txt").write_text("mug\nbowl\napple\n")
    inst = tiny.instance_map("0007")
    storage.write_image(str(seg / "0007" / "mug.png"), inst == 1)
    storage.write_image(str(seg / "0007" / "bowl.png"), inst == 2)
    classes, truth = read_3dovs(str(seg), tiny.scene)
    assert classes == ["mug", "bowl", "apple"] and list(truth) == ["0007"]
    assert np.array_equal(truth["0007"]["mug"], inst == 1) and "apple" not in truth["0007"]
    storage.write_image(str(seg / "0007" / "lamp.png"), inst == 3)
    with pytest.raises(FormatError, match="class 'lamp' is not in"):
        read_3dovs(str(seg), tiny.scene)
    with pytest.raises(FormatError, match="classes.txt is missing"):
        read_3dovs(str(tmp_path), tiny.scene)
