"""How noisy a set of detections is, measured against a SynthRef scene's ground truth.

:func:`noise_statistics` is what the tests and ``benchmarks/synth_noise_bench.py`` check the
simulated detector's calibration with; it takes any detections with masks (a real detector's
too). Definitions:

- a detection's **object** is the ground-truth object covering most of its mask's pixels in the
  view's instance map (ties: the smaller id), provided it covers at least half the mask or the
  mask covers at least half of it (a dilated mask of a tiny object is mostly background); a
  detection without such an object is a **false positive**;
- **label accuracy**: the share of detections of objects whose label is the object's category
  name, exact string;
- **distinct labels**: per object detected at least once, the number of distinct label strings
  over all its detections; the mean over those objects;
- **recall**: over the (view, object) pairs whose visible fraction exceeds ``visible_threshold``,
  the share with a detection whose object it is (an object merged into a larger neighbour's
  detection counts as missed);
- **merges**: detections of objects whose mask also covers at least half the visible pixels of
  another object;
- **mask IoU**: IoU of a detection's mask with its object's visible mask, averaged;
- **wrong-label repeat**: over objects detected in two consecutive views (capture order) with a
  wrong label in the first, the share with the same label in the second; to compare with the
  **wrong-label rate** (one minus accuracy): under independent draws the repeat would be far lower.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence

import numpy as np

from trackref3d.perception.records import ViewDetections
from trackref3d.synth.groundtruth import SynthRef

#: Visible-fraction bins of ``recall_by_visibility`` (lower edges; the last bin ends at 1).
VISIBILITY_BINS = (0.0, 0.25, 0.5, 0.75)


def assign_objects(synthref: SynthRef, det: ViewDetections) -> tuple[np.ndarray, np.ndarray]:
    """For each detection of ``det``: ``(object ids, counts)``, int64 ``(N,)`` and ``(N, K+1)``.

    ``counts[i, k]`` is the number of pixels of detection ``i``'s mask whose instance id is ``k``
    (0 = background); the object is the ``k >= 1`` with the most pixels when those are at least
    half the mask or half the object's visible pixels, else 0 (a false positive). ValueError
    without masks.
    """
    inst = synthref.instance_map(det.view_id)
    if det.image_size != inst.shape:
        raise ValueError(f"view {det.view_id}: detections are {det.width}x{det.height}, the scene's view is {inst.shape[::-1]}")
    k = len(synthref.objects)
    masks = det.mask_array()
    counts = np.zeros((len(det), k + 1), dtype=np.int64)
    for i, m in enumerate(masks):
        counts[i] = np.bincount(inst[m].astype(np.int64), minlength=k + 1)[: k + 1]
    visible = np.bincount(inst.ravel().astype(np.int64), minlength=k + 1)[: k + 1]
    obj = np.zeros(len(det), np.int64)
    if len(det) and k:
        best = counts[:, 1:].argmax(axis=1) + 1
        got = counts[np.arange(len(det)), best]
        ok = (got > 0) & ((2 * got >= counts.sum(axis=1)) | (2 * got >= visible[best]))
        obj[ok] = best[ok]
    return obj, counts


def noise_statistics(
    synthref: SynthRef,
    detections: Iterable[ViewDetections] | Mapping[str, ViewDetections],
    *,
    visible_threshold: float = 0.5,
) -> dict:
    """Statistics of ``detections`` (with masks) of the views of ``synthref`` (see the module docstring).

    Returns a dict: ``views``, ``detections`` (counts); ``label_accuracy``, ``mean_distinct_labels``,
    ``recall`` (at visible fraction > ``visible_threshold``), ``false_positives_per_view``,
    ``merge_rate`` (share of object detections), ``mean_mask_iou``, ``wrong_label_rate``,
    ``wrong_label_repeat`` (floats, NaN when undefined); ``recall_by_visibility``
    (``{"lo-hi": recall}`` over :data:`VISIBILITY_BINS`, visible objects only).
    """
    dets: Sequence[ViewDetections] = list(detections.values() if isinstance(detections, Mapping) else detections)
    order = {vid: t for t, vid in enumerate(synthref.view_ids)}
    unknown = [d.view_id for d in dets if d.view_id not in order]
    if unknown:
        raise ValueError(f"{synthref.uri}: detections of views the scene lacks: {unknown[:5]}")
    categories = {o.id: o.category for o in synthref.objects}
    n_det = n_obj_det = n_correct = n_fp = n_merge = 0
    ious: list[float] = []
    labels_of: dict[int, list[str]] = {}
    found: dict[str, set[int]] = {}
    label_at: dict[tuple[int, int], str] = {}  # (object, view index) -> label
    for det in sorted(dets, key=lambda d: order[d.view_id]):
        obj, counts = assign_objects(synthref, det)
        inst = synthref.instance_map(det.view_id)
        visible = np.bincount(inst.ravel().astype(np.int64), minlength=counts.shape[1])[: counts.shape[1]]
        found.setdefault(det.view_id, set())
        masks_area = counts.sum(axis=1)
        for i, oid in enumerate(obj.tolist()):
            n_det += 1
            if oid == 0:
                n_fp += 1
                continue
            n_obj_det += 1
            label = det.labels[i]
            n_correct += label == categories[oid]
            labels_of.setdefault(oid, []).append(label)
            found[det.view_id].add(oid)
            label_at.setdefault((oid, order[det.view_id]), label)
            others = [k for k in range(1, counts.shape[1]) if k != oid and visible[k] and 2 * counts[i, k] >= visible[k]]
            n_merge += bool(others)
            union = masks_area[i] + visible[oid] - counts[i, oid]
            ious.append(float(counts[i, oid] / union) if union else 0.0)
    n_views = len(dets)
    hits = total = 0
    bins = {b: [0, 0] for b in VISIBILITY_BINS}
    for det in dets:
        for oid, vis in synthref.visibility[det.view_id].items():
            if vis.visible_pixels <= 0:
                continue
            got = oid in found.get(det.view_id, set())
            if vis.visible_fraction > visible_threshold:
                total += 1
                hits += got
            b = max(lo for lo in VISIBILITY_BINS if vis.visible_fraction >= lo)
            bins[b][0] += got
            bins[b][1] += 1
    wrong = repeat = 0
    for (oid, t), label in label_at.items():
        nxt = label_at.get((oid, t + 1))
        if nxt is not None and label != categories[oid]:
            wrong += 1
            repeat += nxt == label
    edges = (*VISIBILITY_BINS, 1.0)
    nan = float("nan")
    accuracy = n_correct / n_obj_det if n_obj_det else nan
    return {
        "views": n_views,
        "detections": n_det,
        "label_accuracy": accuracy,
        "mean_distinct_labels": float(np.mean([len(set(v)) for v in labels_of.values()])) if labels_of else nan,
        "recall": hits / total if total else nan,
        "false_positives_per_view": n_fp / n_views if n_views else nan,
        "merge_rate": n_merge / n_obj_det if n_obj_det else nan,
        "mean_mask_iou": float(np.mean(ious)) if ious else nan,
        "wrong_label_rate": 1.0 - accuracy if n_obj_det else nan,
        "wrong_label_repeat": repeat / wrong if wrong else nan,
        "recall_by_visibility": {f"{lo:g}-{hi:g}": (h / n if n else nan) for (lo, (h, n)), hi in zip(bins.items(), edges[1:])},
    }


#: Our calibration targets for ``paper-like`` (means over >= 5 seeds of 6-object,
#: 48-view, 160x120 scenes): statistic -> (lowest, highest) accepted value.
PAPER_LIKE_TARGETS: dict[str, tuple[float, float]] = {
    "label_accuracy": (0.50, 0.75),
    "mean_distinct_labels": (3.0, float("inf")),
    "recall": (0.85, 1.0),
}


def target_misses(stats: Mapping[str, float], targets: Mapping[str, tuple[float, float]] = PAPER_LIKE_TARGETS) -> list[str]:
    """One line per statistic of ``stats`` outside its ``(lowest, highest)`` band (NaN is outside); empty when all hold."""
    out = []
    for key, (lo, hi) in targets.items():
        value = float(stats[key])
        if not lo <= value <= hi:  # also catches NaN
            out.append(f"{key} = {value:.3f} is outside [{lo:g}, {hi:g}]")
    return out
