"""Trajectory-aware Semantic Consensus: synonym clustering, trajectory voting, keyframes, descriptions."""

from trackref3d.consensus.records import Consensus, MaskLabel, TrackConsensus

__all__ = ["Consensus", "MaskLabel", "TrackConsensus"]
