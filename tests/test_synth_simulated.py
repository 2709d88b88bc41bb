"""Simulated perception on SynthRef scenes: the noise profile and vocabulary, the label chains,
determinism, the protocols and spec strings, and the noise statistics of each preset."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from trackref3d.errors import ConfigError, SceneFormatError
from trackref3d.perception import Detector, Segmenter, load_detector, load_segmenter
from trackref3d.rle import decode
from trackref3d.synth import load_synthref
from trackref3d.synth.noise import (
    LABEL_KINDS,
    VOCABULARY,
    NoiseProfile,
    detection_probability,
    label_chain,
    label_distribution,
)
from trackref3d.synth.simulated import SimulatedDetector, SimulatedSegmenter, boundary_noise, ellipse_in_box
from trackref3d.synth.stats import PAPER_LIKE_TARGETS, assign_objects, noise_statistics, target_misses

from synth_fixtures import make_tiny_synthref

GENERATOR_CATEGORIES = "mug cup bowl plate bottle can box book ball apple banana vase orange".split()


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """A hand-made 4-object, 16-view, 64x48 SynthRef scene (tests/synth_fixtures.py)."""
    root = make_tiny_synthref(tmp_path_factory.mktemp("tiny"), views=16)
    return load_synthref(str(root), load_gaussians=False)


def _all(det: SimulatedDetector):
    return [det.detect_view(v) for v in det.synthref.view_ids]


# --------------------------------------------------------------------------- profile, vocabulary, chains


def test_presets_and_overrides():
    assert NoiseProfile.presets() == ("clean", "paper-like", "hard")
    p = NoiseProfile.preset("paper-like", label_persistence=0.9, boundary_max_px=2.0)
    assert p.label_persistence == 0.9 and p.boundary_max_px == 2 and isinstance(p.boundary_max_px, int)
    assert NoiseProfile.preset("paper-like") == NoiseProfile()
    with pytest.raises(ConfigError, match="unknown noise profile 'noisy'; choose from clean, paper-like, hard"):
        NoiseProfile.preset("noisy")
    with pytest.raises(ConfigError, match=r"unknown noise profile field\(s\) persistence; fields are canonical_weight, "):
        NoiseProfile.preset("clean", persistence=0.5)
    for bad, why in [
        ({"label_persistence": 1.5}, "label_persistence is a probability"),
        ({"merge_prob": -0.1}, "merge_prob must be >= 0"),
        ({"boundary_max_px": 1.5}, "boundary_max_px must be a whole number"),
        ({"detect_max": "high"}, "detect_max must be a number"),
        ({"fp_min_radius": 0.2, "fp_max_radius": 0.1}, "fp_min_radius 0.2 exceeds"),
        ({"canonical_weight": 0, "variant_weight": 0, "hypernym_weight": 0}, "some categories have no other labels"),
        ({"area_midpoint": 0}, "area_midpoint must be > 0 pixels"),
    ]:
        with pytest.raises(ConfigError, match=why):
            NoiseProfile.preset("paper-like", where="simulated:x", **bad)
    with pytest.raises(ConfigError, match="noise profile: min_visible_pixels must be a whole number"):
        NoiseProfile(min_visible_pixels=4.5)


def test_vocabulary_is_consistent():
    assert set(GENERATOR_CATEGORIES) <= set(VOCABULARY)
    for cat, vocab in VOCABULARY.items():
        strings = [s for key in ("variants", "hypernyms", "confusable", "rare") for s in vocab[key]]
        assert len(strings) == len(set(strings)) and cat not in strings, cat
        assert all(c in VOCABULARY and c != cat for c in vocab["confusable"]), cat
        # Only confusable labels may be another category's name: accuracy is by exact string.
        others = [s for key in ("variants", "hypernyms", "rare") for s in vocab[key]]
        assert not set(others) & set(VOCABULARY), cat
        assert len(vocab["variants"]) >= 3 and len(vocab["hypernyms"]) >= 2 and len(vocab["rare"]) >= 2, cat
    assert {"coffee mug", "mugs", "mug cup"} <= set(VOCABULARY["mug"]["variants"])
    assert "cup" in VOCABULARY["mug"]["confusable"] and "plate" in VOCABULARY["bowl"]["confusable"]
    assert {"fruit", "food"} <= set(VOCABULARY["apple"]["hypernyms"])


def test_label_distribution():
    prof = NoiseProfile()
    labels, kinds, p = label_distribution("mug", prof)
    assert labels[0] == "mug" and kinds[0] == "canonical" and set(kinds) == set(LABEL_KINDS)
    assert p.sum() == pytest.approx(1.0) and p[0] == pytest.approx(0.62)
    by_kind = {k: sum(pi for pi, ki in zip(p, kinds) if ki == k) for k in LABEL_KINDS}
    assert by_kind["variant"] == pytest.approx(0.16) and by_kind["rare"] == pytest.approx(0.04)
    variants = [pi for pi, ki in zip(p, kinds) if ki == "variant"]
    assert variants == sorted(variants, reverse=True)  # earlier entries are more frequent
    # banana has no confusable category: the other kinds are renormalised.
    labels, kinds, p = label_distribution("banana", prof)
    assert "confusable" not in kinds and p[0] == pytest.approx(0.62 / 0.91)
    # A category outside the table still gets labels.
    labels, kinds, p = label_distribution("teapot", prof)
    assert labels == ("teapot", "teapots", "object", "item") and p.sum() == pytest.approx(1.0)
    assert label_distribution("mug", NoiseProfile.preset("clean"))[2][0] == 1.0


def test_label_chain_is_stationary_and_persistent():
    p = np.array([0.6, 0.25, 0.1, 0.05])
    chain = label_chain(p, 200_000, 0.7, np.random.default_rng(0))
    np.testing.assert_allclose(np.bincount(chain, minlength=4) / chain.size, p, atol=0.01)
    changes = np.flatnonzero(chain[1:] != chain[:-1])
    # A new draw happens with probability 0.3 and changes the state with probability 1 - sum p^2.
    assert changes.size / chain.size == pytest.approx(0.3 * (1 - (p**2).sum()), abs=0.01)
    iid = label_chain(p, 200_000, 0.0, np.random.default_rng(0))
    assert np.mean(iid[1:] == iid[:-1]) == pytest.approx((p**2).sum(), abs=0.01)
    assert label_chain(p, 0, 0.5, np.random.default_rng(0)).shape == (0,)


def test_detection_probability():
    prof = NoiseProfile()
    fractions = [0.05, 0.2, 0.35, 0.5, 0.8, 1.0]
    ps = [detection_probability(prof, f, 400) for f in fractions]
    assert ps == sorted(ps) and ps[0] < 0.1 and ps[-1] > 0.9
    areas = [5, 15, 40, 150, 1000]
    ps = [detection_probability(prof, 1.0, a) for a in areas]
    assert ps == sorted(ps) and ps[0] < 0.1 and ps[-1] > 0.9
    assert detection_probability(prof, 1.0, 0) == 0.0 and detection_probability(prof, 0.01, 500) == 0.0
    clean = NoiseProfile.preset("clean")
    assert detection_probability(clean, 0.1, 5) == 1.0 and detection_probability(clean, 0.09, 500) == 0.0
    assert detection_probability(clean, 1.0, 4) == 0.0


def test_boundary_noise_moves_the_boundary_by_at_most_the_radius():
    gt = np.zeros((40, 50), bool)
    gt[10:30, 12:40] = True
    prof = NoiseProfile.preset("hard", boundary_noise=1.0)  # radius 1..2
    changed = 0
    for s in range(30):
        m = boundary_noise(gt, prof, np.random.default_rng(s))
        outer = cv2.dilate(gt.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
        inner = cv2.erode(gt.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
        assert not (m & ~outer).any() and not (inner & ~m).any()
        changed += not np.array_equal(m, gt)
    assert changed == 30
    assert np.array_equal(boundary_noise(gt, NoiseProfile.preset("clean"), np.random.default_rng(0)), gt)
    speck = np.zeros((9, 9), bool)
    speck[4, 4] = True  # eroding it would remove it all: kept as it is
    for s in range(10):
        assert boundary_noise(speck, prof, np.random.default_rng(s)).sum() >= 1


def test_ellipse_in_box():
    m = ellipse_in_box(np.array([10, 4, 30, 16]), (20, 40))
    assert m[10, 20] and not m[4, 10] and not m[:4].any() and not m[:, :10].any() and not m[:, 30:].any()
    assert not ellipse_in_box(np.array([5, 5, 5, 9]), (20, 40)).any()


# --------------------------------------------------------------------------- the backends


def test_protocols_and_spec(tiny):
    uri = tiny.uri
    det = load_detector(f"simulated:{uri}?profile=hard&seed=3&label_persistence=0.9&device=cuda&batch_size=8")
    assert isinstance(det, SimulatedDetector) and isinstance(det, Detector)
    assert det.seed == 3 and det.profile == NoiseProfile.preset("hard", label_persistence=0.9)
    seg = load_segmenter(f"simulated:{uri}", dtype="bf16")
    assert isinstance(seg, SimulatedSegmenter) and isinstance(seg, Segmenter)
    assert seg.profile == NoiseProfile() and seg.seed == 0
    with pytest.raises(ConfigError, match=r"simulated:.*needs the SynthRef scene"):
        load_detector("simulated")
    with pytest.raises(ConfigError, match="needs the SynthRef scene"):
        SimulatedSegmenter(None)
    with pytest.raises(ConfigError, match="unknown noise profile 'loud'; choose from clean, paper-like, hard"):
        load_detector(f"simulated:{uri}?profile=loud")
    with pytest.raises(ConfigError, match=r"unknown noise profile field\(s\) jitter"):
        load_segmenter(f"simulated:{uri}?jitter=2")
    with pytest.raises(ConfigError, match="seed must be a non-negative integer"):
        load_detector(f"simulated:{uri}?seed=-1")
    with pytest.raises(ConfigError, match="min_box_iou"):
        load_segmenter(f"simulated:{uri}?min_box_iou=2")


def test_a_scene_that_is_not_synthref(tmp_path):
    (tmp_path / "transforms.json").write_text("{}")
    with pytest.raises(SceneFormatError, match="not a SynthRef scene"):
        load_detector(f"simulated:{tmp_path}")
    with pytest.raises(SceneFormatError, match="not a SynthRef scene"):
        load_segmenter(f"simulated:{tmp_path}")


def test_determinism_and_batching(tiny):
    a, b = SimulatedDetector(tiny, seed=5), SimulatedDetector(tiny, seed=5)
    first = _all(a)
    assert first == _all(b)
    assert first != _all(SimulatedDetector(tiny, seed=6))
    ids = tiny.view_ids
    images = {v: tiny.scene.load_image(v) for v in ids}
    # Any order and batching, with or without view ids, gives the same per-view detections.
    backwards = [d for v in reversed(ids) for d in b.detect([images[v]], [v])][::-1]
    assert backwards == first
    batched = b.detect([images[v] for v in ids[5:9]]) + b.detect([images[v] for v in ids[:5]], ids[:5])
    assert batched == first[5:9] + first[:5]
    assert all(d.masks is not None and len(d.masks) == len(d) for d in first)


def test_views_are_recognised_and_checked(tiny):
    det = SimulatedDetector(tiny, profile="clean")
    im0, im1 = tiny.scene.load_image(0), tiny.scene.load_image(1)
    assert det.identify(im1) == tiny.view_ids[1]
    other = im0.copy()
    other[0, 0] ^= 1
    with pytest.raises(ConfigError, match="a 64x48 image is not one of the 16 views of"):
        det.detect([other])
    with pytest.raises(ConfigError, match="the image passed as view 0001 is not that view"):
        det.detect([im0], ["0001"])
    with pytest.raises(ConfigError, match="view 0000 is 64x48 but the image is 32x48"):
        det.detect([im0[:, :32]], ["0000"])
    with pytest.raises(ConfigError, match="has no view '9999'"):
        det.detect([im0], ["9999"])
    with pytest.raises(ValueError, match="2 images but 1 view ids"):
        det.detect([im0, im1], ["0000"])
    with pytest.raises(ValueError, match="expected an RGB uint8 image"):
        det.detect([im0[..., 0]])


def test_clean_is_the_visible_ground_truth(tiny):
    det = SimulatedDetector(tiny, profile="clean", seed=11)
    out = _all(det)
    for d in out:
        inst = tiny.instance_map(d.view_id)
        expected = {oid for oid, v in tiny.visibility[d.view_id].items() if v.visible_fraction >= 0.1 and v.visible_pixels >= 5}
        obj, _ = assign_objects(tiny, d)
        assert sorted(obj.tolist()) == sorted(expected)
        for i, oid in enumerate(obj.tolist()):
            assert np.array_equal(decode(d.masks[i]), inst == oid)
            assert d.labels[i] == tiny.object(oid).category
            assert tuple(d.boxes[i]) == tiny.visibility[d.view_id][oid].bbox
    stats = noise_statistics(tiny, out)
    assert stats["label_accuracy"] == 1.0 and stats["recall"] == 1.0 and stats["mean_mask_iou"] == 1.0
    assert stats["false_positives_per_view"] == 0 and stats["merge_rate"] == 0 and stats["mean_distinct_labels"] == 1
    # The apple leaves the frame: below 10% visible it is no longer detected.
    assert any(0 < v[3].visible_fraction < 0.1 for v in tiny.visibility.values())


def test_merges_and_false_positives(tiny):
    det = SimulatedDetector(tiny, profile="clean", merge_prob=1.0, false_positives=4.0)
    merged = fps = touching = 0
    for d in _all(det):
        inst = tiny.instance_map(d.view_id)
        touching += (cv2.dilate((inst == 1).astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool) & (inst == 2)).any()
        obj, counts = assign_objects(tiny, d)
        for i, oid in enumerate(obj.tolist()):
            m = decode(d.masks[i])
            if oid == 0:
                fps += 1
                assert not (m & (inst > 0)).any()  # on the background only
                assert d.scores[i] == pytest.approx(0.3, abs=1e-6)  # fp_score, no score noise in clean
                assert any(d.labels[i] == c or d.labels[i] in VOCABULARY[c]["variants"] for c in VOCABULARY)
            elif counts[i, 2] and oid == 1 or counts[i, 1] and oid == 2:
                # Where the mug touches the bowl: one detection, the union, named by the larger.
                merged += 1
                assert np.array_equal(m, (inst == 1) | (inst == 2))
                larger = max((1, 2), key=lambda k: (tiny.visibility[d.view_id][k].visible_pixels, -k))
                assert oid == larger and d.labels[i] == tiny.object(larger).category
    assert merged == touching >= 10 and fps > 2 * len(tiny.view_ids)


def test_segmenter(tiny):
    seg = SimulatedSegmenter(tiny, profile="clean")
    vid = tiny.view_ids[4]
    image, inst = tiny.scene.load_image(vid), tiny.instance_map(vid)
    vis = tiny.visibility[vid]
    boxes = np.array([vis[1].bbox, vis[2].bbox, [50, 30, 62, 46]], dtype=np.float32)
    masks = seg.segment(image, boxes)
    assert masks.shape == (3, 48, 64) and masks.dtype == bool
    assert np.array_equal(masks[0], inst == 1) and np.array_equal(masks[1], inst == 2)
    assert np.array_equal(masks[2], ellipse_in_box(boxes[2], (48, 64)))  # nothing there
    shifted = boxes[:1] + np.array([2, -1, 2, -1], np.float32)  # a loose box still finds the mug
    assert np.array_equal(seg.segment(image, shifted)[0], inst == 1)
    assert seg.segment(image, np.zeros((0, 4))).shape == (0, 48, 64)
    images = [tiny.scene.load_image(v) for v in tiny.view_ids[:3]]
    box_list = [np.array([tiny.visibility[v][2].bbox]) for v in tiny.view_ids[:3]]
    batch = seg.segment_batch(images, box_list)
    assert all(np.array_equal(b, seg.segment(im, bx)) for b, im, bx in zip(batch, images, box_list))
    noisy = SimulatedSegmenter(tiny, profile="hard", seed=2)
    m = noisy.segment(image, boxes[:2])
    assert np.array_equal(m, SimulatedSegmenter(tiny, profile="hard", seed=2).segment(image, boxes[:2]))
    for k in (0, 1):
        gt = inst == k + 1
        assert (m[k] & gt).sum() / (m[k] | gt).sum() > 0.5
    with pytest.raises(ConfigError, match="not one of the 16 views"):
        seg.segment(np.zeros((48, 64, 3), np.uint8), boxes)
    with pytest.raises(ValueError, match="boxes must be"):
        seg.segment(image, np.array([[5, 5, 1, 1]]))


def test_statistics_definitions(tiny):
    """noise_statistics on hand-made detections whose numbers are known."""
    from trackref3d.perception.records import ViewDetections
    from trackref3d.rle import encode

    v0, v1 = tiny.view_ids[:2]
    inst0, inst1 = tiny.instance_map(v0), tiny.instance_map(v1)
    blob = np.zeros_like(inst0, dtype=bool)
    blob[44:47, 50:60] = True  # background
    assert not (inst0[blob]).any()
    d0 = ViewDetections(
        v0,
        inst0.shape,
        np.zeros((3, 4)),
        ("mug", "coffee mug", "bowl"),
        np.ones(3),
        (encode(inst0 == 1), encode(inst0 == 2), encode(blob)),
    )
    d1 = ViewDetections(v1, inst1.shape, np.zeros((1, 4)), ("coffee mug",), np.ones(1), (encode((inst1 == 1) | (inst1 == 2)),))
    s = noise_statistics(tiny, {v0: d0, v1: d1})
    assert s["views"] == 2 and s["detections"] == 4 and s["false_positives_per_view"] == 0.5
    # view 0: mug right, the bowl called "coffee mug"; view 1: the merged mug+bowl, named by the bowl (larger).
    assert s["label_accuracy"] == pytest.approx(1 / 3) and s["mean_distinct_labels"] == 1.0
    visible = [(v, k) for v in (v0, v1) for k, x in tiny.visibility[v].items() if x.visible_fraction > 0.5]
    assert s["recall"] == pytest.approx(3 / len(visible))
    assert s["merge_rate"] == pytest.approx(1 / 3)
    assert s["wrong_label_repeat"] == 1.0  # the bowl's "coffee mug" repeats in view 1
    assert math.isnan(noise_statistics(tiny, [])["label_accuracy"])


# --------------------------------------------------------------------------- on a generated scene


@pytest.fixture(scope="module")
def generated(synthref_scene):
    """The session's generated scene (conftest: seed 0, 6 objects, 48 views, 160x120)."""
    return load_synthref(synthref_scene, load_gaussians=False)


def _stats(sr, profile: str, seeds=range(6), **overrides) -> list[dict]:
    out = []
    for seed in seeds:
        det = SimulatedDetector(sr, profile=profile, seed=seed, **overrides)
        out.append(noise_statistics(sr, _all(det)))
    return out


def _mean(rows: list[dict], key: str) -> float:
    return float(np.nanmean([r[key] for r in rows]))


def test_clean_on_a_generated_scene(generated):
    (s,) = _stats(generated, "clean", seeds=[0])
    assert s["label_accuracy"] == 1.0 and s["recall"] == 1.0 and s["mean_mask_iou"] == 1.0
    assert s["false_positives_per_view"] == 0 and s["merge_rate"] == 0 and s["mean_distinct_labels"] == 1


def test_paper_like_meets_the_calibration_targets(generated):
    """The calibration bands (the benchmark checks them over 5 scenes; here 6 detector seeds on one)."""
    rows = _stats(generated, "paper-like")
    means = {k: _mean(rows, k) for k in PAPER_LIKE_TARGETS}
    assert not target_misses(means), means
    assert 0.55 <= means["label_accuracy"] <= 0.70 and 0.88 <= means["recall"] <= 0.97
    assert 0.02 < _mean(rows, "false_positives_per_view") < 0.5
    assert 0.8 < _mean(rows, "mean_mask_iou") < 0.97  # boundary noise, but masks stay the object's
    assert 0 < _mean(rows, "merge_rate") < 0.1
    hard = _stats(generated, "hard")
    assert _mean(hard, "label_accuracy") < means["label_accuracy"] - 0.15
    assert _mean(hard, "recall") < means["recall"] - 0.1
    assert _mean(hard, "false_positives_per_view") > 2 * _mean(rows, "false_positives_per_view")
    assert _mean(hard, "mean_mask_iou") < _mean(rows, "mean_mask_iou")


def test_wrong_labels_persist_along_the_path(generated):
    rows = _stats(generated, "paper-like")
    repeat, wrong = _mean(rows, "wrong_label_repeat"), _mean(rows, "wrong_label_rate")
    # Independent draws would repeat a wrong label with the probability of that label (~0.05).
    independent = _mean(_stats(generated, "paper-like", label_persistence=0.0), "wrong_label_repeat")
    assert repeat > wrong + 0.2 and repeat > 0.55 and independent < 0.2

    # Runs of one label along the path are several times longer than with independent draws.
    def mean_run(persistence: float) -> float:
        runs = []
        for seed in range(6):
            det = SimulatedDetector(generated, seed=seed, label_persistence=persistence)
            runs += [len(run) for o in generated.objects for run in _runs(det.label_path(o.id))]
        return float(np.mean(runs))

    assert mean_run(0.7) > 2.5 * mean_run(0.0)


def _runs(labels: list[str]) -> list[list[str]]:
    out: list[list[str]] = []
    for label in labels:
        if out and out[-1][-1] == label:
            out[-1].append(label)
        else:
            out.append([label])
    return out


def test_misses_grow_with_occlusion_and_scores_follow_visibility(generated):
    seen, scored = [], []  # (visible fraction, detected), (visible fraction, label correct, score)
    for seed in range(6):
        det = SimulatedDetector(generated, seed=seed)
        for vid in generated.view_ids:
            d = det.detect_view(vid)
            obj, _ = assign_objects(generated, d)
            vis = generated.visibility[vid]
            for oid, v in vis.items():
                if v.visible_pixels:
                    seen.append((v.visible_fraction, oid in obj))
            for i, oid in enumerate(obj.tolist()):
                if oid:
                    scored.append((vis[oid].visible_fraction, d.labels[i] == generated.object(oid).category, d.scores[i]))
    f, hit = np.array(seen).T
    rates = [hit[(f >= lo) & (f < hi)].mean() for lo, hi in [(0, 0.3), (0.3, 0.6), (0.6, 1.01)]]
    assert min(((f >= 0) & (f < 0.3)).sum(), ((f >= 0.3) & (f < 0.6)).sum()) >= 20  # enough occluded samples
    assert rates[0] < rates[1] < rates[2] and rates[0] < 0.5 and rates[2] > 0.85
    vf, correct, score = np.array(scored).T
    assert score[correct == 1].mean() > score[correct == 0].mean() + 0.05
    assert np.corrcoef(vf, score)[0, 1] > 0.2
    assert ((score > 0) & (score < 1)).all()


def test_detect_through_the_cli(tiny, tmp_path):
    from typer.testing import CliRunner

    from trackref3d.cli import app
    from trackref3d.perception.records import from_table
    from trackref3d.storage import read_parquet

    out = tmp_path / "dets.parquet"
    spec = f"simulated:{tiny.uri}?profile=paper-like&seed=4"
    result = CliRunner().invoke(app, ["detect", "--scene", tiny.uri, "--detector", spec, "--out", str(out)])
    assert result.exit_code == 0, result.output
    got = from_table(read_parquet(str(out)), str(out))
    assert [got[v] for v in tiny.view_ids] == _all(SimulatedDetector(tiny, seed=4))
    # With the simulated segmenter the masks are the matched objects' (clean: exact) masks.
    seg = f"simulated:{tiny.uri}?profile=clean"
    result = CliRunner().invoke(
        app, ["detect", "--scene", tiny.uri, "--detector", spec, "--segmenter", seg, "--out", str(out), "--overwrite"]
    )
    assert result.exit_code == 0, result.output
    got = from_table(read_parquet(str(out)), str(out))
    assert sum(len(d) for d in got.values()) == sum(len(d) for d in _all(SimulatedDetector(tiny, seed=4)))
    # A bare 'simulated' spec means the scene being processed.
    result = CliRunner().invoke(
        app, ["detect", "--scene", tiny.uri, "--detector", "simulated?seed=4", "--out", str(out), "--overwrite"]
    )
    assert result.exit_code == 0, result.output
    assert [from_table(read_parquet(str(out)), str(out))[v] for v in tiny.view_ids] == _all(SimulatedDetector(tiny, seed=4))
