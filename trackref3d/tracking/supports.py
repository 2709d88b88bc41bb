"""Gaussian supports of masks: which Gaussians render into a mask, and how much of them.

Geometry is frozen, so a view is a fixed linear map from per-Gaussian values to pixels with
weights ``w_pg = alpha_pg * T_pg`` (:class:`~trackref3d.render.Contributions`). Following
ARCHITECTURE.md ("Gaussian-ID association"), a bool mask ``m`` of a view selects Gaussians with

    support_m(g) = sum_{p in m} w_pg / sum_p w_pg,

the share of Gaussian g's weight in that view that lands inside the mask, in [0, 1]. The
denominator is g's **total weight** in the view, ``W_g = sum_p w_pg`` (in pixels: a fully
opaque Gaussian covering one pixel alone has ``W_g = 1``). Two thresholds keep it sparse and
meaningful:

- ``min_visible`` (default 0.05 px): a Gaussian is **visible** in a view when ``W_g`` exceeds it.
  Below that, the ratio is the quotient of two numbers near zero (a Gaussian behind others, or
  off the image edge) and says nothing; supports only ever hold visible Gaussians.
- ``min_weight`` (default 0.05): support entries below it are dropped. Such a Gaussian puts less
  than 5 % of its weight inside the mask: it only grazes the mask boundary (or a mask dilated
  by a pixel). Dropping them removes most boundary entries and changes no association.

A Gaussian seen only through an object (the table under a plate's surfels, measured on SynthRef:
up to a fifth of a plate's support mass) has all its weight inside the object's mask and
belongs to its support, consistently from every view; the track's centroid barely moves.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from trackref3d.perception.records import ViewDetections
from trackref3d.render import Contributions
from trackref3d.tracking.records import GaussianSupport

MIN_WEIGHT = 0.05
MIN_VISIBLE = 0.05


@dataclass(frozen=True, eq=False)
class ViewSupports:
    """The supports of one view's masks and the view's visible Gaussians.

    Attributes:
        view_id: the view.
        supports: one :class:`GaussianSupport` per detection (empty for an empty mask).
        visible: the Gaussians visible in the view (total weight above ``min_visible``), with
            their total weights ``W_g`` (pixels) as weights.
    """

    view_id: str
    supports: tuple[GaussianSupport, ...]
    visible: GaussianSupport

    def __len__(self) -> int:
        return len(self.supports)


def _check(min_weight: float, min_visible: float) -> None:
    if not 0.0 <= min_weight < 1.0:
        raise ValueError(f"min_weight must lie in [0, 1), got {min_weight}")
    if not min_visible >= 0.0:
        raise ValueError(f"min_visible must be >= 0 (pixels of weight), got {min_visible}")


def _masks_array(masks: np.ndarray | Sequence[np.ndarray], contributions: Contributions) -> np.ndarray:
    arr = np.asarray(masks, dtype=bool) if len(masks) else np.zeros((0, contributions.height, contributions.width), bool)
    if arr.ndim == 2:
        arr = arr[None]
    if arr.ndim != 3 or arr.shape[1:] != (contributions.height, contributions.width):
        raise ValueError(
            f"masks have shape {arr.shape}; expected (M, {contributions.height}, {contributions.width}) for this view"
        )
    return arr


def view_supports(
    contributions: Contributions,
    masks: np.ndarray | Sequence[np.ndarray],
    *,
    min_weight: float = MIN_WEIGHT,
    min_visible: float = MIN_VISIBLE,
    view_id: str = "",
) -> ViewSupports:
    """Supports of ``masks`` (bool ``(M, H, W)``) and the visible Gaussians of one view.

    One :meth:`Contributions.backproject` call for all masks (as channels, plus a channel of
    ones for the total weights). See the module docstring for the thresholds.
    """
    _check(min_weight, min_visible)
    arr = _masks_array(masks, contributions)
    m = arr.shape[0]
    channels = np.empty((contributions.height, contributions.width, m + 1), dtype=np.float32)
    channels[..., 0] = 1.0
    if m:
        channels[..., 1:] = np.moveaxis(arr, 0, -1)
    back = contributions.backproject(torch.from_numpy(channels)).cpu().numpy().astype(np.float64)  # (N, M + 1)
    total = back[:, 0]
    visible = np.flatnonzero(total > min_visible)
    share = back[visible, 1:] / total[visible, None]  # (V, M)
    supports = []
    for i in range(m):
        keep = share[:, i] >= max(min_weight, 1e-12)
        supports.append(GaussianSupport(visible[keep], np.minimum(share[keep, i], 1.0)))
    return ViewSupports(str(view_id), tuple(supports), GaussianSupport(visible, total[visible]))


def mask_supports(
    contributions: Contributions,
    masks: np.ndarray | Sequence[np.ndarray],
    *,
    min_weight: float = MIN_WEIGHT,
    min_visible: float = MIN_VISIBLE,
) -> list[GaussianSupport]:
    """One :class:`GaussianSupport` per mask of ``masks`` (bool ``(M, H, W)`` or one ``(H, W)``):
    ``support_m(g) = sum_{p in m} w_pg / sum_p w_pg`` over the view's visible Gaussians, entries
    below ``min_weight`` dropped (module docstring)."""
    return list(view_supports(contributions, masks, min_weight=min_weight, min_visible=min_visible).supports)


def visible_gaussians(contributions: Contributions, *, min_visible: float = MIN_VISIBLE) -> GaussianSupport:
    """The Gaussians whose total weight ``sum_p w_pg`` in the view exceeds ``min_visible`` (pixels),
    with those totals as weights."""
    return view_supports(contributions, np.zeros((0, contributions.height, contributions.width), bool),
                         min_visible=min_visible).visible  # fmt: skip


def scene_supports(
    scene,
    detections: Mapping[str, ViewDetections],
    *,
    min_weight: float = MIN_WEIGHT,
    min_visible: float = MIN_VISIBLE,
    view_ids: Sequence[str] | None = None,
    progress=None,
) -> dict[str, ViewSupports]:
    """Supports of every view's masks, rendering each view's contributions from the scene's
    Gaussians and cameras (:func:`trackref3d.render.contributions`, about 0.3 s per 160x120 view
    on one core; the lists are not kept).

    Args:
        scene: a :class:`~trackref3d.scene.Scene` with Gaussians.
        detections: view id -> detections with masks; views missing here get no masks (their
            visible Gaussians are still computed).
        view_ids: the views to compute (default every view of the scene).
        progress: optional callable ``(done, total)`` after each view.
    """
    from trackref3d.render import contributions as render_contributions

    if scene.gaussians is None:
        raise ValueError(f"scene {scene.scene_id!r} has no Gaussians")
    ids = list(view_ids) if view_ids is not None else [v.view_id for v in scene.views]
    out: dict[str, ViewSupports] = {}
    with torch.no_grad():
        for i, vid in enumerate(ids):
            camera = scene.view(vid).camera
            det = detections.get(vid)
            if det is not None and det.image_size != (camera.height, camera.width):
                raise ValueError(
                    f"view {vid!r}: detections are {det.width}x{det.height}, the camera is {camera.width}x{camera.height}"
                )
            masks = _detection_masks(det, (camera.height, camera.width))
            contrib = render_contributions(scene.gaussians, camera)
            out[vid] = view_supports(contrib, masks, min_weight=min_weight, min_visible=min_visible, view_id=vid)
            if progress is not None:
                progress(i + 1, len(ids))
    return out


def _detection_masks(det: ViewDetections | None, size: tuple[int, int]) -> np.ndarray:
    if det is None or len(det) == 0:
        return np.zeros((0, *size), bool)
    if det.masks is None:
        raise ValueError(f"view {det.view_id!r}: detections have no masks (run a segmenter before tracking)")
    return det.mask_array()
