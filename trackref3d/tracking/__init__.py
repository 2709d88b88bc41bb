"""Tracking: associate per-view masks into cross-view tracks (:class:`TrackSet`).

- :func:`track_scene`: the label driver's entry point (``tracker="gaussian" | "flow" | "none" | "oracle"``).
- :class:`GaussianIdTracker`: masks of any two views compared through their Gaussian supports
  (:func:`mask_supports`, :func:`scene_supports`).
- :class:`FlowTracker`: DEVA-style optical-flow propagation and IoU matching.
- :func:`tracking_metrics` (IDF1, ID switches, purity, fragmentation) and :func:`oracle_tracks`.
"""

from trackref3d.tracking.api import TRACKERS, track_scene
from trackref3d.tracking.flow import FlowTracker
from trackref3d.tracking.gaussian import GaussianIdTracker
from trackref3d.tracking.metrics import (
    fragmentation,
    id_switches,
    idf1,
    oracle_tracks,
    purity,
    synthref_ground_truth,
    tracking_metrics,
)
from trackref3d.tracking.records import UNTRACKED, GaussianSupport, Track, TrackSet
from trackref3d.tracking.supports import ViewSupports, mask_supports, scene_supports, view_supports, visible_gaussians

__all__ = [
    "TRACKERS",
    "UNTRACKED",
    "FlowTracker",
    "GaussianIdTracker",
    "GaussianSupport",
    "Track",
    "TrackSet",
    "ViewSupports",
    "fragmentation",
    "id_switches",
    "idf1",
    "mask_supports",
    "oracle_tracks",
    "purity",
    "scene_supports",
    "synthref_ground_truth",
    "track_scene",
    "tracking_metrics",
    "view_supports",
    "visible_gaussians",
]
