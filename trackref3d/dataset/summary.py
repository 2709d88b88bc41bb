"""What ``trackref3d dataset show`` prints: a plain-dict summary of a published scene."""

from __future__ import annotations

from trackref3d.dataset.certainty import FEW_VIEWS, few_views, least_certain_first
from trackref3d.dataset.records import ConsensusDataset


def summarize(ds: ConsensusDataset, manifest: dict, uri: str) -> dict:
    """The scene's identity, counts, backends, consensus settings and timings, and its tracks
    sorted least certain first (:func:`~trackref3d.dataset.certainty.least_certain_first`: tracks seen
    in fewer than ``few_views_below`` views first, then ascending agreement), each with its view count,
    whether it is such a few-view track, and its lexicon sense (None when labelled without a lexicon or
    the label has no physical sense)."""
    tracks = least_certain_first(ds.tracks)
    return {
        "uri": uri,
        "dataset": ds.name,
        "scene": {"id": ds.scene_id, "content_hash": ds.scene_hash, "uri": ds.scene_uri},
        "schema_version": manifest.get("schema_version"),
        "trackref3d_version": manifest.get("trackref3d_version"),
        "content_hash": manifest.get("content_hash"),
        "counts": ds.counts(),
        "backends": ds.backends,
        "consensus": ds.consensus,
        "tracker": ds.tracking.get("tracker"),
        "timings": ds.timings,
        "mean_agreement": sum(t.agreement for t in ds.tracks) / len(ds.tracks) if ds.tracks else None,
        "few_views_below": FEW_VIEWS,
        "few_view_tracks": sum(few_views(t) for t in ds.tracks),
        "tracks": [
            {
                "track_id": t.track_id,
                "canonical_label": t.canonical_label,
                "agreement": t.agreement,
                "n_views": t.n_views,
                "few_views": few_views(t),
                "keyframe_view": t.keyframe_view,
                "aliases": list(t.aliases),
                "sense": t.sense.to_dict() if t.sense is not None else None,
                "descriptions": list(t.descriptions),
                "label_histogram": dict(sorted(t.label_histogram.items(), key=lambda kv: (-kv[1], kv[0]))),
            }
            for t in tracks
        ],
    }
