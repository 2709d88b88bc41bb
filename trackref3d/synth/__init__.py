"""SynthRef: procedural tabletop scenes built of 3D Gaussians, with exact ground truth, and a
simulated-perception backend whose errors behave like those of real open-vocabulary detectors.

See ``docs/synthref.md``; the on-disk layout and the canonical frame are documented in
:mod:`trackref3d.synth.groundtruth`.
"""

from trackref3d.synth.groundtruth import SynthObject, SynthRef, Visibility, is_synthref, load_synthref

__all__ = ["SynthObject", "SynthRef", "Visibility", "is_synthref", "load_synthref"]
