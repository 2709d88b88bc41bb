"""What every evaluation protocol shares: the predictor protocol, queries and per-pair IoU.

A :class:`MaskPredictor` answers texts in a camera with probability maps; a :class:`Query` is
one text and where its ground truth comes from (SynthRef object ids read from the instance
maps, or per-view masks); :func:`pair_counts` scores one (view, query) pair.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from trackref3d.errors import ConfigError
from trackref3d.scene import Camera, Scene

#: Query groups of the SynthRef default set, in report order.
DEFAULT_GROUPS = ("category", "description", "paraphrase")
#: A pixel is in the mask when its probability is at least this (sigmoid(logit) >= 0.5).
THRESHOLD = 0.5

#: ``view_id -> (H, W)`` integer object ids, 0 = background (``SynthRef.instance_map``).
InstanceSource = Callable[[str], np.ndarray]


@runtime_checkable
class MaskPredictor(Protocol):
    """Anything that renders referring probability maps for texts in a camera.

    The referring field (``trackref3d.field.load_predictor``) and the rendering ceiling
    (:class:`~trackref3d.eval.oracle.GaussianLabelPredictor`) both satisfy it.

    Attributes:
        scene: the scene whose views are evaluated (cameras, images).
    """

    scene: Scene

    def predict(self, camera: Camera, texts: Sequence[str]) -> np.ndarray:
        """float32 ``(T, H, W)`` probabilities in [0, 1], one map per text, ``H, W`` the camera's size."""
        ...


def describe_predictor(predictor: MaskPredictor) -> dict:
    """``predictor.describe()`` when it has one, else its class name (for reports)."""
    fn = getattr(predictor, "describe", None)
    if callable(fn):
        return dict(fn())
    return {"name": type(predictor).__name__}


def check_probabilities(probs: object, camera: Camera, n_texts: int, who: str) -> np.ndarray:
    """``probs`` as float32 ``(T, H, W)``; ValueError naming ``who`` when it is not a probability stack."""
    arr = np.asarray(probs)
    want = (n_texts, camera.height, camera.width)
    if arr.shape != want:
        raise ValueError(f"{who}.predict returned shape {arr.shape}, expected (texts, height, width) = {want}")
    if not np.issubdtype(arr.dtype, np.floating):
        raise ValueError(f"{who}.predict returned {arr.dtype} values; expected float probabilities in [0, 1]")
    arr = arr.astype(np.float32, copy=False)
    if arr.size and (not np.isfinite(arr).all() or arr.min() < -1e-5 or arr.max() > 1 + 1e-5):
        raise ValueError(
            f"{who}.predict returned values outside [0, 1] (min {np.nanmin(arr):.4g}, max {np.nanmax(arr):.4g}): "
            "probabilities are expected, not logits"
        )
    return arr


@dataclass(frozen=True, eq=False)
class Query:
    """One text to evaluate and its ground truth.

    Exactly one target: ``objects`` (SynthRef instance ids; the ground truth in a view is the
    union of their pixels in the instance map, so a category query lists every instance of
    the category) or ``masks`` (``view_id -> (H, W)`` bool ground truth).

    Attributes:
        text: what the predictor is asked.
        group: the report group (``category``, ``description``, ``paraphrase``, or any name).
        objects: SynthRef object ids of the target.
        masks: per-view ground-truth masks.
        views: the views this query is evaluated in; None: the evaluation's views (for
            ``masks``: the views the masks are given for).
        target: the name the per-object breakdown uses (``"3 red mug"``, ``"mug"``).
        category: the per-category breakdown's key, or None.
        id: unique within an evaluation (``description:3:0``).
        source: where the query was read from, for error messages (``queries.json: queries[2]``).
    """

    text: str
    group: str = "custom"
    objects: tuple[int, ...] = ()
    masks: Mapping[str, np.ndarray] | None = None
    views: tuple[str, ...] | None = None
    target: str = ""
    category: str | None = None
    id: str = ""
    source: str = ""

    def __post_init__(self) -> None:
        where = self.source or f"query {self.text!r}"
        if not isinstance(self.text, str) or not self.text.strip():
            raise ConfigError(where, "a query needs a non-empty text")
        if bool(self.objects) == (self.masks is not None):
            raise ConfigError(where, "a query needs exactly one target: object ids or ground-truth masks")
        if self.masks is not None:
            for view_id, m in self.masks.items():
                if not isinstance(m, np.ndarray) or m.dtype != bool or m.ndim != 2:
                    raise ConfigError(where, f"the ground truth of view {view_id!r} must be a 2D bool array")

    @property
    def label(self) -> str:
        """``id`` when set, else the text: how reports and errors name the query."""
        return self.id or self.text

    def views_in(self, default: Sequence[str] | None) -> list[str]:
        """The views this query is evaluated in, given the evaluation's views (None: no default)."""
        own = self.views if self.views is not None else (tuple(self.masks) if self.masks is not None else None)
        if own is None:
            if default is None:
                raise ConfigError(self.source or self.label, "the query names no views and the evaluation has none")
            return list(default)
        if default is None:
            return list(own)
        allowed = set(default)
        return [v for v in own if v in allowed]

    def ground_truth(self, view_id: str, instances: InstanceSource | None) -> np.ndarray:
        """(H, W) bool ground truth of the query in ``view_id``."""
        if self.masks is not None:
            if view_id not in self.masks:
                raise ConfigError(self.source or self.label, f"no ground-truth mask for view {view_id!r}")
            return self.masks[view_id]
        if instances is None:
            raise ConfigError(
                self.source or self.label, "object-id targets need instance maps (a SynthRef scene); give masks instead"
            )
        return np.isin(instances(view_id), np.asarray(self.objects, dtype=np.int64))


@dataclass(frozen=True)
class PairResult:
    """The score of one (view, query) pair.

    Attributes:
        view_id: the view.
        query: index of the query in the evaluation's list.
        gt_pixels, pred_pixels: pixels in the ground truth and in the predicted mask.
        intersection, union: of the two masks, in pixels.
    """

    view_id: str
    query: int
    gt_pixels: int
    pred_pixels: int
    intersection: int
    union: int

    @property
    def skipped(self) -> bool:
        """Empty ground truth: the pair is left out of every mean (and counted as skipped)."""
        return self.gt_pixels == 0

    @property
    def iou(self) -> float | None:
        """Intersection over union, None for a skipped pair."""
        return None if self.skipped else self.intersection / self.union

    def to_dict(self, query_id: str) -> dict:
        return {
            "view": self.view_id,
            "query": query_id,
            "iou": self.iou,
            "gt_pixels": self.gt_pixels,
            "pred_pixels": self.pred_pixels,
            "intersection": self.intersection,
            "union": self.union,
        }


def pair_counts(view_id: str, query: int, pred: np.ndarray, gt: np.ndarray) -> PairResult:
    """Score a bool predicted mask against a bool ground-truth mask of the same shape."""
    if pred.shape != gt.shape:
        raise ValueError(f"view {view_id}: prediction {pred.shape} and ground truth {gt.shape} differ in shape")
    inter = int(np.count_nonzero(pred & gt))
    union = int(np.count_nonzero(pred | gt))
    return PairResult(view_id, query, int(np.count_nonzero(gt)), int(np.count_nonzero(pred)), inter, union)


def mean_iou(pairs: Sequence[PairResult]) -> float | None:
    """Mean IoU over the pairs with non-empty ground truth; None when there is none."""
    ious = [p.iou for p in pairs if p.iou is not None]  # None exactly when skipped
    return float(np.mean(ious)) if ious else None


def check_views(scene: Scene, view_ids: Sequence[str], where: str) -> None:
    """ConfigError naming ``where`` and the unknown ids when a view is not in the scene."""
    known = {v.view_id for v in scene.views}
    unknown = [v for v in dict.fromkeys(view_ids) if v not in known]
    if unknown:
        ids = [v.view_id for v in scene.views]
        span = f"{ids[0]}..{ids[-1]}" if ids else "none"
        raise ConfigError(where, f"unknown view id(s) {', '.join(map(repr, unknown[:5]))} (scene {scene.scene_id!r} has {span})")
