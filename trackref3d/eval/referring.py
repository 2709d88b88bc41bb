"""The referring protocol (METHOD.md, "Evaluation") and the SynthRef default query set.

For each (view, query) pair the predictor renders a probability map; the mask is ``p >= 0.5``;
its IoU against the pair's 2D ground truth is the pair's score. mIoU is the mean over all
pairs, pairs with empty ground truth are skipped (and counted). A short (category) query's
ground truth is the union of all instances of the category.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from trackref3d.errors import ConfigError
from trackref3d.eval.base import (
    DEFAULT_GROUPS,
    THRESHOLD,
    InstanceSource,
    MaskPredictor,
    PairResult,
    Query,
    check_probabilities,
    check_views,
    describe_predictor,
    mean_iou,
    pair_counts,
)

Progress = Callable[[int, int], None]


@dataclass
class Evaluation:
    """The outcome of one protocol run.

    Attributes:
        protocol: ``referring``, ``lerf-ovs`` or ``3d-ovs``.
        queries: the queries (for ``3d-ovs``: one per class).
        views: the evaluated views, in the scene's capture order.
        pairs: one result per evaluated (view, query) pair, skipped ones included.
        threshold: the mask threshold on probabilities.
        meta: predictor, scene, timings and protocol options (copied into the report).
        masks: ``(view, query) -> (packed prediction, packed ground truth, (H, W))`` when kept.
    """

    protocol: str
    queries: list[Query]
    views: list[str]
    pairs: list[PairResult]
    threshold: float
    meta: dict = field(default_factory=dict)
    masks: dict[tuple[str, int], tuple[np.ndarray, np.ndarray, tuple[int, int]]] | None = None

    def miou(self, group: str | None = None) -> float | None:
        """mIoU over all pairs, or over those of one query group."""
        return mean_iou([p for p in self.pairs if group is None or self.queries[p.query].group == group])

    @property
    def groups(self) -> list[str]:
        """Query groups in report order: the SynthRef ones first, then others as they appear."""
        present = list(dict.fromkeys(q.group for q in self.queries))
        return [g for g in DEFAULT_GROUPS if g in present] + [g for g in present if g not in DEFAULT_GROUPS]

    def mask_pair(self, view_id: str, query: int) -> tuple[np.ndarray, np.ndarray]:
        """(prediction, ground truth) bool ``(H, W)`` masks of a pair (needs ``keep_masks``)."""
        if self.masks is None or (view_id, query) not in self.masks:
            raise KeyError(f"no masks kept for view {view_id!r}, query {query} (evaluate with keep_masks=True)")
        pred, gt, (h, w) = self.masks[(view_id, query)]
        return (
            np.unpackbits(pred, count=h * w).reshape(h, w).astype(bool),
            np.unpackbits(gt, count=h * w).reshape(h, w).astype(bool),
        )

    def keep(self, view_id: str, query: int, pred: np.ndarray, gt: np.ndarray) -> None:
        if self.masks is not None:
            self.masks[(view_id, query)] = (np.packbits(pred.ravel()), np.packbits(gt.ravel()), pred.shape)


def plan_views(predictor: MaskPredictor, queries: Sequence[Query], views: Sequence[str] | None) -> list[str]:
    """The evaluated views in capture order; ConfigError for unknown ids (naming who asked for them)."""
    scene = predictor.scene
    if views is not None:
        check_views(scene, views, "--views / views")
    wanted: set[str] = set()
    for q in queries:
        own = q.views if q.views is not None else (tuple(q.masks) if q.masks is not None else None)
        if own is not None:
            check_views(scene, own, q.source or f"query {q.label!r}")
        wanted.update(q.views_in(views))
    return [v.view_id for v in scene.views if v.view_id in wanted]


def evaluate(
    predictor: MaskPredictor,
    queries: Sequence[Query],
    *,
    views: Sequence[str] | None = None,
    instances: InstanceSource | None = None,
    threshold: float = THRESHOLD,
    batch_size: int = 64,
    keep_masks: bool = False,
    protocol: str = "referring",
    progress: Progress | None = None,
) -> Evaluation:
    """Run the referring protocol.

    Args:
        predictor: renders ``(T, H, W)`` probabilities per camera and texts.
        queries: texts with their targets; ids must be unique.
        views: the views to evaluate. Queries without views of their own use all of them;
            queries with their own are restricted to them. None: each query's own views.
        instances: ``view_id -> (H, W)`` object ids, for queries with object-id targets
            (``SynthRef.instance_map``).
        threshold: mask = probability >= threshold (0.5: sigmoid(logit) >= 0.5).
        batch_size: texts per ``predict`` call (a view's texts are split into such batches).
        keep_masks: keep every pair's masks (bit-packed) for overlays.
        protocol: the name written into the report.
        progress: ``progress(done_views, total_views)``.

    Returns:
        An :class:`Evaluation`; pairs are ordered by view (capture order), then query.

    Raises:
        ConfigError: unknown view ids, a query without a usable target, duplicate query ids.
        ValueError: the predictor returned something other than a ``(T, H, W)`` probability stack.
    """
    if not 0.0 < threshold <= 1.0:
        raise ConfigError("threshold", f"must be in (0, 1], got {threshold}")
    if batch_size < 1:
        raise ConfigError("batch_size", f"must be at least 1, got {batch_size}")
    queries = list(queries)
    ids = [q.label for q in queries]
    dupes = sorted({i for i in ids if ids.count(i) > 1})
    if dupes:
        raise ConfigError(queries[ids.index(dupes[0])].source or "queries", f"duplicate query id(s) {dupes[:5]}")
    needs_instances = [q for q in queries if q.objects]
    if needs_instances and instances is None:
        q = needs_instances[0]
        raise ConfigError(q.source or f"query {q.label!r}", "object-id targets need a SynthRef scene's instance maps")
    order = plan_views(predictor, queries, views)
    per_view = {v: [i for i, q in enumerate(queries) if v in q.views_in(views)] for v in order}
    who = type(predictor).__name__
    ev = Evaluation(protocol, queries, order, [], threshold, masks={} if keep_masks else None)
    t0, predict_s = time.perf_counter(), 0.0
    for done, view_id in enumerate(order):
        camera = predictor.scene.view(view_id).camera
        members = per_view[view_id]
        texts = list(dict.fromkeys(queries[i].text for i in members))
        t1 = time.perf_counter()
        probs: dict[str, np.ndarray] = {}
        for start in range(0, len(texts), batch_size):
            chunk = texts[start : start + batch_size]
            out = check_probabilities(predictor.predict(camera, chunk), camera, len(chunk), who)
            probs.update(zip(chunk, out))
        predict_s += time.perf_counter() - t1
        for i in members:
            pred = probs[queries[i].text] >= threshold
            gt = queries[i].ground_truth(view_id, instances)
            if gt.shape != pred.shape:
                raise ConfigError(
                    queries[i].source or f"query {queries[i].label!r}",
                    f"ground truth of view {view_id} is {gt.shape[1]}x{gt.shape[0]}, the camera {camera.width}x{camera.height}",
                )
            ev.pairs.append(pair_counts(view_id, i, pred, gt))
            ev.keep(view_id, i, pred, gt)
        if progress is not None:
            progress(done + 1, len(order))
    scene = predictor.scene
    ev.meta = {
        "predictor": describe_predictor(predictor),
        "scene": {"id": scene.scene_id, "uri": scene.uri},
        "seconds": {"total": time.perf_counter() - t0, "predict": predict_s},
    }
    return ev


def synthref_queries(synth, groups: Sequence[str] = DEFAULT_GROUPS) -> list[Query]:
    """The SynthRef default query set.

    - ``category``: each category name, its target every instance of the category;
    - ``description``: each object's ground-truth descriptions (what a field may train on);
    - ``paraphrase``: each object's held-out paraphrases (never in any training set).

    Args:
        synth: a loaded :class:`~trackref3d.synth.SynthRef`.
        groups: which of the three groups, in any order.

    Evaluate them on ``synth.split["test"]`` with ``instances=synth.instance_map``.
    """
    unknown = [g for g in groups if g not in DEFAULT_GROUPS]
    if unknown:
        raise ConfigError("groups", f"unknown query group(s) {unknown}; SynthRef has {', '.join(DEFAULT_GROUPS)}")
    out: list[Query] = []
    if "category" in groups:
        cats = list(dict.fromkeys(o.category for o in synth.objects))
        for cat in cats:
            ids = tuple(o.id for o in synth.objects if o.category == cat)
            out.append(Query(cat, "category", ids, target=cat, category=cat, id=f"category:{cat}"))
    for group, attr in (("description", "descriptions"), ("paraphrase", "paraphrases")):
        if group not in groups:
            continue
        for o in synth.objects:
            for j, text in enumerate(getattr(o, attr)):
                out.append(Query(text, group, (o.id,), target=f"{o.id} {o.name}", category=o.category, id=f"{group}:{o.id}:{j}"))
    return out
