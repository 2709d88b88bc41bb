"""The referring and closed-set protocols on hand-made masks (METHOD.md, "Evaluation")."""

from __future__ import annotations

import numpy as np
import pytest

from trackref3d.errors import ConfigError
from trackref3d.eval import (
    Query,
    argmax_labels,
    evaluate,
    evaluate_closed_set,
    mean_iou,
    pair_counts,
    summary,
)
from trackref3d.synth import load_synthref

from synth_fixtures import make_tiny_synthref


class MapPredictor:
    """Answers ``(view, text)`` with a given probability map (zeros for anything else)."""

    def __init__(self, scene, maps: dict[tuple[str, str], np.ndarray]):
        self.scene, self.maps = scene, maps
        self.calls: list[tuple[str, list[str]]] = []

    def predict(self, camera, texts):
        view = next(v.view_id for v in self.scene.views if v.camera is camera)
        self.calls.append((view, list(texts)))
        empty = np.zeros((camera.height, camera.width), np.float32)
        return np.stack([self.maps.get((view, t), empty) for t in texts]).astype(np.float32)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    return load_synthref(str(make_tiny_synthref(tmp_path_factory.mktemp("tiny"), views=16)), load_gaussians=False)


def test_pair_iou_on_hand_made_masks():
    gt = np.zeros((4, 5), bool)
    gt[1:3, 1:4] = True  # 6 pixels
    pred = np.zeros((4, 5), bool)
    pred[1:3, 2:5] = True  # 6 pixels, 4 shared
    p = pair_counts("v", 0, pred, gt)
    assert (p.gt_pixels, p.pred_pixels, p.intersection, p.union) == (6, 6, 4, 8)
    assert p.iou == pytest.approx(0.5) and not p.skipped
    empty = pair_counts("v", 1, pred, np.zeros_like(gt))
    assert empty.skipped and empty.iou is None
    miss = pair_counts("v", 2, np.zeros_like(gt), gt)
    assert miss.iou == 0.0
    assert mean_iou([p, empty, miss]) == pytest.approx(0.25)  # the empty pair is left out
    assert mean_iou([empty]) is None


def test_referring_protocol_skips_empty_ground_truth_and_unites_categories(tiny):
    inst7, inst3 = tiny.instance_map("0007"), tiny.instance_map("0003")
    n = {(v, o): int((m == o).sum()) for v, m in (("0007", inst7), ("0003", inst3)) for o in (1, 2, 3, 4)}
    # The mug (1) slides over the bowl (2); the apple (3) leaves the frame: find a view where it is gone.
    gone = next(v for v in tiny.view_ids if not (tiny.instance_map(v) == 3).any())
    queries = [
        Query("mug", "description", (1,), target="1 mug", category="mug", id="mug"),
        Query("things", "category", (1, 2), target="mug+bowl", id="things"),
        Query("apple", "description", (3,), target="3 apple", category="apple", id="apple", views=("0007", gone)),
    ]
    half = np.where(inst7 == 1, 0.5, np.where(inst7 == 2, 0.4999, 0.0)).astype(np.float32)
    maps = {("0007", "mug"): half, ("0007", "things"): half, ("0007", "apple"): (inst7 == 3).astype(np.float32)}
    pred = MapPredictor(tiny.scene, maps)
    ev = evaluate(pred, queries, views=["0003", "0007"], instances=tiny.instance_map)
    assert ev.views == ["0003", "0007"] and ev.protocol == "referring"
    by = {(p.view_id, ev.queries[p.query].id): p for p in ev.pairs}
    assert set(by) == {("0003", "mug"), ("0003", "things"), ("0007", "mug"), ("0007", "things"), ("0007", "apple")}
    # p >= 0.5 is in the mask, 0.4999 is not: the mug exactly, no bowl pixel.
    assert by[("0007", "mug")].iou == 1.0
    # The category target is the union of both instances.
    assert by[("0007", "things")].gt_pixels == n[("0007", 1)] + n[("0007", 2)]
    assert by[("0007", "things")].iou == pytest.approx(n[("0007", 1)] / (n[("0007", 1)] + n[("0007", 2)]))
    assert by[("0003", "mug")].iou == 0.0  # nothing predicted in view 0003
    assert by[("0007", "apple")].iou == 1.0
    assert sorted(v for v, _ in pred.calls) == ["0003", "0007"]  # one predict call per view
    # The apple query's second view is not in the evaluation's views; run it with that view.
    ev2 = evaluate(pred, queries[2:], views=[gone], instances=tiny.instance_map)
    assert [p.skipped for p in ev2.pairs] == [True] and ev2.miou() is None
    ious = [p.iou for p in ev.pairs]
    assert ev.miou() == pytest.approx(np.mean(ious))
    assert ev.miou("category") == pytest.approx(np.mean([by[("0003", "things")].iou, by[("0007", "things")].iou]))
    s = summary(ev)
    assert s["groups"]["description"]["pairs"] == 3 and s["groups"]["category"]["queries"] == 1
    assert s["by_category"]["mug"]["all"]["miou"] == pytest.approx(0.5)
    assert s["by_target"]["3 apple"]["description"]["miou"] == 1.0


def test_skipped_pairs_are_counted(tiny):
    gone = [v for v in tiny.view_ids if not (tiny.instance_map(v) == 3).any()]
    ev = evaluate(
        MapPredictor(tiny.scene, {}),
        [Query("apple", "description", (3,), id="a")],
        views=tiny.view_ids,
        instances=tiny.instance_map,
    )
    s = summary(ev)
    assert s["all"]["skipped"] == len(gone) > 0
    assert s["all"]["pairs"] == len(tiny.view_ids) - len(gone)
    assert s["all"]["miou"] == 0.0


def test_mask_targets_use_their_own_views(tiny):
    gt = tiny.instance_map("0005") == 2
    q = Query("bowl", "custom", masks={"0005": gt}, id="bowl")
    ev = evaluate(MapPredictor(tiny.scene, {("0005", "bowl"): gt.astype(np.float32)}), [q])
    assert ev.views == ["0005"] and ev.pairs[0].iou == 1.0


def test_unknown_views_and_bad_queries_are_clear_errors(tiny):
    pred = MapPredictor(tiny.scene, {})
    q = Query("mug", "description", (1,), id="mug")
    with pytest.raises(ConfigError, match="unknown view id.*'9999'"):
        evaluate(pred, [q], views=["0007", "9999"], instances=tiny.instance_map)
    own = Query("mug", "description", (1,), views=("0042",), id="m", source="my.json: queries[0]")
    with pytest.raises(ConfigError, match=r"my\.json: queries\[0\].*'0042'"):
        evaluate(pred, [own], instances=tiny.instance_map)
    with pytest.raises(ConfigError, match="duplicate query id"):
        evaluate(pred, [q, q], views=["0007"], instances=tiny.instance_map)
    with pytest.raises(ConfigError, match="instance maps"):
        evaluate(pred, [q], views=["0007"])
    with pytest.raises(ConfigError, match="exactly one target"):
        Query("mug", objects=(1,), masks={"0007": np.zeros((48, 64), bool)})
    with pytest.raises(ConfigError, match="non-empty text"):
        Query("  ", objects=(1,))


def test_predictor_output_is_checked(tiny):
    class Logits(MapPredictor):
        def predict(self, camera, texts):
            return np.full((len(texts), camera.height, camera.width), 3.0, np.float32)

    class Flat(MapPredictor):
        def predict(self, camera, texts):
            return np.zeros((camera.height, camera.width), np.float32)

    q = Query("mug", "description", (1,), id="mug")
    with pytest.raises(ValueError, match="outside \\[0, 1\\].*not logits"):
        evaluate(Logits(tiny.scene, {}), [q], views=["0007"], instances=tiny.instance_map)
    with pytest.raises(ValueError, match="shape"):
        evaluate(Flat(tiny.scene, {}), [q], views=["0007"], instances=tiny.instance_map)


def test_argmax_with_background_rule():
    probs = np.array(
        [
            [[0.9, 0.2], [0.3, 0.6]],  # class 0
            [[0.1, 0.7], [0.3, 0.6]],  # class 1
            [[0.0, 0.1], [0.2, 0.1]],
        ],  # class 2
        np.float32,
    )
    assert argmax_labels(probs, 0.5).tolist() == [[0, 1], [-1, 0]]  # 0.3 < 0.5: background; a tie goes to class 0
    assert argmax_labels(probs, 0.0).tolist() == [[0, 1], [0, 0]]  # pure argmax: every pixel has a class


def test_closed_set_miou_over_images_and_classes(tiny):
    views = ["0003", "0007"]
    classes = ["mug", "bowl", "apple"]
    ids = {"mug": 1, "bowl": 2, "apple": 3}
    truth = {v: {c: tiny.instance_map(v) == i for c, i in ids.items()} for v in views}
    maps = {}
    for v in views:
        inst = tiny.instance_map(v)
        maps[(v, "mug")] = np.where((inst == 1) | (inst == 2), 0.8, 0.1).astype(np.float32)  # claims the bowl too...
        maps[(v, "bowl")] = np.where(inst == 2, 0.9, 0.0).astype(np.float32)  # ...but the bowl is surer there
        maps[(v, "apple")] = np.where(inst == 3, 0.4, 0.0).astype(np.float32)  # never confident: background
    ev = evaluate_closed_set(MapPredictor(tiny.scene, maps), classes, truth, keep_masks=True)
    assert ev.protocol == "3d-ovs" and ev.views == views and len(ev.pairs) == 6
    by = {(p.view_id, ev.queries[p.query].text): p for p in ev.pairs}
    for v in views:
        assert by[(v, "mug")].iou == 1.0 and by[(v, "bowl")].iou == 1.0
        apple = by[(v, "apple")]
        assert apple.skipped or apple.iou == 0.0
    scored = [p.iou for p in ev.pairs if not p.skipped]
    assert ev.miou() == pytest.approx(np.mean(scored))
    pure = evaluate_closed_set(MapPredictor(tiny.scene, maps), classes, truth, background_threshold=0.0)
    # With the pure argmax every background pixel goes to the mug (0.1 beats 0.0): its IoU drops.
    assert next(p for p in pure.pairs if pure.queries[p.query].text == "mug").iou < 0.5
    with pytest.raises(ConfigError, match="not in the class list"):
        evaluate_closed_set(MapPredictor(tiny.scene, maps), ["mug"], truth)
    with pytest.raises(ConfigError, match="no closed-set ground truth"):
        evaluate_closed_set(MapPredictor(tiny.scene, maps), classes, truth, views=["0005"])
