"""The initial model of a fit: points where the cameras look, coloured from the images.

A capture without a point cloud (LLFF, transforms.json, a COLMAP model without points) gives
nothing to start from but its cameras, so the initial Gaussians are drawn uniformly in a ball
around the point the cameras look at (the least-squares point nearest to every optical axis),
of the radius the median camera sees at that distance. A candidate is kept when it projects into
the image of at least half of the views; with foreground masks it must also fall on the
foreground of nearly every view that sees it (a visual hull). Each kept point takes the mean
colour of the pixels it projects to, and the scale and opacity rule of gsplat's trainer: the
mean distance to its three nearest neighbours, opacity 0.1, a random rotation.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor

from trackref3d.scene.camera import Camera
from trackref3d.scene.gaussians import SH_C0, GaussianCloud

from .views import FitView

#: Share of the views that see a point (in their image) for the point to be kept.
MIN_SEEN = 0.5
#: With masks: share of those views whose foreground it must fall on (a margin for the silhouettes'
#: rounding at the working resolution).
MIN_FOREGROUND = 0.9
INIT_OPACITY = 0.1
#: Rounds of candidate draws before the init settles for fewer points than asked.
MAX_ROUNDS = 20


def look_at_point(cameras: list[Camera]) -> np.ndarray:
    """(3,) the point nearest (least squares) to every camera's optical axis; the cameras' mean
    centre when the axes are (nearly) parallel."""
    centers = np.stack([c.center for c in cameras])
    a = np.zeros((3, 3))
    b = np.zeros(3)
    for c in cameras:
        d = c.forward / np.linalg.norm(c.forward)
        p = np.eye(3) - np.outer(d, d)
        a += p
        b += p @ c.center
    if np.linalg.cond(a) > 1e6:
        return centers.mean(axis=0)
    return np.linalg.solve(a, b)


def scene_scale(cameras: list[Camera]) -> float:
    """gsplat's trainer's scene scale: 1.1 x the largest distance of a camera from their mean centre."""
    centers = np.stack([c.center for c in cameras])
    return 1.1 * float(np.linalg.norm(centers - centers.mean(axis=0), axis=1).max()) or 1.0


def _project(points: Tensor, camera: Camera) -> tuple[Tensor, Tensor, Tensor]:
    """Pixel columns, rows (int64) and whether each (M, 3) point is in front and inside the image."""
    w2c = torch.as_tensor(camera.world_to_camera, dtype=torch.float64)
    cam = points @ w2c[:3, :3].T + w2c[:3, 3]
    z = cam[:, 2]
    safe = torch.where(z > 1e-6, z, torch.ones_like(z))
    u = camera.fx * cam[:, 0] / safe + camera.cx
    v = camera.fy * cam[:, 1] / safe + camera.cy
    inside = (z > 1e-6) & (u >= 0) & (u < camera.width) & (v >= 0) & (v < camera.height)
    col = u.clamp(0, camera.width - 1).long()
    row = v.clamp(0, camera.height - 1).long()
    return col, row, inside


def _carve(points: Tensor, views: list[FitView], use_masks: bool) -> tuple[Tensor, Tensor]:
    """(keep (M,) bool, colours (M, 3)) of candidate points."""
    seen = torch.zeros(len(points))
    foreground = torch.zeros(len(points))
    masked = torch.zeros(len(points))
    colour = torch.zeros(len(points), 3, dtype=torch.float64)
    for view in views:
        col, row, inside = _project(points, view.camera)
        seen += inside
        colour += torch.where(inside[:, None], view.image[row, col].double(), 0.0)
        if use_masks and view.mask is not None:
            masked += inside
            foreground += inside & (view.mask[row, col] >= 0.5)
    keep = seen >= MIN_SEEN * len(views)
    if use_masks:
        keep &= foreground >= MIN_FOREGROUND * masked
    return keep, (colour / seen.clamp(min=1)[:, None]).float()


def _knn_mean_distance(points: Tensor, k: int = 3, chunk: int = 2048) -> Tensor:
    """(M,) mean distance of every point to its ``k`` nearest others (1 for a lone point)."""
    if len(points) <= 1:
        return torch.ones(len(points))
    k = min(k, len(points) - 1)
    out = []
    for part in torch.split(points, chunk):
        d = torch.cdist(part, points)
        out.append(d.topk(k + 1, largest=False).values[:, 1:].mean(dim=1))
    return torch.cat(out)


def initial_cloud(
    views: list[FitView], n: int, *, sh_degree: int, use_masks: bool, seed: int, scale: float = 1.0
) -> GaussianCloud:
    """``n`` initial Gaussians (fewer when the carving keeps fewer in :data:`MAX_ROUNDS` draws) of SH
    degree ``sh_degree`` for the training ``views`` (see the module docstring); ``scale`` multiplies
    the nearest-neighbour scales."""
    cameras = [v.camera for v in views]
    centre = torch.as_tensor(look_at_point(cameras))
    distances = [float(np.linalg.norm(c.center - centre.numpy())) for c in cameras]
    distance = float(np.median(distances))
    half_fov = min(math.atan(0.5 * c.width / c.fx) for c in cameras)
    radius = distance * math.tan(half_fov)
    g = torch.Generator().manual_seed(seed)
    with_masks = use_masks and any(v.mask is not None for v in views)
    kept_points: list[Tensor] = []
    kept_colours: list[Tensor] = []
    total = 0
    for _ in range(MAX_ROUNDS):
        direction = torch.nn.functional.normalize(torch.randn(4 * n, 3, generator=g, dtype=torch.float64), dim=1)
        r = radius * torch.rand(4 * n, 1, generator=g, dtype=torch.float64) ** (1 / 3)
        candidates = centre + direction * r
        keep, colours = _carve(candidates, views, with_masks)
        kept_points.append(candidates[keep])
        kept_colours.append(colours[keep])
        total += int(keep.sum())
        if total >= n:
            break
    points = torch.cat(kept_points)[:n]
    colours = torch.cat(kept_colours)[:n]
    if len(points) == 0:  # nothing survived the carving (masks that disagree with the poses): the ball itself
        points = centre + radius * torch.nn.functional.normalize(torch.randn(n, 3, generator=g, dtype=torch.float64), dim=1)
        colours = torch.full((n, 3), 0.5)
    points = points.float()
    log_scales = torch.log(scale * _knn_mean_distance(points).clamp(min=1e-7))[:, None].repeat(1, 3)
    quats = torch.nn.functional.normalize(torch.rand(len(points), 4, generator=g), dim=1)
    logits = torch.full((len(points),), math.log(INIT_OPACITY / (1 - INIT_OPACITY)))
    sh = torch.zeros(len(points), (sh_degree + 1) ** 2, 3)
    sh[:, 0] = (colours - 0.5) / SH_C0
    return GaussianCloud(points, quats, log_scales, logits, sh)
