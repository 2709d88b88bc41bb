"""The ``synthref`` plugin (:mod:`trackref3d.plugins`): SynthRef's simulated perception and oracle tracker.

``pyproject.toml`` declares it as the entry point ``synthref`` of group ``trackref3d.plugins``.
Registering imports none of them (the registries run when names are listed, e.g. by the service's
request models): the backends are built by functions that import :mod:`trackref3d.synth.simulated`,
and the tracker is a reference that :mod:`trackref3d.tracking` imports at first use.
"""

from __future__ import annotations

from trackref3d.perception.registry import register as register_backend
from trackref3d.tracking import register_tracker


def _simulated_detector(path, **kw):
    from trackref3d.synth.simulated import SimulatedDetector

    return SimulatedDetector(path, **kw)


def _simulated_segmenter(path, **kw):
    from trackref3d.synth.simulated import SimulatedSegmenter

    return SimulatedSegmenter(path, **kw)


def register() -> None:
    """Register the ``simulated`` detector and segmenter and the ``oracle`` tracker (again: replaced)."""
    register_backend("detector", "simulated", _simulated_detector, replace=True)
    register_backend("segmenter", "simulated", _simulated_segmenter, replace=True)
    register_tracker("oracle", "trackref3d.synth.oracle:track_oracle", replace=True)
