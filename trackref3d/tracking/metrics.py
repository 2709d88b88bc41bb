"""Tracking quality against ground truth.

Ground truth is given per view as the object id of each detection: int ``(n_detections,)``,
``0`` for a false positive (a benchmark with known objects, such as SynthRef, provides it). The
unit is the detection: misses of the detector are not the tracker's, so only detections enter.
Definitions:

- **IDF1** (Ristani et al. 2016, the ID measure): predicted tracks and ground-truth objects are
  matched one to one (Hungarian, :func:`scipy.optimize.linear_sum_assignment`) to maximise the
  identity true positives IDTP, the number of detections whose track is matched to their
  object. IDFP = tracked detections - IDTP (so a tracked false positive is always an IDFP, as is
  an object's detection in a track matched to another object or to none); IDFN = detections of
  objects - IDTP (an untracked object detection is an IDFN). ``IDF1 = 2 IDTP / (2 IDTP + IDFP + IDFN)``.
- **ID switches**: per object, its tracked detections in capture order (then det id); a switch
  is a detection whose track differs from the previous one's. Summed over objects.
- **Purity**: per track, the share of its object detections (false positives left out) that
  belong to its majority object; the mean over tracks weighted by their object detections.
- **Fragmentation**: per object with at least one tracked detection, the number of distinct
  tracks holding its detections; the mean over those objects (1 is perfect).
- **Tracks per object**: the same count over the tracks holding at least ``min_detections`` (3)
  of the object's detections (a stray detection in another object's track is left out, so it
  counts lasting fragments); the mean over the objects with at least one such track.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
from scipy.optimize import linear_sum_assignment

from trackref3d.tracking.records import UNTRACKED, TrackSet


def _pairs(tracks: TrackSet, gt: Mapping[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """(track id, gt id) per detection, in capture order then det id."""
    tr, ob = [], []
    for vid in tracks.view_ids:
        a = tracks.assignment.get(vid, np.zeros(0, np.int64))
        g = np.asarray(gt.get(vid, np.zeros(0, np.int64)), dtype=np.int64).reshape(-1)
        if g.shape != a.shape:
            raise ValueError(f"view {vid!r}: {a.shape[0]} assigned detections but {g.shape[0]} ground-truth ids")
        if g.size and g.min() < 0:
            raise ValueError(f"view {vid!r}: ground-truth ids must be >= 0 (0 = false positive)")
        tr.append(a)
        ob.append(g)
    unknown = [v for v in gt if v not in set(tracks.view_ids)]
    if unknown:
        raise ValueError(f"ground truth for views the TrackSet lacks: {sorted(unknown)[:5]}")
    cat = lambda xs: np.concatenate(xs) if xs else np.zeros(0, np.int64)  # noqa: E731
    return cat(tr).astype(np.int64), cat(ob).astype(np.int64)


def idf1(tracks: TrackSet, gt: Mapping[str, np.ndarray]) -> dict:
    """``{"idf1", "idtp", "idfp", "idfn", "idp", "idr"}`` (module docstring); IDF1 is NaN with
    neither tracked detections nor object detections."""
    tr, ob = _pairs(tracks, gt)
    tracked = tr != UNTRACKED
    t_ids = np.unique(tr[tracked])
    o_ids = np.unique(ob[ob > 0])
    idtp = 0
    if len(t_ids) and len(o_ids):
        sel = tracked & (ob > 0)
        counts = np.zeros((len(t_ids), len(o_ids)), np.int64)
        np.add.at(counts, (np.searchsorted(t_ids, tr[sel]), np.searchsorted(o_ids, ob[sel])), 1)
        r, c = linear_sum_assignment(-counts)
        idtp = int(counts[r, c].sum())
    n_tracked, n_objects = int(tracked.sum()), int((ob > 0).sum())
    idfp, idfn = n_tracked - idtp, n_objects - idtp
    den = 2 * idtp + idfp + idfn
    return {
        "idf1": 2 * idtp / den if den else float("nan"),
        "idtp": idtp,
        "idfp": idfp,
        "idfn": idfn,
        "idp": idtp / n_tracked if n_tracked else float("nan"),
        "idr": idtp / n_objects if n_objects else float("nan"),
    }


def id_switches(tracks: TrackSet, gt: Mapping[str, np.ndarray]) -> int:
    """Summed over objects: how often the track of an object's next tracked detection (capture
    order) differs from the previous one's."""
    tr, ob = _pairs(tracks, gt)
    switches = 0
    for o in np.unique(ob[ob > 0]):
        seq = tr[(ob == o) & (tr != UNTRACKED)]
        switches += int((seq[1:] != seq[:-1]).sum())
    return switches


def purity(tracks: TrackSet, gt: Mapping[str, np.ndarray]) -> float:
    """Detection-weighted mean over tracks of the majority object's share of the track's object
    detections (false positives left out); NaN when no track holds an object detection."""
    tr, ob = _pairs(tracks, gt)
    sel = (tr != UNTRACKED) & (ob > 0)
    if not sel.any():
        return float("nan")
    majority = 0
    for t in np.unique(tr[sel]):
        majority += int(np.bincount(ob[sel][tr[sel] == t]).max())
    return majority / int(sel.sum())


def fragmentation(tracks: TrackSet, gt: Mapping[str, np.ndarray]) -> float:
    """Mean over objects with a tracked detection of the number of distinct tracks holding them; NaN if none."""
    tr, ob = _pairs(tracks, gt)
    sel = (tr != UNTRACKED) & (ob > 0)
    objs = np.unique(ob[sel])
    if not len(objs):
        return float("nan")
    return float(np.mean([len(np.unique(tr[sel][ob[sel] == o])) for o in objs]))


def tracks_per_object(tracks: TrackSet, gt: Mapping[str, np.ndarray], *, min_detections: int = 3) -> float:
    """Mean over objects of the number of tracks holding at least ``min_detections`` of their
    detections, over the objects with one such track; NaN if none."""
    tr, ob = _pairs(tracks, gt)
    sel = (tr != UNTRACKED) & (ob > 0)
    per_object: dict[int, int] = {}
    for o in np.unique(ob[sel]):
        _, counts = np.unique(tr[sel][ob[sel] == o], return_counts=True)
        if (counts >= min_detections).any():
            per_object[int(o)] = int((counts >= min_detections).sum())
    return float(np.mean(list(per_object.values()))) if per_object else float("nan")


def tracking_metrics(tracks: TrackSet, gt: Mapping[str, np.ndarray]) -> dict:
    """Every metric of the module docstring in one dict: the :func:`idf1` keys plus ``id_switches``,
    ``purity``, ``fragmentation``, ``tracks_per_object``, ``tracks`` and ``untracked`` (object
    detections left untracked)."""
    tr, ob = _pairs(tracks, gt)
    out = idf1(tracks, gt)
    out.update(
        id_switches=id_switches(tracks, gt),
        purity=purity(tracks, gt),
        fragmentation=fragmentation(tracks, gt),
        tracks_per_object=tracks_per_object(tracks, gt),
        tracks=len(tracks),
        untracked=int(((tr == UNTRACKED) & (ob > 0)).sum()),
    )
    return out
