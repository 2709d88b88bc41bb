"""Ground-truth tracks on SynthRef scenes: the ``oracle`` tracker, the upper bound of the trackers.

Ground truth is given per view as the object id of each detection: int ``(n_detections,)``, ``0``
for a false positive (:func:`synthref_ground_truth` reads it from a SynthRef scene with
:func:`trackref3d.synth.stats.assign_objects`); :func:`trackref3d.tracking.tracking_metrics`
scores any TrackSet against the same ids.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from trackref3d.errors import ConfigError
from trackref3d.perception.records import ViewDetections
from trackref3d.synth.groundtruth import SynthRef, is_synthref, load_synthref
from trackref3d.synth.stats import assign_objects
from trackref3d.tracking.records import UNTRACKED, TrackSet


def synthref_ground_truth(synthref: SynthRef, detections: Mapping[str, ViewDetections]) -> dict[str, np.ndarray]:
    """Per view, the SynthRef object id of each detection (0 = false positive), by
    :func:`~trackref3d.synth.stats.assign_objects` (detections need masks)."""
    return {vid: assign_objects(synthref, det)[0] for vid, det in detections.items()}


def oracle_tracks(
    view_ids: Sequence[str],
    detections: Mapping[str, ViewDetections],
    gt: Mapping[str, np.ndarray],
    *,
    false_positives: str = "singletons",
) -> TrackSet:
    """The ideal TrackSet (``tracker="oracle"``): one track per ground-truth object.

    An object detected twice in one view keeps the highest-scoring detection (ties: the lower
    det id) in its track; the others, like false positives, become singleton tracks
    (``false_positives="singletons"``) or stay :data:`UNTRACKED` (``"untracked"``). Track ids:
    objects first in order of first appearance, then the singletons in capture order.
    """
    if false_positives not in ("singletons", "untracked"):
        raise ValueError(f"false_positives must be 'singletons' or 'untracked', got {false_positives!r}")
    order: dict[int, int] = {}
    assignment: dict[str, np.ndarray] = {}
    extra: list[tuple[str, int]] = []
    for vid in view_ids:
        det = detections.get(vid)
        n = len(det) if det is not None else 0
        g = np.asarray(gt.get(vid, np.zeros(0, np.int64)), dtype=np.int64).reshape(-1)
        if g.shape != (n,):
            raise ValueError(f"view {vid!r}: {n} detections but {g.shape[0]} ground-truth ids")
        a = np.full(n, UNTRACKED, np.int64)
        scores = det.scores if det is not None else np.zeros(0, np.float32)
        for o in np.unique(g[g > 0]):
            idx = np.flatnonzero(g == o)
            best = int(idx[np.lexsort((idx, -scores[idx]))][0])
            a[best] = order.setdefault(int(o), len(order))
        extra.extend((vid, int(d)) for d in np.flatnonzero(a == UNTRACKED))
        assignment[vid] = a
    if false_positives == "singletons":
        for i, (vid, d) in enumerate(extra):
            assignment[vid][d] = len(order) + i
    out = TrackSet.from_assignment(view_ids, assignment, "oracle")
    out.stats["objects"] = {tid: oid for oid, tid in order.items()}
    return out


def track_oracle(
    scene,
    detections: Mapping[str, ViewDetections],
    *,
    ground_truth: Mapping[str, np.ndarray] | None = None,
    false_positives: str = "singletons",
) -> TrackSet:
    """The ``oracle`` tracker of :func:`trackref3d.tracking.track_scene`: :func:`oracle_tracks` on
    ``ground_truth`` (per view object ids; default: read from ``scene``, then a SynthRef scene)."""
    gt = ground_truth
    if gt is None:
        if not is_synthref(scene.uri):
            raise ConfigError("tracker=oracle", f"scene {scene.scene_id!r} ({scene.uri}) is not SynthRef: pass ground_truth=")
        gt = synthref_ground_truth(load_synthref(scene.uri, load_gaussians=False), detections)
    return oracle_tracks([v.view_id for v in scene.views], detections, gt, false_positives=false_positives)
