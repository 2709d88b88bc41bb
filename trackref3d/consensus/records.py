"""What the Trajectory-aware Semantic Consensus produces: per track a canonical label,
its evidence (label histograms, agreement), aliases, a keyframe and descriptions; per mask its
raw, clustered and canonical label.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from trackref3d.language.lexicon import Sense


@dataclass(frozen=True)
class TrackConsensus:
    """The consensus of one track.

    Attributes:
        track_id: the track (as in the TrackSet).
        canonical_label: the identity voted for (a cluster name), which replaces every mask's label;
            ``""`` when every mask of the track had an empty label.
        agreement: share of the track's masks whose cluster name is ``canonical_label``, in (0, 1]
            (0 when ``canonical_label`` is ``""``).
        label_histogram: raw label -> number of the track's masks carrying it.
        cluster_histogram: cluster name -> number of the track's masks whose label maps to it.
        aliases: other labels the track collected that may serve as extra positive texts
            (enough support, similar to the canonical label, not another track's canonical label).
        keyframe_view: the view chosen for describing the track (visibility-aware, METHOD.md).
        descriptions: referring texts, short to long (the canonical label is not repeated here).
        n_views: number of views the track has a mask in.
        score: summed detection score of the masks voting for the canonical label.
        sense: the lexicon's sense of the canonical label and its words (None without a lexicon or a
            physical sense; :mod:`trackref3d.language.lexicon`).
    """

    track_id: int
    canonical_label: str
    agreement: float
    label_histogram: dict[str, int]
    cluster_histogram: dict[str, int]
    aliases: tuple[str, ...]
    keyframe_view: str
    descriptions: tuple[str, ...]
    n_views: int
    score: float = 0.0
    sense: Sense | None = None


@dataclass(frozen=True)
class MaskLabel:
    """One mask's labels at each step of the consensus."""

    view_id: str
    det_id: int
    track_id: int
    raw_label: str
    cluster_label: str
    canonical_label: str


@dataclass
class Consensus:
    """The consensus of one scene.

    Attributes:
        tracks: by track id.
        clusters: raw label -> cluster name (phi in METHOD.md) for every raw label seen.
        masks: one :class:`MaskLabel` per tracked mask, in capture order then det_id.
        config: the parameters and ablation switches used (tau_sem, sigma, keyframe strategy, ...).
    """

    tracks: dict[int, TrackConsensus]
    clusters: dict[str, str]
    masks: list[MaskLabel]
    config: dict = field(default_factory=dict)
