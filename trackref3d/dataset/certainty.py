"""One ordering of a dataset's tracks from least to most certain, shared by ``trackref3d dataset
show``, the demo report and the job service's dashboard.

A track's agreement (the share of its masks voting for its canonical label) says nothing when the
track was seen in one or two views: a single mask always agrees with itself. Such tracks are mostly a
detector's false positives, so they come first, fewest views first, whatever their agreement; the
others follow by ascending agreement. Ties go to fewer views, then the lower track id.
"""

from __future__ import annotations

from collections.abc import Iterable

from trackref3d.dataset.records import TrackRecord

#: Tracks seen in fewer views than this are "few-view" tracks, ranked before all others.
FEW_VIEWS = 3


def few_views(track: TrackRecord) -> bool:
    """Whether ``track`` was seen in fewer than :data:`FEW_VIEWS` views (``n_views``)."""
    return track.n_views < FEW_VIEWS


def certainty_key(track: TrackRecord) -> tuple[int, float, int, int]:
    """The sort key of the module docstring: ascending means less certain first."""
    return (min(track.n_views, FEW_VIEWS), track.agreement, track.n_views, track.track_id)


def least_certain_first(tracks: Iterable[TrackRecord]) -> list[TrackRecord]:
    """``tracks`` sorted least certain first (:func:`certainty_key`)."""
    return sorted(tracks, key=certainty_key)


def certainty_ranks(tracks: Iterable[TrackRecord]) -> dict[int, int]:
    """Track id -> its position in :func:`least_certain_first` (0: the least certain)."""
    return {t.track_id: i for i, t in enumerate(least_certain_first(tracks))}
