"""SynthRef: procedural tabletop scenes built of 3D Gaussians, with exact ground truth, and a
simulated-perception backend whose errors behave like those of real open-vocabulary detectors.

See ``docs/synthref.md``; the on-disk layout and the canonical frame are documented in
:mod:`trackref3d.synth.groundtruth`.

- :func:`make_scene` / :class:`SceneParams`: generate and publish a scene (``trackref3d synth make``).
- :func:`load_synthref`: a scene and its ground truth (:class:`SynthRef`, :class:`SynthObject`, :class:`Visibility`).
- :class:`SimulatedDetector`, :class:`SimulatedSegmenter`, :class:`NoiseProfile`: the ``simulated`` backends.
- :func:`noise_statistics`: how noisy detections are against the ground truth.

Importing this package imports none of its modules: each name is imported from its module the first
time it is asked for, so loading the ``synthref`` plugin (:mod:`trackref3d.synth.plugin`) to list the
registries' names does not import torch.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from trackref3d.lazy import lazy_names

if TYPE_CHECKING:
    from trackref3d.synth.generate import SceneParams, make_scene
    from trackref3d.synth.groundtruth import SynthObject, SynthRef, Visibility, is_synthref, load_synthref
    from trackref3d.synth.noise import NoiseProfile
    from trackref3d.synth.simulated import SimulatedDetector, SimulatedSegmenter
    from trackref3d.synth.stats import noise_statistics

#: Where each public name lives.
_WHERE = {
    "SceneParams": "generate",
    "make_scene": "generate",
    "SynthObject": "groundtruth",
    "SynthRef": "groundtruth",
    "Visibility": "groundtruth",
    "is_synthref": "groundtruth",
    "load_synthref": "groundtruth",
    "NoiseProfile": "noise",
    "SimulatedDetector": "simulated",
    "SimulatedSegmenter": "simulated",
    "noise_statistics": "stats",
}

__getattr__, __dir__ = lazy_names(__name__, _WHERE)


__all__ = [
    "NoiseProfile",
    "SceneParams",
    "SimulatedDetector",
    "SimulatedSegmenter",
    "SynthObject",
    "SynthRef",
    "Visibility",
    "is_synthref",
    "load_synthref",
    "make_scene",
    "noise_statistics",
]
