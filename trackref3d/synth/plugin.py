"""The ``synthref`` plugin (:mod:`trackref3d.plugins`): SynthRef's simulated perception and oracle tracker.

``pyproject.toml`` declares it as the entry point ``synthref`` of group ``trackref3d.plugins``.
"""

from __future__ import annotations

from trackref3d.perception.registry import register as register_backend
from trackref3d.synth.oracle import track_oracle
from trackref3d.synth.simulated import SimulatedDetector, SimulatedSegmenter
from trackref3d.tracking import register_tracker


def register() -> None:
    """Register the ``simulated`` detector and segmenter and the ``oracle`` tracker (again: replaced)."""
    register_backend("detector", "simulated", SimulatedDetector, replace=True)
    register_backend("segmenter", "simulated", SimulatedSegmenter, replace=True)
    register_tracker("oracle", track_oracle, replace=True)
