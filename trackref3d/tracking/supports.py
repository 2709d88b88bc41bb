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

**Working resolution.** :func:`scene_supports` with ``support_size=S`` computes each view for its
camera scaled to a long side of ``S`` pixels (:meth:`~trackref3d.scene.Camera.fit`; views already
that small are unchanged) with the masks reduced by :func:`area_resample` to fractional coverages
``c_p`` in [0, 1]: ``support_m(g) = sum_p c_p w_pg / sum_p w_pg`` at that resolution. Rendering cost
and the contribution lists shrink with the pixel count; the shares change only at mask boundaries.
``W_g`` and ``min_visible`` are then in working-resolution pixels: the ratio's noise depends on the
weight in the rendered pixels (counting a working pixel as the full-resolution area it covers makes
fainter Gaussians visible, and cut SynthRef seed 0's IDF1 at 160x120 -> 80x60 from 0.983 to 0.944).

**Two ways to compute** ``sum_p w_pg v_p`` (``method``):

- ``"csr"``: :func:`trackref3d.render.contributions` builds the view's lists, then
  :meth:`~trackref3d.render.Contributions.backproject` (the torch compositor, CPU or CUDA).
- ``"render"``: the same sums as a gradient. With per-Gaussian features ``F`` (N, C) and the rendered
  feature image ``F_p = sum_g w_pg F_g``, ``d/dF_g (sum_p v_p . F_p) = sum_p w_pg v_p``: one feature
  render of the ``M + 1`` channels (ones, then the masks) and one backward pass give the numerators
  and the denominator of every mask of the view (:func:`render_backproject`), through
  :func:`trackref3d.render.rasterize` (gsplat on CUDA, the torch backend elsewhere), no lists kept.
  gsplat clamps a Gaussian's alpha at 0.999, the torch backend at 0.99: behind a nearly opaque
  Gaussian the transmittance left is 0.001 instead of 0.01, so under gsplat hidden Gaussians have
  about ten times less total weight (more of them fall under ``min_visible``) and the front one
  slightly more; the shares of the Gaussians seen in front change little.
- ``"auto"``: ``"render"`` on gsplat when it is available (a CUDA device and an importable gsplat;
  the Gaussians are copied to the GPU once per scene), else ``"csr"``.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from trackref3d.perception.records import ViewDetections
from trackref3d.render import Contributions
from trackref3d.scene.resample import area_resample
from trackref3d.tracking.records import GaussianSupport

MIN_WEIGHT = 0.05
MIN_VISIBLE = 0.05
METHODS = ("auto", "csr", "render")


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


def _masks_array(masks: np.ndarray | Sequence[np.ndarray], height: int, width: int) -> np.ndarray:
    """(M, H, W) float32 coverages in [0, 1] of bool masks or fractional ones (:func:`area_resample`)."""
    arr = np.asarray(masks) if len(masks) else np.zeros((0, height, width), np.float32)
    if arr.ndim == 2:
        arr = arr[None]
    if arr.ndim != 3 or arr.shape[1:] != (height, width):
        raise ValueError(f"masks have shape {arr.shape}; expected (M, {height}, {width}) for this view")
    if arr.dtype.kind in "biu":  # bool or integer: a pixel is in the mask or not
        arr = arr.astype(bool, copy=False)
    else:
        arr = arr.astype(np.float32, copy=False)
        if arr.size and not (np.isfinite(arr).all() and arr.min() >= 0.0 and arr.max() <= 1.0):
            raise ValueError("fractional masks must hold coverages in [0, 1]")
    return arr


def _channels(arr: np.ndarray) -> torch.Tensor:
    """(H, W, M + 1) float32 pixel values: ones (the total weights), then the masks."""
    m, h, w = arr.shape
    channels = np.empty((h, w, m + 1), dtype=np.float32)
    channels[..., 0] = 1.0
    if m:
        channels[..., 1:] = np.moveaxis(arr, 0, -1)
    return torch.from_numpy(channels)


def _from_backprojection(back: np.ndarray, *, min_weight: float, min_visible: float, view_id: str) -> ViewSupports:
    """:class:`ViewSupports` from ``back`` (N, M + 1) float64: each Gaussian's total weight, then its
    weight inside each mask (pixels)."""
    total = back[:, 0]
    visible = np.flatnonzero(total > min_visible)
    share = back[visible, 1:] / total[visible, None]  # (V, M)
    supports = []
    for i in range(back.shape[1] - 1):
        keep = share[:, i] >= max(min_weight, 1e-12)
        supports.append(GaussianSupport(visible[keep], np.minimum(share[keep, i], 1.0)))
    return ViewSupports(str(view_id), tuple(supports), GaussianSupport(visible, total[visible]))


def view_supports(
    contributions: Contributions,
    masks: np.ndarray | Sequence[np.ndarray],
    *,
    min_weight: float = MIN_WEIGHT,
    min_visible: float = MIN_VISIBLE,
    view_id: str = "",
) -> ViewSupports:
    """Supports of ``masks`` (bool ``(M, H, W)``, or float coverages in [0, 1]) and the visible
    Gaussians of one view.

    One :meth:`Contributions.backproject` call for all masks (as channels, plus a channel of
    ones for the total weights). See the module docstring for the thresholds.
    """
    _check(min_weight, min_visible)
    arr = _masks_array(masks, contributions.height, contributions.width)
    back = contributions.backproject(_channels(arr)).cpu().numpy().astype(np.float64)  # (N, M + 1)
    return _from_backprojection(back, min_weight=min_weight, min_visible=min_visible, view_id=view_id)


def render_backproject(gaussians, camera, pixel_values: torch.Tensor, *, backend: str = "auto") -> torch.Tensor:
    """(N, C) ``sum_p w_pg v_p`` of (H, W, C) ``pixel_values`` for ``camera`` (H x W), as the gradient
    of ``sum_p v_p . F_p`` with respect to per-Gaussian features ``F`` (N, C) at 0, where
    ``F_p = sum_g w_pg F_g`` is rendered by :func:`trackref3d.render.rasterize` with ``backend``
    (module docstring). Float32 on the Gaussians' device."""
    from trackref3d.render import rasterize
    from trackref3d.scene import GaussianCloud

    h, w = camera.height, camera.width
    if tuple(pixel_values.shape[:2]) != (h, w) or pixel_values.ndim != 3:
        raise ValueError(f"pixel_values has shape {tuple(pixel_values.shape)}; expected ({h}, {w}, C)")
    # geometry and opacities are constants here: only the features carry a gradient
    cloud = GaussianCloud(
        *(t.detach() for t in (gaussians.means, gaussians.quats, gaussians.log_scales, gaussians.opacity_logits, gaussians.sh))
    )
    features = torch.zeros(len(cloud), pixel_values.shape[2], dtype=torch.float32, device=cloud.device, requires_grad=True)
    with torch.enable_grad():
        rendered = rasterize(cloud, camera, features=features, backend=backend).features  # (H, W, C)
        if rendered is None:
            raise RuntimeError(f"rasterize (backend {backend!r}) rendered no features though it was given some")
        (rendered * pixel_values.to(device=rendered.device, dtype=rendered.dtype)).sum().backward()
    if features.grad is None:
        raise RuntimeError(f"rasterize (backend {backend!r}) gave no gradient with respect to the features")
    return features.grad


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
    return view_supports(
        contributions, np.zeros((0, contributions.height, contributions.width), bool), min_visible=min_visible
    ).visible


def support_method(method: str) -> str:
    """``"csr"`` or ``"render"`` for ``method`` (``auto``: ``render`` where gsplat can render, module docstring)."""
    if method not in METHODS:
        raise ValueError(f"unknown supports method {method!r}; choose one of {', '.join(METHODS)}")
    if method != "auto":
        return method
    from trackref3d.render.gsplat_backend import gsplat_available

    return "render" if gsplat_available() else "csr"


def camera_supports(
    gaussians,
    camera,
    masks: np.ndarray | Sequence[np.ndarray],
    *,
    support_size: int | None = None,
    method: str = "csr",
    backend: str = "auto",
    min_weight: float = MIN_WEIGHT,
    min_visible: float = MIN_VISIBLE,
    view_id: str = "",
) -> ViewSupports:
    """Supports of one camera's ``masks`` (bool ``(M, H, W)`` at the camera's size) rendered from
    ``gaussians``, at the working resolution ``support_size`` (long side; None: full), by ``method``
    ``"csr"`` or ``"render"`` (module docstring). :func:`scene_supports` calls it per view."""
    from trackref3d.render import contributions as render_contributions

    work = camera if support_size is None else camera.fit(support_size)
    if work is not camera:
        masks = area_resample(np.asarray(masks), (work.height, work.width))
    arr = _masks_array(masks, work.height, work.width)
    if method == "csr":
        back = render_contributions(gaussians, work).backproject(_channels(arr))
    else:
        back = render_backproject(gaussians, work, _channels(arr), backend=backend)
    return _from_backprojection(
        back.cpu().numpy().astype(np.float64), min_weight=min_weight, min_visible=min_visible, view_id=view_id
    )


def scene_supports(
    scene,
    detections: Mapping[str, ViewDetections],
    *,
    min_weight: float = MIN_WEIGHT,
    min_visible: float = MIN_VISIBLE,
    view_ids: Sequence[str] | None = None,
    support_size: int | None = None,
    method: str = "auto",
    backend: str = "auto",
    progress=None,
) -> dict[str, ViewSupports]:
    """Supports of every view's masks, computed from the scene's Gaussians and cameras one view at
    a time (``method="csr"``: :func:`trackref3d.render.contributions`, about 0.3 s per 160x120 view on
    one core, the lists dropped after the view; ``"render"``: :func:`render_backproject`).
    All of them at once: :func:`iter_scene_supports` gives them a view at a time.

    Args:
        scene: a :class:`~trackref3d.scene.Scene` with Gaussians.
        detections: view id -> detections with masks at the camera's size; views missing here get
            no masks (their visible Gaussians are still computed).
        view_ids: the views to compute (default every view of the scene).
        support_size: working resolution, the long side in pixels: each view at its camera scaled
            down to it (never up) with the masks area-resampled (module docstring); None: full resolution.
        method: ``"auto"``, ``"csr"`` or ``"render"`` (module docstring).
        backend: the renderer backend of ``method="render"`` (``auto``, ``torch``, ``gsplat``).
        progress: optional callable ``(done, total)`` after each view.
    """
    return {
        s.view_id: s
        for s in iter_scene_supports(
            scene,
            detections,
            min_weight=min_weight,
            min_visible=min_visible,
            view_ids=view_ids,
            support_size=support_size,
            method=method,
            backend=backend,
            progress=progress,
        )
    }


def iter_scene_supports(
    scene,
    detections: Mapping[str, ViewDetections],
    *,
    min_weight: float = MIN_WEIGHT,
    min_visible: float = MIN_VISIBLE,
    view_ids: Sequence[str] | None = None,
    support_size: int | None = None,
    method: str = "auto",
    backend: str = "auto",
    progress=None,
) -> Iterator[ViewSupports]:
    """:func:`scene_supports` as a stream: each view's :class:`ViewSupports` in the order of
    ``view_ids``, computed when the consumer asks for it, so a consumer that keeps none holds one
    view's supports at a time (a 960x720 view of a 1.1M-Gaussian scene at 320 px: about 5 MB)."""
    if scene.gaussians is None:
        raise ValueError(f"scene {scene.scene_id!r} has no Gaussians")
    if support_size is not None and (isinstance(support_size, bool) or not isinstance(support_size, int) or support_size < 1):
        raise ValueError(f"support_size must be a positive number of pixels or None, got {support_size!r}")
    _check(min_weight, min_visible)
    chosen = support_method(method)
    gaussians = scene.gaussians
    if method == "auto" and chosen == "render" and gaussians.device.type != "cuda":
        gaussians = gaussians.to("cuda")  # once per scene: gsplat renders CUDA tensors only
    ids = list(view_ids) if view_ids is not None else [v.view_id for v in scene.views]
    for i, vid in enumerate(ids):
        camera = scene.view(vid).camera
        det = detections.get(vid)
        if det is not None and det.image_size != (camera.height, camera.width):
            raise ValueError(
                f"view {vid!r}: detections are {det.width}x{det.height}, the camera is {camera.width}x{camera.height}"
            )
        masks = _detection_masks(det, (camera.height, camera.width))
        with torch.no_grad():
            out = camera_supports(
                gaussians,
                camera,
                masks,
                support_size=support_size,
                method=chosen,
                backend=backend,
                min_weight=min_weight,
                min_visible=min_visible,
                view_id=vid,
            )
        if progress is not None:
            progress(i + 1, len(ids))
        yield out


def _detection_masks(det: ViewDetections | None, size: tuple[int, int]) -> np.ndarray:
    if det is None or len(det) == 0:
        return np.zeros((0, *size), bool)
    if det.masks is None:
        raise ValueError(f"view {det.view_id!r}: detections have no masks (run a segmenter before tracking)")
    return det.mask_array()
