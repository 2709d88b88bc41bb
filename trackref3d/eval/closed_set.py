"""The 3D-OVS-style closed-set protocol: per-pixel argmax over the scene's classes.

In each view the predictor answers every class name; a pixel takes the class with the largest
probability, **unless that probability is below ``background_threshold``** (default 0.5, the
referring mask rule): then it is background and belongs to no class. ``background_threshold=0``
is the pure argmax (every pixel gets a class, for scenes whose classes cover every pixel).
Each (view, class) pair is scored by IoU against the class's ground truth in that view;
pairs whose ground truth is empty are skipped; mIoU is the mean over views x classes.

Ground truth: ``{view_id: {class: (H, W) bool}}`` (a class absent from a view is empty there).
From files (:func:`read_3dovs`), the 3D-OVS ``segmentations`` layout::

    <gt>/classes.txt            one class name per line
    <gt>/<frame>/<class>.png    the class's mask in the frame (non-zero = the class)

From SynthRef (:func:`synthref_closed_set`): the categories, from the instance maps.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence

import numpy as np

from trackref3d import storage
from trackref3d.errors import ConfigError, FormatError
from trackref3d.eval.base import MaskPredictor, Query, check_probabilities, check_views, describe_predictor, pair_counts
from trackref3d.eval.groundtruth import read_mask_image
from trackref3d.eval.lerf import frame_views
from trackref3d.eval.referring import Evaluation, Progress
from trackref3d.scene import Scene

GROUP = "class"
BACKGROUND_THRESHOLD = 0.5

ClosedSetTruth = Mapping[str, Mapping[str, np.ndarray]]


def argmax_labels(probs: np.ndarray, background_threshold: float = BACKGROUND_THRESHOLD) -> np.ndarray:
    """(H, W) int64 class index per pixel from (C, H, W) probabilities; -1 = background.

    Ties go to the lower class index (``np.argmax``).
    """
    if probs.ndim != 3 or probs.shape[0] == 0:
        raise ValueError(f"expected (classes, H, W) probabilities, got shape {probs.shape}")
    label = np.argmax(probs, axis=0)
    label[probs.max(axis=0) < background_threshold] = -1
    return label


def evaluate_closed_set(
    predictor: MaskPredictor,
    classes: Sequence[str],
    ground_truth: ClosedSetTruth,
    *,
    views: Sequence[str] | None = None,
    background_threshold: float = BACKGROUND_THRESHOLD,
    keep_masks: bool = False,
    progress: Progress | None = None,
) -> Evaluation:
    """Score the per-pixel argmax over ``classes`` against per-class ground truth.

    Args:
        predictor: answers the class names in each view's camera.
        classes: the scene's closed set, in order (ties in the argmax go to the earlier class).
        ground_truth: ``{view_id: {class: (H, W) bool}}``; the evaluated views are its keys.
        views: restrict to these views (they must have ground truth).
        background_threshold: below it the largest probability makes a pixel background.
        keep_masks: keep every pair's masks for overlays.
        progress: ``progress(done_views, total_views)``.

    Returns:
        An :class:`~trackref3d.eval.referring.Evaluation` of protocol ``3d-ovs``: one query per
        class (group ``class``), one pair per (view, class).
    """
    classes = list(classes)
    if not classes or len(set(classes)) != len(classes):
        raise ConfigError("classes", f"need distinct class names, got {classes}")
    if not 0.0 <= background_threshold <= 1.0:
        raise ConfigError("background_threshold", f"must be in [0, 1], got {background_threshold}")
    scene = predictor.scene
    check_views(scene, list(ground_truth), "closed-set ground truth")
    if views is not None:
        check_views(scene, views, "--views / views")
        missing = [v for v in views if v not in ground_truth]
        if missing:
            raise ConfigError("--views / views", f"no closed-set ground truth for view(s) {missing[:5]}")
    wanted = set(views) if views is not None else set(ground_truth)
    order = [v.view_id for v in scene.views if v.view_id in wanted]
    for v in order:
        extra = [c for c in ground_truth[v] if c not in classes]
        if extra:
            raise ConfigError(f"closed-set ground truth of view {v}", f"class(es) {extra[:5]} are not in the class list")
    masks: dict[str, dict[str, np.ndarray]] = {c: {} for c in classes}
    for v in order:
        cam = scene.view(v).camera
        empty = np.zeros((cam.height, cam.width), bool)
        for c in classes:
            masks[c][v] = np.asarray(ground_truth[v].get(c, empty), dtype=bool)
    queries = [Query(c, GROUP, masks=masks[c], target=c, category=c, id=f"class:{c}") for c in classes]
    ev = Evaluation("3d-ovs", queries, order, [], background_threshold, masks={} if keep_masks else None)
    t0, predict_s = time.perf_counter(), 0.0
    for done, v in enumerate(order):
        cam = scene.view(v).camera
        t1 = time.perf_counter()
        probs = check_probabilities(predictor.predict(cam, classes), cam, len(classes), type(predictor).__name__)
        predict_s += time.perf_counter() - t1
        label = argmax_labels(probs, background_threshold)
        for i, c in enumerate(classes):
            pred, gt = label == i, masks[c][v]
            ev.pairs.append(pair_counts(v, i, pred, gt))
            ev.keep(v, i, pred, gt)
        if progress is not None:
            progress(done + 1, len(order))
    ev.meta = {
        "predictor": describe_predictor(predictor),
        "scene": {"id": scene.scene_id, "uri": scene.uri},
        "classes": classes,
        "background_threshold": background_threshold,
        "seconds": {"total": time.perf_counter() - t0, "predict": predict_s},
    }
    return ev


def synthref_closed_set(synth, views: Sequence[str] | None = None) -> tuple[list[str], dict[str, dict[str, np.ndarray]]]:
    """SynthRef's closed set: its categories, and each category's pixels (all instances) per view (default: test views)."""
    views = list(synth.split["test"] if views is None else views)
    check_views(synth.scene, views, "--views / views")
    classes = list(dict.fromkeys(o.category for o in synth.objects))
    gt = {}
    for v in views:
        inst = synth.instance_map(v)
        gt[v] = {c: np.isin(inst, [o.id for o in synth.objects if o.category == c]) for c in classes}
    return classes, gt


def read_3dovs(uri: str, scene: Scene) -> tuple[list[str], dict[str, dict[str, np.ndarray]]]:
    """A 3D-OVS ``segmentations`` folder: ``classes.txt`` and ``<frame>/<class>.png`` per frame.

    Frames are matched to views by view id (or image file name). FormatError names the file
    for a missing class list, an unknown class, an unmatched frame or a mask of the wrong size.
    """
    uri = storage.normalize(uri)
    classes_uri = storage.join(uri, "classes.txt")
    if not storage.exists(classes_uri):
        raise FormatError(uri, "not a 3D-OVS segmentations folder: classes.txt is missing")
    classes = [line.strip() for line in storage.read_text(classes_uri).splitlines() if line.strip()]
    if not classes or len(set(classes)) != len(classes):
        raise FormatError(classes_uri, "must list distinct class names, one per line")
    views = frame_views(scene)
    gt: dict[str, dict[str, np.ndarray]] = {}
    for frame in storage.list_dir(uri):
        folder = storage.join(uri, frame)
        if not storage.is_dir(folder):
            continue
        view_id = views.get(frame)
        if view_id is None:
            raise FormatError(folder, f"frame {frame!r} matches no view of scene {scene.scene_id!r}")
        cam = scene.view(view_id).camera
        gt[view_id] = {}
        for name in storage.list_dir(folder):
            stem, dot, ext = name.rpartition(".")
            if not dot or ext.lower() not in ("png", "jpg", "jpeg"):
                continue
            if stem not in classes:
                raise FormatError(storage.join(folder, name), f"class {stem!r} is not in {classes_uri}")
            gt[view_id][stem] = read_mask_image(storage.join(folder, name), cam.height, cam.width)
    if not gt:
        raise FormatError(uri, "holds no frame folders (<frame>/<class>.png)")
    return classes, gt
