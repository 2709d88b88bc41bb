"""Tracking: associate per-view masks into cross-view tracks (:class:`TrackSet`).

- :func:`track_scene`: the label driver's entry point (``tracker="gaussian" | "flow" | "none"``, or a
  plugin's from :func:`register_tracker`; :func:`trackers` lists them, :func:`check_tracker` checks one).
- :class:`GaussianIdTracker`: masks of any two views compared through their Gaussian supports
  (:func:`mask_supports`, :func:`camera_supports` for one view, :func:`scene_supports`).
- :class:`FlowTracker`: DEVA-style optical-flow propagation and IoU matching.
- :func:`tracking_metrics` (IDF1, ID switches, purity, fragmentation) against ground-truth object ids.
"""

from trackref3d.tracking.api import check_tracker, register_tracker, track_scene, trackers
from trackref3d.tracking.flow import FlowTracker
from trackref3d.tracking.gaussian import GaussianIdTracker
from trackref3d.tracking.metrics import fragmentation, id_switches, idf1, purity, tracking_metrics
from trackref3d.tracking.records import UNTRACKED, GaussianSupport, Track, TrackSet
from trackref3d.tracking.supports import (
    ViewSupports,
    camera_supports,
    iter_scene_supports,
    mask_supports,
    scene_supports,
    view_supports,
    visible_gaussians,
)

__all__ = [
    "UNTRACKED",
    "FlowTracker",
    "GaussianIdTracker",
    "GaussianSupport",
    "Track",
    "TrackSet",
    "ViewSupports",
    "camera_supports",
    "check_tracker",
    "fragmentation",
    "id_switches",
    "idf1",
    "mask_supports",
    "purity",
    "register_tracker",
    "iter_scene_supports",
    "scene_supports",
    "track_scene",
    "trackers",
    "tracking_metrics",
    "view_supports",
    "visible_gaussians",
]
