"""SynthRef: procedural tabletop scenes built of 3D Gaussians, with exact ground truth, and a
simulated-perception backend whose errors behave like those of real open-vocabulary detectors.

See ``docs/synthref.md``; the on-disk layout and the canonical frame are documented in
:mod:`trackref3d.synth.groundtruth`.

- :func:`make_scene` / :class:`SceneParams`: generate and publish a scene (``trackref3d synth make``).
- :func:`load_synthref`: a scene and its ground truth (:class:`SynthRef`, :class:`SynthObject`, :class:`Visibility`).
- :class:`SimulatedDetector`, :class:`SimulatedSegmenter`, :class:`NoiseProfile`: the ``simulated`` backends.
- :func:`noise_statistics`: how noisy detections are against the ground truth.
"""

from trackref3d.synth.generate import SceneParams, make_scene
from trackref3d.synth.groundtruth import SynthObject, SynthRef, Visibility, is_synthref, load_synthref
from trackref3d.synth.noise import NoiseProfile
from trackref3d.synth.simulated import SimulatedDetector, SimulatedSegmenter
from trackref3d.synth.stats import noise_statistics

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
