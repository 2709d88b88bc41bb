"""Trajectory-aware Semantic Consensus: synonym clustering, trajectory voting, keyframes, aliases, descriptions.

:func:`run_consensus` turns a scene's :class:`~trackref3d.tracking.records.TrackSet` and detections into a
:class:`Consensus`; each step is also a pure function of its own module (METHOD.md, Stage 2).
"""

from trackref3d.consensus.aliases import select_aliases
from trackref3d.consensus.clustering import (
    ABSTAIN,
    cluster_members,
    embed_labels,
    identity_clusters,
    normalize_label,
    synonym_clusters,
)
from trackref3d.consensus.consensus import ConsensusConfig, run_consensus
from trackref3d.consensus.describe import CaptionerDescriber, Describer, GeometryDescriber, Subject
from trackref3d.consensus.keyframe import STRATEGIES, select_keyframe, visibility_scores
from trackref3d.consensus.records import Consensus, MaskLabel, TrackConsensus
from trackref3d.consensus.voting import Vote, vote

__all__ = [
    "ABSTAIN",
    "STRATEGIES",
    "CaptionerDescriber",
    "Consensus",
    "ConsensusConfig",
    "Describer",
    "GeometryDescriber",
    "MaskLabel",
    "Subject",
    "TrackConsensus",
    "Vote",
    "cluster_members",
    "embed_labels",
    "identity_clusters",
    "normalize_label",
    "run_consensus",
    "select_aliases",
    "select_keyframe",
    "synonym_clusters",
    "visibility_scores",
    "vote",
]
