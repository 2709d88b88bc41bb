"""Tracks: which detection of which view belongs to which object across the capture.

A :class:`TrackSet` is what every tracker returns and what consensus consumes. Detections are
addressed as ``(view_id, det_id)``: ``det_id`` is the index of the detection in that view's
:class:`~trackref3d.perception.records.ViewDetections`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from dataclasses import field as dataclass_field

import numpy as np

from trackref3d.perception.records import ViewDetections

UNTRACKED = -1  # a detection no track holds (dropped by the tracker, e.g. an empty mask)


@dataclass(frozen=True, eq=False)
class GaussianSupport:
    """The Gaussians a track (or a mask) renders through.

    Attributes:
        ids: int64 ``(S,)`` Gaussian ids, sorted ascending, unique.
        weights: float32 ``(S,)`` non-negative weights (for a mask: ``sum_p w_pg`` over its pixels,
            normalised by the Gaussian's total weight in that view, so in [0, 1]; for a track:
            the mean over its masks, counting only the views in which the Gaussian is visible).
    """

    ids: np.ndarray
    weights: np.ndarray

    def __post_init__(self) -> None:
        ids = np.asarray(self.ids, dtype=np.int64).reshape(-1)
        weights = np.asarray(self.weights, dtype=np.float32).reshape(-1)
        if ids.shape != weights.shape:
            raise ValueError(f"GaussianSupport: {ids.size} ids but {weights.size} weights")
        if ids.size and ((np.diff(ids) <= 0).any() or ids[0] < 0):
            raise ValueError("GaussianSupport: ids must be non-negative, sorted and unique")
        if weights.size and (not np.isfinite(weights).all() or weights.min() < 0):
            raise ValueError("GaussianSupport: weights must be finite and >= 0")
        object.__setattr__(self, "ids", ids)
        object.__setattr__(self, "weights", weights)

    def __len__(self) -> int:
        return int(self.ids.size)


def weighted_percentile(values: np.ndarray, weights: np.ndarray, q: float) -> float:
    """The ``q``-quantile (0..1) of ``values`` under non-negative ``weights`` (inverted CDF)."""
    order = np.argsort(values, kind="stable")
    cdf = np.cumsum(weights[order])
    return float(values[order][min(int(np.searchsorted(cdf, q * cdf[-1])), len(values) - 1)])


def support_geometry(means: np.ndarray, support: GaussianSupport) -> tuple[tuple, tuple] | tuple[None, None]:
    """``(centroid, extent)`` of a support over Gaussian ``means`` (N, 3): the weighted mean and the
    weighted 5th-95th percentile span per axis; ``(None, None)`` for an empty support."""
    if len(support) == 0 or float(support.weights.sum()) <= 0:
        return None, None
    pts = np.asarray(means, dtype=np.float64)[support.ids]
    w = support.weights.astype(np.float64)
    centroid = tuple(float(v) for v in (pts * w[:, None]).sum(0) / w.sum())
    extent = tuple(weighted_percentile(pts[:, a], w, 0.95) - weighted_percentile(pts[:, a], w, 0.05) for a in range(3))
    return centroid, extent


@dataclass(eq=False)
class Track:
    """One object followed across views.

    Attributes:
        track_id: the track's id (unique in its TrackSet).
        members: ``(view_id, det_id)`` pairs in capture order, at most one per view.
        support: the Gaussians the track renders through, when the tracker knows them (None for
            trackers without geometry).
        centroid: (3,) weighted centre of the support's Gaussians, world units; None without support.
        extent: (3,) size along x, y, z of the support's Gaussians (robust: 5th to 95th weighted
            percentile), world units; None without support.
    """

    track_id: int
    members: tuple[tuple[str, int], ...]
    support: GaussianSupport | None = None
    centroid: tuple[float, float, float] | None = None
    extent: tuple[float, float, float] | None = None

    @property
    def view_ids(self) -> tuple[str, ...]:
        return tuple(v for v, _ in self.members)

    def __len__(self) -> int:
        return len(self.members)


@dataclass(eq=False)
class TrackSet:
    """Tracks of one scene.

    Attributes:
        view_ids: every view of the scene, in capture order.
        assignment: per view id, int64 ``(n_detections,)``: the track id of each detection, or
            :data:`UNTRACKED`.
        tracks: by track id.
        tracker: which tracker made it (``"gaussian"``, ``"flow"``, ``"none"`` for the no-tracking
            ablation, ``"oracle"`` for ground truth).
        stats: what the tracker reports (merges, closed tracks, timings, ...).
    """

    view_ids: tuple[str, ...]
    assignment: dict[str, np.ndarray]
    tracks: dict[int, Track]
    tracker: str
    stats: dict = dataclass_field(default_factory=dict)

    def track_of(self, view_id: str, det_id: int) -> int:
        return int(self.assignment[view_id][det_id])

    def __len__(self) -> int:
        return len(self.tracks)

    def check(self, detections: Mapping[str, ViewDetections] | Sequence[ViewDetections]) -> None:
        """ValueError unless the assignment and the tracks agree with each other and with ``detections``:
        every view listed, one entry per detection, members in capture order, one per view."""
        dets = detections if isinstance(detections, Mapping) else {d.view_id: d for d in detections}
        order = {v: i for i, v in enumerate(self.view_ids)}
        for vid, det in dets.items():
            a = self.assignment.get(vid)
            if a is None or a.shape != (len(det),):
                raise ValueError(f"view {vid!r}: assignment has shape {None if a is None else a.shape}, expected ({len(det)},)")
        for tid, t in self.tracks.items():
            if t.track_id != tid:
                raise ValueError(f"track {tid} says its id is {t.track_id}")
            idx = [order[v] for v, _ in t.members]
            if idx != sorted(set(idx)):
                raise ValueError(f"track {tid}: members are not in capture order with at most one per view")
            for v, d in t.members:
                if self.track_of(v, d) != tid:
                    raise ValueError(f"track {tid}: detection {d} of view {v!r} is assigned to {self.track_of(v, d)}")
        held = {(v, int(d)) for t in self.tracks.values() for v, d in t.members}
        for vid, a in self.assignment.items():
            for det_id in np.flatnonzero(a != UNTRACKED):
                if (vid, int(det_id)) not in held:
                    raise ValueError(
                        f"detection {det_id} of view {vid!r} is assigned to track {a[det_id]}, which does not hold it"
                    )

    @classmethod
    def from_assignment(
        cls,
        view_ids: Sequence[str],
        assignment: Mapping[str, np.ndarray],
        tracker: str,
        fields: Mapping[int, dict] | None = None,
    ) -> TrackSet:
        """Build the tracks from an assignment (track ids as given; members in capture order).
        ``fields`` maps a track id to extra :class:`Track` fields (``support``, ``centroid``, ``extent``)."""
        members: dict[int, list[tuple[str, int]]] = {}
        for vid in view_ids:
            a = np.asarray(assignment.get(vid, np.zeros(0, np.int64)), dtype=np.int64)
            for d in np.flatnonzero(a != UNTRACKED):
                members.setdefault(int(a[d]), []).append((vid, int(d)))
        extra = fields or {}
        tracks = {tid: Track(tid, tuple(m), **extra.get(tid, {})) for tid, m in sorted(members.items())}
        return cls(tuple(view_ids), {v: np.asarray(assignment.get(v, np.zeros(0)), np.int64) for v in view_ids}, tracks, tracker)

    @classmethod
    def singletons(cls, view_ids: Sequence[str], detections: Mapping[str, ViewDetections]) -> TrackSet:
        """The no-tracking ablation: every detection is its own track (ids in capture order)."""
        assignment, next_id = {}, 0
        for vid in view_ids:
            n = len(detections[vid]) if vid in detections else 0
            assignment[vid] = np.arange(next_id, next_id + n, dtype=np.int64)
            next_id += n
        return cls.from_assignment(view_ids, assignment, "none")
