"""Tracking: Gaussian supports, the Gaussian-ID tracker's rules (re-entry, one mask per track per
view, merging), the flow tracker's rules (propagation, IoU matching, closing), track_scene,
the metrics against hand-computed values, the oracle, and bad input."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from trackref3d.errors import ConfigError
from trackref3d.perception.records import ViewDetections
from trackref3d.render import Contributions
from trackref3d.synth import SimulatedDetector, load_synthref
from trackref3d.synth.generate import SceneParams, make_scene
from trackref3d.synth.oracle import oracle_tracks, synthref_ground_truth
from trackref3d.tracking import (
    UNTRACKED,
    FlowTracker,
    GaussianIdTracker,
    GaussianSupport,
    TrackSet,
    ViewSupports,
    check_tracker,
    fragmentation,
    id_switches,
    idf1,
    mask_supports,
    purity,
    register_tracker,
    scene_supports,
    track_scene,
    trackers,
    tracking_metrics,
    tracks_per_object,
    view_supports,
)
from trackref3d.tracking.synthetic import synthetic_supports

# --------------------------------------------------------------------------- helpers


def _views(spec: dict[str, tuple[list[tuple[list[int], float]], list[int]]]):
    """Detections and supports from ``{view: ([(gaussian ids, share), ...], visible ids)}``."""
    dets, sups = {}, {}
    for vid, (masks, visible) in spec.items():
        supports = tuple(GaussianSupport(np.asarray(sorted(ids), np.int64), np.full(len(ids), w)) for ids, w in masks)
        sups[vid] = ViewSupports(vid, supports, GaussianSupport(np.asarray(visible, np.int64), np.ones(len(visible))))
        dets[vid] = ViewDetections(vid, (4, 4), np.zeros((len(masks), 4)), ("thing",) * len(masks), np.full(len(masks), 0.5))
    return dets, sups


def _track_of(ts: TrackSet, vid: str, det: int) -> int:
    return ts.track_of(vid, det)


A, B, C = list(range(0, 100)), list(range(100, 200)), list(range(300, 400))
BACKGROUND = list(range(200, 300))
ALL = A + B + C + BACKGROUND


@pytest.fixture(scope="module")
def small_scene(tmp_path_factory):
    """A generated SynthRef scene (4 objects, 16 views, 96x72; ~10 s) with paper-like detections."""
    uri = str(tmp_path_factory.mktemp("synthref") / "small")
    make_scene(uri, SceneParams(seed=0, objects=4, views=16, width=96, height=72))
    sr = load_synthref(uri)
    det = SimulatedDetector(sr, profile="paper-like", seed=0)
    dets = {v: det.detect_view(v) for v in sr.view_ids}
    return sr, dets, synthref_ground_truth(sr, dets)


@pytest.fixture(scope="module")
def small_gaussian(small_scene):
    sr, dets, _ = small_scene
    return track_scene(sr.scene, dets, tracker="gaussian")


# --------------------------------------------------------------------------- supports


def _contributions() -> Contributions:
    """2 pixels, 3 Gaussians: pixel 0 <- g0 0.6, g1 0.3; pixel 1 <- g1 0.5, g2 0.01."""
    return Contributions(
        width=2,
        height=1,
        num_gaussians=3,
        offsets=torch.tensor([0, 2, 4]),
        ids=torch.tensor([0, 1, 1, 2]),
        weights=torch.tensor([0.6, 0.3, 0.5, 0.01]),
        transmittance=torch.tensor([0.1, 0.49]),
        dropped=torch.zeros(2),
    )


def test_mask_supports_hand_computed():
    c = _contributions()
    masks = np.array([[[True, False]], [[False, True]], [[False, False]]])
    s0, s1, s2 = mask_supports(c, masks, min_weight=0.05)
    # g2's total weight (0.01 px) is below min_visible: never in a support
    assert s0.ids.tolist() == [0, 1] and np.allclose(s0.weights, [1.0, 0.3 / 0.8])
    assert s1.ids.tolist() == [1] and np.allclose(s1.weights, [0.5 / 0.8])
    assert len(s2) == 0
    assert mask_supports(c, masks[:1], min_weight=0.4)[0].ids.tolist() == [0]  # 0.375 is dropped
    vs = view_supports(c, masks, view_id="v")
    assert vs.visible.ids.tolist() == [0, 1] and np.allclose(vs.visible.weights, [0.6, 0.8])
    assert view_supports(c, masks, min_visible=0.001).visible.ids.tolist() == [0, 1, 2]
    with pytest.raises(ValueError, match=r"masks have shape \(1, 2, 2\); expected \(M, 1, 2\)"):
        mask_supports(c, np.zeros((1, 2, 2), bool))
    with pytest.raises(ValueError, match="min_weight must lie in"):
        mask_supports(c, masks, min_weight=1.5)


def test_scene_supports_select_the_objects_gaussians(small_scene):
    sr, dets, _ = small_scene
    owner = sr.gaussian_object_ids()
    vid = sr.view_ids[3]
    inst = sr.instance_map(vid)
    ids = [k for k in np.unique(inst) if k]
    gt_masks = ViewDetections(vid, inst.shape, np.zeros((len(ids), 4)), ("x",) * len(ids), np.ones(len(ids)))
    gt_masks = gt_masks.with_masks(np.stack([inst == k for k in ids]))
    sup = scene_supports(sr.scene, {vid: gt_masks}, view_ids=[vid])[vid]
    for k, s in zip(ids, sup.supports):
        mass = np.bincount(owner[s.ids], weights=s.weights, minlength=len(sr.objects) + 1)
        # a ground-truth mask's support is its object's Gaussians, with no other object's, plus some table
        # Gaussians seen only through the object (under a plate's surfels): all their weight is in the mask
        assert mass[k] >= 0.75 * mass.sum() and np.delete(mass, [0, k]).sum() <= 0.02 * mass.sum()
    assert np.isin(np.concatenate([s.ids for s in sup.supports]), sup.visible.ids).all()
    # a view without detections and a view with none still get their visible Gaussians
    a, b = sr.view_ids[:2]
    out = scene_supports(sr.scene, {a: ViewDetections.empty(a, inst.shape)}, view_ids=[a, b])
    assert len(out[a]) == len(out[b]) == 0 and len(out[a].visible) > 1000
    no_masks = {a: ViewDetections(a, inst.shape, np.zeros((1, 4)), ("x",), np.ones(1))}
    with pytest.raises(ValueError, match=f"view '{a}': detections have no masks"):
        scene_supports(sr.scene, no_masks, view_ids=[a])


# --------------------------------------------------------------------------- Gaussian-ID tracker rules


def test_reentry_keeps_identity():
    # A is seen from one side (0-59) in views 0-2, leaves for 5 views, and re-enters showing 30-99; C
    # appears while A is away. Views 8-9 share only A's Gaussians 30-59 with the views before.
    spec = {}
    for t in range(10):
        masks = [(B, 1.0)]
        visible = B + BACKGROUND
        if t <= 2:
            masks.append((A[:60], 0.9))
            visible = visible + A[:60]
        elif t <= 7:
            masks.append((C, 0.9))
            visible = visible + C
        else:
            masks.append((A[30:], 0.9))
            visible = visible + A[30:]
        spec[f"{t:02d}"] = (masks, sorted(visible))
    dets, sups = _views(spec)
    ts = GaussianIdTracker(merge=False).track(list(spec), dets, sups)
    ts.check(dets)
    assert _track_of(ts, "08", 1) == _track_of(ts, "09", 1) == _track_of(ts, "00", 1)
    assert _track_of(ts, "05", 1) != _track_of(ts, "00", 1)
    assert len(ts) == 3
    # a frame-to-frame rule would have lost A: the previous frame holding it is five views back
    assert ts.stats["merged"] == 0


def test_an_object_back_after_many_views_from_its_other_side_keeps_its_identity():
    # A (Gaussians 0-99) is seen from one side (0-59) in views 0-4, then is out of the frame for 40 views
    # (C is seen meanwhile), and comes back showing its other side (50-99): too little of the mask lies on
    # Gaussians A's track has seen (10 of 50 < min_common), so it opens a second track. From view 50 on, A
    # is seen whole; in view 52 the detector also boxes the side it came back with (50-99), and that
    # mask takes the second track while A's whole mask takes the first: the fragments co-occur once.
    spec = {}
    for t in range(60):
        masks, visible = [(B, 1.0)], B + BACKGROUND
        if t < 5:
            masks.append((A[:60], 0.9))
            visible = visible + A[:60]
        elif t < 45:
            masks.append((C, 0.9))
            visible = visible + C
        elif t < 50:
            masks.append((A[50:], 0.9))
            visible = visible + A[50:]
        else:
            masks += [(A, 0.9)] + ([(A[50:], 0.9)] if t == 52 else [])
            visible = visible + A
        spec[f"{t:02d}"] = (masks, sorted(visible))
    dets, sups = _views(spec)
    of_a = [(v, d) for v, (masks, _) in spec.items() for d, (ids, _) in enumerate(masks) if ids[0] < 100]
    ts = GaussianIdTracker().track(list(spec), dets, sups)
    ts.check(dets)
    tracks_of_a = [_track_of(ts, v, d) for v, d in of_a]
    assert len({k for k in tracks_of_a if k != UNTRACKED}) == 1 and tracks_of_a.count(UNTRACKED) <= 1
    assert _track_of(ts, "00", 1) == _track_of(ts, "47", 1) == _track_of(ts, "59", 1)
    assert len(ts) == 3  # A, B, C
    assert ts.stats["opened"] == 4 and ts.stats["merged"] == 1 and ts.stats["merge_dropped"] == 1  # A's second track


def test_one_mask_per_track_per_view_and_no_merge_of_cooccurring_tracks():
    # view 1 holds A twice (a duplicate, e.g. two boxes on one object); view 2 holds A and B merged
    spec = {
        "0": ([(A, 1.0), (B, 1.0)], A + B),
        "1": ([(A, 1.0), (A[:80], 1.0), (B, 1.0)], A + B),
        "2": ([(A + B[:40], 1.0)], A + B),
        "3": ([(A, 1.0), (B, 1.0)], A + B),
    }
    dets, sups = _views(spec)
    # without the part rule and with no shared view allowed in a merge
    ts = GaussianIdTracker(part_threshold=None, merge_overlap=0).track(list(spec), dets, sups)
    ts.check(dets)  # members in capture order, at most one per view
    a = _track_of(ts, "0", 0)
    assert _track_of(ts, "1", 0) == a and _track_of(ts, "1", 1) != a  # the better match wins, the other opens a track
    assert _track_of(ts, "1", 1) != _track_of(ts, "1", 2)
    assert _track_of(ts, "2", 0) == a and _track_of(ts, "3", 0) == a  # the merged mask goes to A (J = 100 / 140)
    assert _track_of(ts, "3", 1) == _track_of(ts, "0", 1)
    # the duplicate's track is almost identical to A's, but they co-occur in view 1: never merged
    assert len(ts) == 3
    for t in ts.tracks.values():
        assert len(set(t.view_ids)) == len(t)
    # by default the second mask of A lies within A's track (a part): left untracked, no second track
    default = GaussianIdTracker().track(list(spec), dets, sups)
    default.check(dets)
    assert _track_of(default, "1", 1) == UNTRACKED and default.stats["parts"] == 1 and len(default) == 2


def test_duplicate_masks_of_one_view_stay_untracked():
    # view 1 boxes A twice with (nearly) the same mask: the higher-scored one is tracked, its twin is
    # not (else it opens a second track of A that co-occurs with the first and can never merge).
    spec = {
        "0": ([(A, 1.0), (B, 1.0)], A + B),
        "1": ([(A[:95], 1.0), (A, 1.0), (B, 1.0)], A + B),
        "2": ([(A, 1.0), (B, 1.0)], A + B),
    }
    dets, sups = _views(spec)
    dets["1"] = ViewDetections("1", (4, 4), np.zeros((3, 4)), ("thing",) * 3, np.array([0.4, 0.8, 0.5]))
    ts = GaussianIdTracker().track(list(spec), dets, sups)
    a = _track_of(ts, "0", 0)
    assert _track_of(ts, "1", 1) == a and _track_of(ts, "1", 0) == UNTRACKED  # J = 0.95: the 0.4 one is the twin
    assert len(ts) == 2 and ts.stats["duplicates"] == 1
    old = dict(part_threshold=None, merge_overlap=0)  # nothing else leaves the twin out
    kept = GaussianIdTracker(duplicate_threshold=None, **old).track(list(spec), dets, sups)
    assert _track_of(kept, "1", 0) not in (UNTRACKED, a) and kept.stats["duplicates"] == 0
    assert GaussianIdTracker(duplicate_threshold=0.99, **old).track(list(spec), dets, sups).stats["duplicates"] == 0
    with pytest.raises(ValueError, match="duplicate_threshold"):
        GaussianIdTracker(duplicate_threshold=0)


def test_merge_pass_joins_tracks_that_share_gaussians_and_never_cooccur():
    # A is masked with full shares in views 0-2 and with weak ones (0.6) in views 3-5: with a strict
    # match threshold the online pass opens a second track; the merge pass joins them (J = 0.6).
    spec = {str(t): ([(A, 1.0 if t < 3 else 0.6), (B, 1.0)], A + B) for t in range(6)}
    dets, sups = _views(spec)
    ids = list(spec)
    strict = dict(match_threshold=0.95, merge_threshold=0.5)
    ts = GaussianIdTracker(merge=False, **strict).track(ids, dets, sups)
    assert len(ts) == 3 and _track_of(ts, "3", 0) != _track_of(ts, "0", 0)
    merged = GaussianIdTracker(**strict).track(ids, dets, sups)
    merged.check(dets)
    assert len(merged) == 2 and merged.stats["merged"] == 1
    assert _track_of(merged, "3", 0) == _track_of(merged, "0", 0)
    assert np.allclose(merged.tracks[_track_of(merged, "0", 0)].support.weights, 0.8)  # mean over the six views
    assert len(GaussianIdTracker(match_threshold=0.95, merge_threshold=0.7).track(ids, dets, sups)) == 3
    # a later view where both kinds of masks of A co-occur: with no shared view allowed the two A tracks stay apart
    spec["6"] = ([(A, 1.0), (A, 0.6)], A + B)
    dets, sups = _views(spec)
    both = GaussianIdTracker(merge_overlap=0, **strict).track(list(spec), dets, sups)
    both.check(dets)
    assert _track_of(both, "6", 0) != _track_of(both, "6", 1) and len(both) == 3
    # by default one shared view does not block the merge: the shorter (here: the later) track's mask there is dropped
    one = GaussianIdTracker(**strict).track(list(spec), dets, sups)
    one.check(dets)
    assert len(one) == 2 and one.stats["merge_dropped"] == 1
    assert _track_of(one, "6", 0) == _track_of(one, "3", 0) == _track_of(one, "0", 0) and _track_of(one, "6", 1) == UNTRACKED


def test_a_part_mask_beside_the_whole_object_leaves_one_track():
    # A is masked whole in every view; in view 4 the detector also boxes its upper half (Gaussians 0-49,
    # a lower score). The part is no duplicate (J = 0.5 < 0.9) and matches A's track (J = 0.5), but A's
    # whole mask takes the track; on its own it would open a second track of A that co-occurs with A's
    # main track in view 4 and so could never be merged into it.
    spec = {f"{t:02d}": ([(A, 0.9), (B, 0.9)] + ([(A[:50], 0.9)] if t == 4 else []), A + B + BACKGROUND) for t in range(10)}
    dets, sups = _views(spec)
    dets["04"] = ViewDetections("04", (4, 4), np.zeros((3, 4)), ("thing",) * 3, np.array([0.8, 0.8, 0.3]))
    ts = GaussianIdTracker().track(list(spec), dets, sups)
    ts.check(dets)
    assert len(ts) == 2 and _track_of(ts, "04", 2) == UNTRACKED and ts.stats["parts"] == 1
    assert _track_of(ts, "04", 0) == _track_of(ts, "00", 0) == _track_of(ts, "09", 0)


def test_a_mask_of_two_tracked_objects_joins_neither():
    # A and B are masked apart in views 0-5; in view 6 one mask covers both (the detector merged them,
    # and the ground truth gives it to one of them). Matched to either track it would put a detection of
    # one object into the other's track (and the other's Gaussians into its support), a fragment of the
    # first object however long the capture; left untracked it is neither. A mask grazing B (A plus 10
    # of B's Gaussians) is still A's.
    spec = {f"{t}": ([(A, 0.9), (B, 0.9)], A + B + BACKGROUND) for t in range(6)}
    spec["6"] = ([(A + B, 0.9)], A + B + BACKGROUND)
    spec["7"] = ([(A + B[:10], 0.9), (B[10:], 0.9)], A + B + BACKGROUND)
    dets, sups = _views(spec)
    ts = GaussianIdTracker().track(list(spec), dets, sups)
    ts.check(dets)
    assert _track_of(ts, "6", 0) == UNTRACKED and ts.stats["merged_masks"] == 1 and len(ts) == 2
    assert _track_of(ts, "7", 0) == _track_of(ts, "0", 0) and _track_of(ts, "7", 1) == _track_of(ts, "0", 1)


def test_empty_masks_and_views_without_detections():
    spec = {"0": ([(A, 1.0), ([], 1.0)], A + B), "1": ([], A + B), "3": ([(A, 1.0)], A + B)}
    dets, sups = _views(spec)
    ids = ["0", "1", "2", "3"]  # view 2 has no detections at all
    ts = GaussianIdTracker().track(ids, dets, sups)
    ts.check(dets)
    assert _track_of(ts, "0", 1) == UNTRACKED and ts.stats["empty_supports"] == 1
    assert ts.assignment["1"].shape == (0,) and ts.assignment["2"].shape == (0,)
    assert _track_of(ts, "3", 0) == _track_of(ts, "0", 0) and len(ts) == 1
    nothing = GaussianIdTracker().track(ids, {}, {})
    assert len(nothing) == 0 and all(a.shape == (0,) for a in nothing.assignment.values())


def test_tracks_report_support_centroid_and_extent():
    s = synthetic_supports(objects=4, views=60, masks_per_view=4, gaussians_per_object=120, background=800, seed=3)
    ts = GaussianIdTracker().track(s.view_ids, s.detections, s.supports, means=s.means)
    ts.check(s.detections)
    m = tracking_metrics(ts, s.ground_truth)
    assert m["purity"] > 0.97 and m["idr"] > 0.9
    objs = np.concatenate([s.ground_truth[v] for v in s.view_ids])
    tracks = np.concatenate([ts.assignment[v] for v in s.view_ids])
    for o in range(1, 5):
        main = np.bincount(tracks[(objs == o) & (tracks >= 0)]).argmax()
        t = ts.tracks[int(main)]
        owned = s.owner[t.support.ids] == o
        assert owned.mean() > 0.95  # the support is the object's Gaussians
        centre = s.means[s.owner == o].mean(0)
        assert np.linalg.norm(np.asarray(t.centroid) - centre) < 0.02
        assert 0.05 < t.extent[0] < 0.11  # the object's Gaussians lie on a sphere of radius 0.05


def test_gaussian_tracker_on_a_synthref_scene(small_scene, small_gaussian):
    sr, dets, gt = small_scene
    ts = small_gaussian
    ts.check(dets)
    assert ts.tracker == "gaussian" and ts.stats["supports_s"] > 0
    m = tracking_metrics(ts, gt)
    assert m["idf1"] >= 0.9 and m["purity"] >= 0.95, m
    # each track's centroid lies in its object's box, its extent is the object's size (metres, canonical
    # frame; the centroid leans to the sides the cameras see, so it is not the box centre)
    owner, objs = sr.gaussian_object_ids(), {o.id: o for o in sr.objects}
    checked = 0
    for t in ts.tracks.values():
        ids = [int(gt[v][d]) for v, d in t.members]
        major = max(set(ids), key=ids.count)
        if major and len(t) >= 4:
            o = objs[major]
            assert np.mean(owner[t.support.ids] == major) > 0.7
            assert (np.asarray(o.bbox_min) - 0.01 <= t.centroid).all() and (t.centroid <= np.asarray(o.bbox_max) + 0.01).all()
            assert (np.asarray(t.extent) <= np.asarray(o.size) + 0.02).all() and max(t.extent) >= 0.5 * max(o.size)
            checked += 1
    assert checked >= len(objs) - 1


# --------------------------------------------------------------------------- flow tracker


def _blobs(frames: int, present: dict[int, set[int]] | None = None):
    """Two textured discs on a textured background: disc 0 moves 2 px right per frame, disc 1 is still.
    ``present`` lists, per disc, the frames in which it is detected (default all)."""
    rng = np.random.default_rng(0)
    h, w = 64, 96
    bg = (rng.random((h, w, 3)) * 80 + 40).astype(np.uint8)
    tex = (rng.random((h, w, 3)) * 60 + 180).astype(np.uint8)
    ys, xs = np.mgrid[:h, :w] + 0.5
    images, dets = {}, {}
    for t in range(frames):
        discs = [(xs - (20 + 2 * t)) ** 2 + (ys - 20) ** 2 <= 64, (xs - 70) ** 2 + (ys - 45) ** 2 <= 49]
        img = bg.copy()
        for m in discs:
            img[m] = np.roll(tex, 2 * t if m is discs[0] else 0, axis=1)[m]
        vid = f"{t:03d}"
        images[vid] = img
        keep = [i for i in range(2) if present is None or t in present.get(i, set(range(frames)))]
        masks = np.stack([discs[i] for i in keep]) if keep else np.zeros((0, h, w), bool)
        d = ViewDetections(vid, (h, w), np.zeros((len(keep), 4)), tuple(f"disc{i}" for i in keep), np.ones(len(keep)))
        dets[vid] = d.with_masks(masks)
    return list(images), dets, images.__getitem__


def test_flow_tracker_follows_moving_blobs():
    ids, dets, images = _blobs(12)
    ts = FlowTracker().track(ids, dets, images)
    ts.check(dets)
    assert len(ts) == 2 and all(len(t) == 12 for t in ts.tracks.values())


def test_flow_tracker_bridges_short_misses_and_closes_long_ones():
    frames = 16
    short = {1: set(range(frames)) - {4, 5, 6}}  # the still disc is missed 3 times
    ids, dets, images = _blobs(frames, short)
    ts = FlowTracker(max_missed=3).track(ids, dets, images)
    assert len(ts) == 2 and ts.stats["closed"] == 0
    long = {1: set(range(frames)) - set(range(3, 10))}  # missed 7 times: closed after more than 3
    ids, dets, images = _blobs(frames, long)
    ts = FlowTracker(max_missed=3).track(ids, dets, images)
    ts.check(dets)
    assert len(ts) == 3 and ts.stats["closed"] == 1
    assert _track_of(ts, "010", 1) != _track_of(ts, "002", 1)
    assert len(FlowTracker(max_missed=10).track(ids, dets, images)) == 2


def test_flow_tracker_iou_threshold_and_empty_masks():
    ids, dets, images = _blobs(4)
    m2, m3 = dets["002"].mask_array(), dets["003"].mask_array()
    m2[0] = np.roll(m2[0], 18, axis=1)  # the moving disc's mask lands beside it: IoU 0 with the propagated one
    m3[0] = False  # an empty mask
    dets["002"], dets["003"] = dets["002"].with_masks(m2), dets["003"].with_masks(m3)
    ts = FlowTracker().track(ids, dets, images)
    ts.check(dets)
    assert _track_of(ts, "002", 0) != _track_of(ts, "001", 0)  # not matched: a new track
    assert _track_of(ts, "003", 0) == UNTRACKED
    assert _track_of(ts, "003", 1) == _track_of(ts, "002", 1) == _track_of(ts, "000", 1)
    assert len(ts) == 3


def test_flow_tracker_on_a_synthref_scene(small_scene, small_gaussian):
    sr, dets, gt = small_scene
    ts = track_scene(sr.scene, dets, tracker="flow")
    ts.check(dets)
    m, none = tracking_metrics(ts, gt), tracking_metrics(track_scene(sr.scene, dets, tracker="none"), gt)
    assert m["purity"] >= 0.95 and m["idf1"] > none["idf1"] + 0.3
    assert tracking_metrics(small_gaussian, gt)["idf1"] > m["idf1"]  # 22.5 degrees between views: flow struggles


# --------------------------------------------------------------------------- metrics, oracle


def _hand_tracks():
    view_ids = ["v0", "v1", "v2"]
    assign = {"v0": [0, 1], "v1": [0, 2, 3], "v2": [1, 2, UNTRACKED]}
    gt = {"v0": [1, 2], "v1": [1, 2, 0], "v2": [1, 2, 1]}
    ts = TrackSet.from_assignment(view_ids, {k: np.array(v) for k, v in assign.items()}, "test")
    return ts, {k: np.array(v) for k, v in gt.items()}


def test_metrics_against_hand_computed_values():
    ts, gt = _hand_tracks()
    # tracks x objects: t0 {1: 2}, t1 {2: 1, 1: 1}, t2 {2: 2}, t3 false positive. Best matching t0-1, t2-2: IDTP 4;
    # 7 tracked detections -> IDFP 3; 7 object detections -> IDFN 3.
    m = idf1(ts, gt)
    assert (m["idtp"], m["idfp"], m["idfn"]) == (4, 3, 3) and m["idf1"] == pytest.approx(8 / 14)
    assert id_switches(ts, gt) == 2  # object 1: 0, 0, 1 (the untracked one skipped); object 2: 1, 2, 2
    assert purity(ts, gt) == pytest.approx(5 / 6)
    assert fragmentation(ts, gt) == 2.0
    assert tracking_metrics(ts, gt)["untracked"] == 1
    # only t0 holds 2 detections of object 1, only t2 of object 2
    assert tracks_per_object(ts, gt, min_detections=2) == 1.0 and np.isnan(tracks_per_object(ts, gt))
    assert tracks_per_object(ts, gt, min_detections=1) == 2.0  # object 1: t0, t1; object 2: t1, t2
    with pytest.raises(ValueError, match="view 'v1': 3 assigned detections but 2 ground-truth ids"):
        idf1(ts, {**gt, "v1": np.array([1, 2])})
    with pytest.raises(ValueError, match="ground truth for views the TrackSet lacks"):
        idf1(ts, {**gt, "v9": np.array([1])})


def test_oracle_tracks_are_perfect():
    view_ids = ["a", "b"]
    dets = {v: ViewDetections(v, (2, 2), np.zeros((3, 4)), ("x",) * 3, np.array([0.5, 0.9, 0.4])) for v in view_ids}
    gt = {"a": np.array([1, 1, 0]), "b": np.array([2, 1, 2])}  # duplicates of 1 in a, of 2 in b
    o = oracle_tracks(view_ids, dets, gt)
    o.check(dets)
    assert o.tracker == "oracle" and o.track_of("a", 1) == o.track_of("b", 1)  # the higher score keeps the track
    assert o.track_of("b", 0) != o.track_of("b", 2) and len(o) == 5
    u = oracle_tracks(view_ids, dets, gt, false_positives="untracked")
    assert u.track_of("a", 2) == UNTRACKED and u.track_of("a", 0) == UNTRACKED and len(u) == 2
    m = tracking_metrics(u, gt)
    assert m["purity"] == 1.0 and m["id_switches"] == 0 and m["fragmentation"] == 1.0 and m["idp"] == 1.0


def test_track_scene_oracle_and_none(small_scene):
    sr, dets, gt = small_scene
    o = track_scene(sr.scene, dets, tracker="oracle")
    m = tracking_metrics(o, gt)
    assert o.tracker == "oracle" and m["id_switches"] == 0 and m["purity"] == 1.0
    n = track_scene(sr.scene, list(dets.values()), tracker="none")
    assert n.tracker == "none" and len(n) == sum(len(d) for d in dets.values())


# --------------------------------------------------------------------------- bad input


def test_track_scene_errors(small_scene):
    sr, dets, _ = small_scene
    with pytest.raises(ConfigError, match=r"tracker: unknown tracker 'deva' \(choose from gaussian, flow, none, oracle\)"):
        track_scene(sr.scene, dets, tracker="deva")
    bare = load_synthref(sr.uri, load_gaussians=False).scene
    with pytest.raises(ConfigError, match="the gaussian tracker needs the scene's 3DGS model, and this scene has none"):
        track_scene(bare, dets, tracker="gaussian")
    with pytest.raises(ConfigError, match=r"tracker=oracle: unknown option\(s\) seed; it takes false_positives, ground_truth"):
        track_scene(sr.scene, dets, tracker="oracle", seed=1)
    with pytest.raises(ConfigError, match=r"tracker=none: unknown option\(s\) seed; it takes none"):
        track_scene(sr.scene, dets, tracker="none", seed=1)
    with pytest.raises(ConfigError, match=r"tracker=flow: unknown option\(s\) match_threshold"):
        track_scene(sr.scene, dets, tracker="flow", match_threshold=0.5)
    with pytest.raises(ConfigError, match="max_missed must be a non-negative integer"):
        track_scene(sr.scene, dets, tracker="flow", max_missed=-1)
    with pytest.raises(ConfigError, match="match_threshold must be a number in"):
        track_scene(sr.scene, dets, tracker="gaussian", match_threshold=2)
    with pytest.raises(ConfigError, match=r"detections of views the scene lacks: \['nope'\]"):
        track_scene(sr.scene, {"nope": ViewDetections.empty("nope", (72, 96))}, tracker="none")


def test_tracker_input_errors():
    dets, sups = _views({"0": ([(A, 1.0)], A), "1": ([(A, 1.0)], A)})
    with pytest.raises(ValueError, match="view '1': 1 detections but no supports"):
        GaussianIdTracker().track(["0", "1"], dets, {"0": sups["0"]})
    with pytest.raises(ValueError, match="detections of views the scene lacks"):
        GaussianIdTracker().track(["0"], dets, sups)
    bad = {"0": ViewSupports("0", sups["0"].supports, GaussianSupport(np.arange(10), np.ones(10)))}
    with pytest.raises(ValueError, match="not visible in the view"):
        GaussianIdTracker().track(["0"], {"0": dets["0"]}, bad)
    ids, blobs, images = _blobs(2)
    no_masks = {v: ViewDetections(v, d.image_size, d.boxes, d.labels, d.scores) for v, d in blobs.items()}
    with pytest.raises(ValueError, match="view '000': detections have no masks"):
        FlowTracker().track(ids, no_masks, images)
    with pytest.raises(ValueError, match="must be RGB uint8"):
        FlowTracker().track(ids, blobs, lambda v: np.zeros((64, 96), np.uint8))
    with pytest.raises(ValueError, match="preset must be one of"):
        FlowTracker(preset="slow")


# --------------------------------------------------------------------------- the tracker registry


def test_trackers_and_the_one_check(small_scene):
    sr, _, _ = small_scene
    assert trackers()[:4] == ["gaussian", "flow", "none", "oracle"]  # oracle: the synthref plugin
    check_tracker("flow")
    check_tracker("gaussian", sr.scene)
    with pytest.raises(ConfigError, match=r"^tracker: unknown tracker 'deva' \(choose from gaussian, flow, none, oracle"):
        check_tracker("deva")
    bare = load_synthref(sr.uri, load_gaussians=False).scene
    check_tracker("flow", bare)
    with pytest.raises(ConfigError, match=f"^{bare.uri}: the gaussian tracker needs the scene's 3DGS model"):
        check_tracker("gaussian", bare)


def test_register_a_tracker(small_scene, monkeypatch):
    from trackref3d.tracking import api

    sr, dets, _ = small_scene
    seen = {}

    def every_mask_alone(scene, detections, *, tag="x"):
        seen.update(scene=scene.scene_id, views=sorted(detections), tag=tag)
        return TrackSet.singletons([v.view_id for v in scene.views], detections)

    monkeypatch.setattr(api, "_ADDED", dict(api._ADDED))  # restored afterwards
    register_tracker("alone", every_mask_alone)
    assert trackers()[:3] == ["gaussian", "flow", "none"] and trackers()[3:] == sorted(["alone", "oracle"])
    assert len(track_scene(sr.scene, dets, tracker="alone", tag="y")) == sum(len(d) for d in dets.values())
    assert seen == {"scene": sr.scene.scene_id, "views": sorted(dets), "tag": "y"}
    with pytest.raises(ConfigError, match=r"tracker=alone: unknown option\(s\) tags; it takes tag"):
        track_scene(sr.scene, dets, tracker="alone", tags="y")
    with pytest.raises(ValueError, match="already registered"):
        register_tracker("alone", every_mask_alone)
    with pytest.raises(ValueError, match="built-in"):
        register_tracker("flow", every_mask_alone)


def every_mask_alone_by_reference(scene, detections, *, tag="x"):
    """A tracker registered by its ``module:attribute`` reference."""
    return TrackSet.singletons([v.view_id for v in scene.views], detections)


def test_register_a_tracker_by_reference(small_scene, monkeypatch):
    """A ``module:attribute`` reference is imported at first use; its options are checked then, with
    the errors of a tracker registered as a function, and one that does not import is a ConfigError."""
    from trackref3d.tracking import api

    sr, dets, _ = small_scene
    monkeypatch.setattr(api, "_ADDED", dict(api._ADDED))  # restored afterwards
    register_tracker("later", f"{__name__}:every_mask_alone_by_reference")
    assert "later" in trackers() and api._ADDED["later"] == f"{__name__}:every_mask_alone_by_reference"
    with pytest.raises(ConfigError, match=r"tracker=later: unknown option\(s\) tags; it takes tag"):
        track_scene(sr.scene, dets, tracker="later", tags="y")
    assert api._ADDED["later"] is every_mask_alone_by_reference  # imported once, then kept
    assert len(track_scene(sr.scene, dets, tracker="later", tag="y")) == sum(len(d) for d in dets.values())

    register_tracker("missing", "trackref3d.no_such_module:track")
    register_tracker("misnamed", f"{__name__}:no_such_tracker")
    with pytest.raises(ConfigError, match=r"^tracker=missing: cannot load trackref3d.no_such_module:track: ModuleNotFound"):
        check_tracker("missing")
    with pytest.raises(ConfigError, match=r"^tracker=misnamed: cannot load .*:no_such_tracker: AttributeError"):
        track_scene(sr.scene, dets, tracker="misnamed")
    for bad in ("no_colon", ":track", "module:", 3):
        with pytest.raises(ValueError, match="module:attribute"):
            register_tracker("bad", bad)
