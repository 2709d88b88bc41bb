"""The parameters of simulated perception: :class:`NoiseProfile` and its presets, the label
vocabulary of every SynthRef category, and the per-object label chains along the capture path.

How the backends in :mod:`trackref3d.synth.simulated` use these is documented there (and in
``docs/synthref.md``). In short: each object's label in each view is a state of a Markov
chain over the views in capture order whose stationary distribution is the category's
label distribution (:func:`label_distribution`); :func:`detection_probability` decides
misses; the remaining fields shape masks, merges, false positives and scores.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from trackref3d.errors import ConfigError

#: Kinds of label a detector emits for an object, in the order of :func:`label_distribution`.
LABEL_KINDS = ("canonical", "variant", "hypernym", "confusable", "rare")

#: How much a label of each kind names the object correctly (drives the score, see ``score_label_gain``).
LABEL_QUALITY = {"canonical": 1.0, "variant": 1.0, "hypernym": 0.5, "confusable": 0.0, "rare": 0.0}

# The strings an open-vocabulary detector (Florence-2 <OD>, Grounding-DINO, OWL-ViT prompted with
# a large vocabulary) emits for each SynthRef category. Per category:
#   variants:   synonyms and surface forms of the same thing (plurals, compounds, colour or
#               material prefixes), each a *wrong* label for exact-string accuracy;
#   hypernyms:  broader classes;
#   confusable: other SynthRef categories the object is mistaken for (canonical names);
#   rare:       plausible but wrong things, emitted rarely.
# Within a kind, earlier entries are more frequent (weights 1, 1/2, 1/3, ...).
VOCABULARY: dict[str, dict[str, tuple[str, ...]]] = {
    "mug": {
        "variants": ("coffee mug", "mugs", "mug cup", "tea mug", "ceramic mug"),
        "hypernyms": ("container", "tableware", "kitchenware", "drinkware"),
        "confusable": ("cup", "vase"),
        "rare": ("jar", "pitcher", "pot"),
    },
    "cup": {
        "variants": ("cups", "coffee cup", "paper cup", "teacup", "plastic cup"),
        "hypernyms": ("container", "drinkware", "tableware"),
        "confusable": ("mug", "can", "bowl"),
        "rare": ("glass", "candle", "bucket"),
    },
    "bowl": {
        "variants": ("bowls", "salad bowl", "soup bowl", "ceramic bowl", "mixing bowl"),
        "hypernyms": ("tableware", "dish", "kitchenware", "container"),
        "confusable": ("plate", "cup"),
        "rare": ("basin", "pot", "hat"),
    },
    "plate": {
        "variants": ("plates", "dinner plate", "saucer", "round plate", "ceramic plate"),
        "hypernyms": ("dish", "tableware", "dishware"),
        "confusable": ("bowl",),
        "rare": ("frisbee", "coaster", "lid"),
    },
    "bottle": {
        "variants": ("bottles", "water bottle", "plastic bottle", "glass bottle", "wine bottle"),
        "hypernyms": ("container", "beverage", "drink"),
        "confusable": ("vase", "can"),
        "rare": ("thermos", "flask", "candle"),
    },
    "can": {
        "variants": ("cans", "soda can", "tin can", "beer can", "aluminum can", "tin"),
        "hypernyms": ("container", "beverage", "drink"),
        "confusable": ("cup", "bottle"),
        "rare": ("battery", "jar", "cylinder"),
    },
    "box": {
        "variants": ("boxes", "cardboard box", "carton", "small box", "package"),
        "hypernyms": ("container", "packaging"),
        "confusable": ("book",),
        "rare": ("brick", "block", "cube"),
    },
    "book": {
        "variants": ("books", "hardcover book", "notebook", "textbook", "paperback"),
        "hypernyms": ("publication", "document"),
        "confusable": ("box",),
        "rare": ("tablet", "laptop", "wallet"),
    },
    "ball": {
        "variants": ("balls", "sports ball", "toy ball", "rubber ball", "tennis ball"),
        "hypernyms": ("toy", "sports equipment"),
        "confusable": ("orange", "apple"),
        "rare": ("balloon", "egg", "globe"),
    },
    "apple": {
        "variants": ("apples", "red apple", "green apple", "fresh apple"),
        "hypernyms": ("fruit", "food", "produce"),
        "confusable": ("orange", "ball"),
        "rare": ("tomato", "peach", "pomegranate"),
    },
    "banana": {
        "variants": ("bananas", "ripe banana", "yellow banana", "banana bunch"),
        "hypernyms": ("fruit", "food", "produce"),
        "confusable": (),
        "rare": ("plantain", "zucchini", "corn"),
    },
    "vase": {
        "variants": ("vases", "flower vase", "ceramic vase", "glass vase"),
        "hypernyms": ("decoration", "container", "home decor"),
        "confusable": ("bottle", "cup", "mug"),
        "rare": ("urn", "lamp", "jar"),
    },
    "orange": {
        "variants": ("oranges", "tangerine", "mandarin", "navel orange", "orange fruit"),
        "hypernyms": ("fruit", "citrus fruit", "food", "produce"),
        "confusable": ("apple", "ball"),
        "rare": ("grapefruit", "lemon", "basketball"),
    },
}

_FALLBACK_HYPERNYMS = ("object", "item")


def vocabulary(category: str) -> dict[str, tuple[str, ...]]:
    """The label vocabulary of ``category`` (``variants``, ``hypernyms``, ``confusable``, ``rare``).

    A category missing from :data:`VOCABULARY` gets a minimal one: its plural ``category + "s"``
    as the only variant, the hypernyms ``"object"`` and ``"item"``, and no confusable or rare labels.
    """
    if category in VOCABULARY:
        return VOCABULARY[category]
    return {"variants": (f"{category}s",), "hypernyms": _FALLBACK_HYPERNYMS, "confusable": (), "rare": ()}


@dataclass(frozen=True)
class NoiseProfile:
    """Parameters of the simulated detector's noise model (see :mod:`trackref3d.synth.simulated`).

    Labels (the label distribution of a category and its chain along the capture path):
        canonical_weight, variant_weight, hypernym_weight, confusable_weight, rare_weight:
            relative weights (>= 0) of the five label kinds; normalised over the kinds a
            category has (banana has no confusable category). The stationary probability that
            a detection carries its exact category name is about ``canonical_weight`` / total.
        label_persistence: probability in [0, 1] that an object keeps the previous view's label
            (capture order); otherwise a fresh label is drawn from the distribution. Expected run
            length of a label: ``1 / (1 - label_persistence)`` views.

    Misses (see :func:`detection_probability`):
        detect_max: probability in [0, 1] of detecting a fully visible, large object.
        visibility_midpoint: visible fraction at which the visibility factor is 1/2.
        visibility_slope: steepness of the visibility logistic, per unit of visible fraction;
            0 turns the factor off (it is then 1).
        area_midpoint: visible area in pixels at which the area factor is 1/2.
        area_slope: steepness of the area logistic, per unit of ``ln(pixels)``; 0 turns it off.
        min_visible_fraction: objects less visible than this are never detected.
        min_visible_pixels: objects with fewer visible pixels are never detected (0 pixels never are).

    Masks:
        boundary_noise: probability in [0, 1] that a detection's mask is eroded or dilated (half each).
        boundary_max_px: the erosion/dilation radius is drawn uniformly from 1..boundary_max_px pixels.
        merge_prob: per view, probability in [0, 1] that two detected objects whose visible pixels
            touch (8-connected) come out as one detection (union mask and box, the label of the larger).

    False positives:
        false_positives: mean number per view (Poisson) of blobs on the background near the objects.
        fp_min_radius, fp_max_radius: range of a blob's semi-axes as fractions of the image's short side.
        fp_score: mean confidence of a false positive.

    Scores (clipped to [0.01, 0.99]):
        score_base: confidence of an invisible object with a wrong label, before noise.
        score_visibility_gain: added times the object's visible fraction.
        score_label_gain: added times the label's quality (1 canonical or variant, 0.5 hypernym,
            0 confusable or rare).
        score_noise: standard deviation of the Gaussian noise added to every score.
    """

    canonical_weight: float = 0.62
    variant_weight: float = 0.16
    hypernym_weight: float = 0.09
    confusable_weight: float = 0.09
    rare_weight: float = 0.04
    label_persistence: float = 0.7
    detect_max: float = 0.95
    visibility_midpoint: float = 0.25
    visibility_slope: float = 14.0
    area_midpoint: float = 25.0
    area_slope: float = 2.0
    min_visible_fraction: float = 0.02
    min_visible_pixels: int = 4
    boundary_noise: float = 0.5
    boundary_max_px: int = 1
    merge_prob: float = 0.15
    false_positives: float = 0.15
    fp_min_radius: float = 0.03
    fp_max_radius: float = 0.07
    fp_score: float = 0.3
    score_base: float = 0.3
    score_visibility_gain: float = 0.35
    score_label_gain: float = 0.25
    score_noise: float = 0.06

    def __post_init__(self) -> None:
        where = "noise profile"
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ConfigError(where, f"{f.name} must be a finite number, got {value!r}")
            if value < 0:
                raise ConfigError(where, f"{f.name} must be >= 0, got {value}")
            if f.type in (int, "int") and not isinstance(value, int):
                raise ConfigError(where, f"{f.name} must be a whole number, got {value!r}")
        probabilities = ("label_persistence", "detect_max", "min_visible_fraction", "boundary_noise", "merge_prob", "fp_score")
        for name in probabilities:
            if getattr(self, name) > 1:
                raise ConfigError(where, f"{name} is a probability in [0, 1], got {getattr(self, name)}")
        if sum(getattr(self, f"{k}_weight") for k in LABEL_KINDS) <= 0:
            raise ConfigError(where, "the label weights are all 0")
        if self.canonical_weight + self.variant_weight + self.hypernym_weight <= 0:
            raise ConfigError(where, "canonical, variant and hypernym weights are all 0 (some categories have no other labels)")
        if self.fp_min_radius > self.fp_max_radius:
            raise ConfigError(where, f"fp_min_radius {self.fp_min_radius} exceeds fp_max_radius {self.fp_max_radius}")
        if self.area_midpoint <= 0:
            raise ConfigError(where, f"area_midpoint must be > 0 pixels, got {self.area_midpoint}")

    @staticmethod
    def presets() -> tuple[str, ...]:
        """Names of the presets: ``clean``, ``paper-like``, ``hard``."""
        return tuple(PRESETS)

    @classmethod
    def preset(cls, name: str, *, where: str = "noise profile", **overrides: object) -> NoiseProfile:
        """The preset ``name`` with some fields replaced; ConfigError (naming ``where``) for an
        unknown preset or field, or a value of the wrong type."""
        if name not in PRESETS:
            raise ConfigError(where, f"unknown noise profile {name!r}; choose from {', '.join(PRESETS)}")
        return PRESETS[name].replace(where=where, **overrides)

    def replace(self, *, where: str = "noise profile", **overrides: object) -> NoiseProfile:
        """A copy with some fields replaced (values are cast to the field's type: int or float)."""
        types = {f.name: f.type for f in fields(self)}
        unknown = sorted(set(overrides) - set(types))
        if unknown:
            raise ConfigError(where, f"unknown noise profile field(s) {', '.join(unknown)}; fields are {', '.join(types)}")
        # Each value matches its own field's type (checked above), which a dict type cannot say per key.
        cast: dict[str, Any] = {}
        for key, value in overrides.items():
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ConfigError(where, f"{key} must be a number, got {value!r}")
            if types[key] in (int, "int"):
                if float(value) != int(value):
                    raise ConfigError(where, f"{key} must be a whole number, got {value!r}")
                cast[key] = int(value)
            else:
                cast[key] = float(value)
        try:
            return dataclasses.replace(self, **cast)
        except ConfigError as exc:
            raise ConfigError(where, exc.problem) from exc

    def to_dict(self) -> dict[str, float | int]:
        return dataclasses.asdict(self)


PRESETS: dict[str, NoiseProfile] = {
    # Perfect perception of what is visible: the ground truth's visible masks and category names.
    "clean": NoiseProfile(
        canonical_weight=1.0,
        variant_weight=0.0,
        hypernym_weight=0.0,
        confusable_weight=0.0,
        rare_weight=0.0,
        label_persistence=0.0,
        detect_max=1.0,
        visibility_slope=0.0,
        area_slope=0.0,
        min_visible_fraction=0.1,
        min_visible_pixels=5,
        boundary_noise=0.0,
        merge_prob=0.0,
        false_positives=0.0,
        score_noise=0.0,
    ),
    # Calibrated to per-view Florence-2 labels as the paper reports them: ~60% exact labels, a
    # handful of distinct strings per object, ~90% recall of mostly visible objects.
    "paper-like": NoiseProfile(),
    # A weak detector on a cluttered scene.
    "hard": NoiseProfile(
        canonical_weight=0.40,
        variant_weight=0.22,
        hypernym_weight=0.14,
        confusable_weight=0.16,
        rare_weight=0.08,
        label_persistence=0.8,
        detect_max=0.9,
        visibility_midpoint=0.5,
        visibility_slope=10.0,
        area_midpoint=80.0,
        area_slope=1.5,
        min_visible_fraction=0.05,
        boundary_noise=0.8,
        boundary_max_px=2,
        merge_prob=0.4,
        false_positives=0.6,
        fp_max_radius=0.1,
        fp_score=0.4,
        score_noise=0.1,
    ),
}


def label_distribution(category: str, profile: NoiseProfile) -> tuple[tuple[str, ...], tuple[str, ...], np.ndarray]:
    """``(labels, kinds, probabilities)``: the distribution a detector draws ``category``'s label from.

    The canonical name has weight ``canonical_weight``; each other kind's weight is shared by its
    strings in proportion to 1, 1/2, 1/3, ... (earlier entries are more frequent); kinds a
    category lacks drop out and the rest is renormalised. ``probabilities`` is float64 and sums to 1.
    """
    vocab = vocabulary(category)
    labels: list[str] = [category]
    kinds: list[str] = ["canonical"]
    weights: list[float] = [profile.canonical_weight]
    for kind, key in zip(LABEL_KINDS[1:], ("variants", "hypernyms", "confusable", "rare")):
        strings = [s for s in vocab[key] if s != category]
        if not strings:
            continue
        ranks = 1.0 / np.arange(1, len(strings) + 1)
        share = getattr(profile, f"{kind}_weight") * ranks / ranks.sum()
        for s, w in zip(strings, share):
            labels.append(s)
            kinds.append(kind)
            weights.append(float(w))
    p = np.asarray(weights, dtype=np.float64)
    return tuple(labels), tuple(kinds), p / p.sum()


def label_chain(probabilities: np.ndarray, n_views: int, persistence: float, rng: np.random.Generator) -> np.ndarray:
    """int64 ``(n_views,)`` label indices along the capture path: a Markov chain that keeps the
    previous state with probability ``persistence`` and otherwise draws from ``probabilities``
    (the first state is a draw). Its stationary distribution is ``probabilities``."""
    draws = rng.choice(len(probabilities), size=n_views, p=probabilities)
    resample = rng.random(n_views) >= persistence
    if n_views:
        resample[0] = True
    last = np.maximum.accumulate(np.where(resample, np.arange(n_views), 0))
    return draws[last]


def _logistic(x: float) -> float:
    return 0.5 * (1.0 + math.tanh(0.5 * x))  # = 1 / (1 + exp(-x)), without overflow


def detection_probability(profile: NoiseProfile, visible_fraction: float, visible_pixels: int) -> float:
    """Probability that the detector reports an object that shows ``visible_pixels`` pixels,
    ``visible_fraction`` of its unoccluded, untruncated silhouette::

        p = detect_max * L(visibility_slope * (f - visibility_midpoint)) * L(area_slope * ln(a / area_midpoint))

    with ``L`` the logistic function (a factor whose slope is 0 is 1 instead), and ``p = 0`` when
    ``a < max(1, min_visible_pixels)`` or ``f < min_visible_fraction``.
    """
    if visible_pixels < max(1, profile.min_visible_pixels) or visible_fraction < profile.min_visible_fraction:
        return 0.0
    p = profile.detect_max
    if profile.visibility_slope > 0:
        p *= _logistic(profile.visibility_slope * (visible_fraction - profile.visibility_midpoint))
    if profile.area_slope > 0:
        p *= _logistic(profile.area_slope * math.log(visible_pixels / profile.area_midpoint))
    return p
