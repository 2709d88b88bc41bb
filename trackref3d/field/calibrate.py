"""Per-field calibration: the offset a field's queries add to its rendered logits, chosen after training.

Training weighs a mask's pixels ``pos_weight`` times in the BCE, so a field at the BCE's optimum reads
the log-odds of the object plus ``log(pos_weight)``; a field that fits its scene loosely (few steps, a
tiny scene) has compressed logits, and less of that correction suits it (:mod:`trackref3d.field.predict`).
How far a field got differs from field to field, so the offset is chosen for each one at the end of
training and stored in its checkpoint (``calibration``; the manifest records it too): among
:data:`OFFSETS`, the one whose masks of the field's **training texts on its training views** have the
highest mean IoU against their training targets.

Each mask is read as a query reads it (:class:`~trackref3d.field.predict.FieldPredictor`: the
neighbour median of responses, the pixel marked where ``logit + offset >= 0`` and the scene's
accumulated opacity is at least 0.5), at the training resolution, against the text's training target
(coverage ``>= 0.5``). The mean is over (view, text) pairs whose target is not empty, as the
evaluation's mIoU (:mod:`trackref3d.eval`). Offsets within :data:`TIE` of the best mean are a plateau
(IoU moves in whole pixels): the chosen one is the median of that plateau. At most
:data:`CALIBRATION_VIEWS` training views, evenly spaced, are read.

- :func:`iou_by_offset`, :func:`choose_offset`, :func:`fit_offset`: the choice, on plain tensors.
- :func:`training_pairs`, :func:`fit_field`: a field's training views' logits and targets, and the choice on them.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Mapping, Sequence

import numpy as np
import torch
from torch import Tensor

from trackref3d.field.predict import FieldPredictor
from trackref3d.field.rendering import covered
from trackref3d.field.texts import TrainingTexts
from trackref3d.field.views import ViewCache
from trackref3d.scene.camera import Camera

#: The offsets searched, ascending: -4 to +2 in steps of 0.05 (the constant's ``-0.5 log 4`` = -0.69 and
#: the whole ``-log 4`` = -1.39 lie well inside; a loosely fitted field may want a positive one).
OFFSETS = tuple(round(-4.0 + 0.05 * i, 2) for i in range(121))
#: Mean IoUs within this of the best count as the best (one pixel of a 160x120 view's object is ~1e-3).
TIE = 1e-4
#: Training views read, at most (evenly spaced): enough (view, text) pairs to choose one number.
CALIBRATION_VIEWS = 16
#: ``method`` of the calibration record.
METHOD = "train-iou"


def _count_at_least(values: Tensor, thresholds: Tensor) -> Tensor:
    """(T, K) how many of each row's ``values`` (T, P) are ``>= thresholds[k]`` ((K,) any order): each value's
    place among the sorted thresholds, counted per row, then summed from the top."""
    order = torch.argsort(thresholds)
    ordered = thresholds[order].to(values.dtype).contiguous()
    k = len(ordered)
    place = torch.searchsorted(ordered, values.contiguous(), right=True)  # thresholds <= each value, 0..k
    rows = torch.arange(len(values), device=values.device).unsqueeze(1) * (k + 1)
    counts = torch.bincount((rows + place).flatten(), minlength=len(values) * (k + 1)).reshape(len(values), k + 1)
    above = counts.flip(1).cumsum(1).flip(1)[:, 1:]  # column j: values above sorted threshold j's place
    out = torch.empty_like(above)
    out[:, order] = above
    return out


def iou_by_offset(logits: Tensor, targets: Tensor, offsets: Tensor) -> Tensor:
    """(T, K) float64 IoU of each row's mask against its target at each offset.

    Args:
        logits: (T, P) float rendered logits of T masks over P pixels; ``-inf`` at pixels no offset may
            mark (the predictor's uncovered pixels).
        targets: (T, P) bool targets.
        offsets: (K,) offsets; a pixel is marked at offset ``c`` where ``logit + c >= 0``.

    A row whose target and mask are both empty has IoU 0 (:func:`fit_offset` skips empty targets).
    """
    if logits.shape != targets.shape or logits.dim() != 2:
        raise ValueError(f"logits {tuple(logits.shape)} and targets {tuple(targets.shape)} must be the same (T, P)")
    thresholds = -offsets.to(torch.float64)
    values = logits.to(torch.float64)
    marked = _count_at_least(values, thresholds)
    inside = _count_at_least(torch.where(targets, values, torch.full_like(values, -torch.inf)), thresholds)
    size = targets.sum(dim=1, keepdim=True)
    union = marked + size - inside
    return inside.to(torch.float64) / union.clamp_min(1).to(torch.float64)


def choose_offset(scores: Tensor, offsets: Tensor, tie: float = TIE) -> float:
    """The median of the offsets whose ``scores`` ((K,), for ascending ``offsets``) are within ``tie``
    of the best."""
    if len(scores) != len(offsets) or not len(scores):
        raise ValueError(f"{len(scores)} scores for {len(offsets)} offsets")
    best = torch.nonzero(scores >= scores.max() - tie).flatten()
    return float(offsets[best[len(best) // 2]])


def fit_offset(pairs: Iterable[tuple[Tensor, Tensor]], fallback: float, offsets: Sequence = OFFSETS) -> dict:
    """The calibration record of masks ``pairs`` (each ``(logits (T, P), targets (T, P) bool)``, one
    view's texts; see :func:`iou_by_offset`): ``offset`` (chosen by :func:`choose_offset` among
    ``offsets`` and ``fallback`` from the mean IoU over every row with a non-empty target), ``miou`` (that
    mean at ``offset``), ``fallback`` and ``fallback_miou`` (the constant a field without calibration
    gets, and its mean), ``pairs`` (rows counted), ``method``. Without any such row the offset is ``fallback``."""
    grid = torch.tensor(sorted({*map(float, offsets), float(fallback)}), dtype=torch.float64)
    total = torch.zeros(len(grid), dtype=torch.float64)
    count = 0
    for logits, targets in pairs:
        keep = targets.any(dim=1)
        if bool(keep.any()):
            total += iou_by_offset(logits[keep], targets[keep], grid).sum(dim=0)
            count += int(keep.sum())
    mean = total / max(count, 1)
    offset = choose_offset(mean, grid) if count else float(fallback)
    at = {float(c): float(m) for c, m in zip(grid, mean)}
    return {
        "method": METHOD,
        "offset": offset,
        "miou": at[offset],
        "fallback": float(fallback),
        "fallback_miou": at[float(fallback)],
        "pairs": count,
    }


def spaced(items: list, most: int | None) -> list:
    """At most ``most`` of ``items``, evenly spaced along them (all for None)."""
    if most is None or len(items) <= most:
        return list(items)
    return [items[i] for i in np.round(np.linspace(0, len(items) - 1, most)).astype(int)]


@torch.no_grad()
def training_pairs(
    predictor, data: TrainingTexts, cameras: Mapping[str, Camera], max_views: int | None = CALIBRATION_VIEWS
) -> Iterator[tuple[Tensor, Tensor]]:
    """Per training view (at most ``max_views``, evenly spaced) ``(logits (T_v, P), targets (T_v, P) bool)``:
    the logits ``predictor`` renders for the view's training texts at its training camera (``cameras``),
    ``-inf`` where the scene's accumulated opacity is below 0.5, and the texts' targets ``>= 0.5``.
    Each text is queried as it is (no back-off). The predictor's own offset is included: build it with 0."""
    views = spaced(data.views, max_views)
    texts_read = list(dict.fromkeys(data.texts[i] for v in views for i in v.text_ids.tolist()))
    # One pass per text over every Gaussian, not one per view, for as many texts as half the store's budget holds.
    predictor.keep_responses(texts_read, max_bytes=predictor.store.max_bytes // 2, lexicon=False, nearest_text=False)
    for targets_of in views:
        camera = cameras[targets_of.view_id]
        texts = [data.texts[i] for i in targets_of.text_ids.tolist()]
        logits = predictor.predict_logits(camera, texts, lexicon=False, nearest_text=False).reshape(len(texts), -1)
        shown = covered(predictor.views.get(camera), camera).reshape(1, -1).to(logits.device)
        logits = torch.where(shown, logits, torch.full_like(logits, -torch.inf))
        rows = torch.arange(len(texts), device=targets_of.masks.device)
        yield logits.cpu(), (targets_of.targets(rows) >= 0.5).cpu()


def fit_field(
    model,
    encoder,
    scene,
    state: dict,
    data: TrainingTexts,
    cameras: Mapping[str, Camera],
    device,
    fallback: float,
    lists: ViewCache | None = None,
) -> dict:
    """The calibration record (:func:`fit_offset`) of ``model`` trained on ``data``: its training texts on
    its training views ``cameras``, read through a predictor of ``state`` (the checkpoint dictionary, or
    what a trainer has of it: ``config`` and ``texts``) with offset 0; ``views`` in the record counts the
    views read. ``lists``: a cache whose stored contribution lists of the views the predictor reads (a
    trainer's :class:`~trackref3d.field.views.ViewCache` stores complete lists: queries read them as they are)."""
    was_training = model.training
    model.eval()
    try:
        predictor = FieldPredictor(
            model,
            encoder,
            scene,
            state=state,
            device=device,
            cache_uri=None if lists is None else lists.cache_uri,
            local_dir=None if lists is None else lists.local_root,
            logit_offset=0.0,
        )
        views = spaced(data.views, CALIBRATION_VIEWS)
        record = fit_offset(training_pairs(predictor, data, cameras), fallback)
    finally:
        model.train(was_training)
    return {**record, "views": len(views)}
