"""Tracking: associate per-view masks into cross-view tracks (:class:`TrackSet`).

- :func:`track_scene`: the label driver's entry point (``tracker="gaussian" | "flow" | "none"``, or a
  plugin's from :func:`register_tracker`; :func:`trackers` lists them, :func:`check_tracker` checks one).
- :class:`GaussianIdTracker`: masks of any two views compared through their Gaussian supports
  (:func:`mask_supports`, :func:`camera_supports` for one view, :func:`scene_supports`).
- :class:`FlowTracker`: DEVA-style optical-flow propagation and IoU matching.
- :func:`tracking_metrics` (IDF1, ID switches, purity, fragmentation, tracks per object) against ground-truth object ids.

Importing this package imports none of its modules: each name is imported from its module the first
time it is asked for (``from trackref3d.tracking import trackers`` loads only the registry, not torch
or OpenCV).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from trackref3d.lazy import lazy_names

if TYPE_CHECKING:
    from trackref3d.tracking.api import check_tracker, register_tracker, track_scene, trackers
    from trackref3d.tracking.flow import FlowTracker
    from trackref3d.tracking.gaussian import GaussianIdTracker
    from trackref3d.tracking.metrics import fragmentation, id_switches, idf1, purity, tracking_metrics, tracks_per_object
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

#: Where each public name lives.
_WHERE = {
    "check_tracker": "api",
    "register_tracker": "api",
    "track_scene": "api",
    "trackers": "api",
    "FlowTracker": "flow",
    "GaussianIdTracker": "gaussian",
    "fragmentation": "metrics",
    "id_switches": "metrics",
    "idf1": "metrics",
    "purity": "metrics",
    "tracking_metrics": "metrics",
    "tracks_per_object": "metrics",
    "UNTRACKED": "records",
    "GaussianSupport": "records",
    "Track": "records",
    "TrackSet": "records",
    "ViewSupports": "supports",
    "camera_supports": "supports",
    "iter_scene_supports": "supports",
    "mask_supports": "supports",
    "scene_supports": "supports",
    "view_supports": "supports",
    "visible_gaussians": "supports",
}

__getattr__, __dir__ = lazy_names(__name__, _WHERE)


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
    "tracks_per_object",
    "view_supports",
    "visible_gaussians",
]
