"""Tracking: associate per-view masks into cross-view tracks (:class:`TrackSet`)."""

from trackref3d.tracking.records import UNTRACKED, GaussianSupport, Track, TrackSet

__all__ = ["UNTRACKED", "GaussianSupport", "Track", "TrackSet"]
