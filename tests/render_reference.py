"""Independent references for the renderer tests: random scenes and a brute-force compositor.

The brute-force compositor is deliberately naive: for every pixel, every Gaussian in front of
the camera, sorted by depth, blended one at a time with the 3DGS rule (no tiles, no culling
boxes, no cumulative products), vectorised over pixels only.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from trackref3d.scene.camera import Camera
from trackref3d.scene.gaussians import GaussianCloud


def random_cloud(
    n: int,
    *,
    seed: int,
    dtype=torch.float32,
    spread: float = 1.0,
    sh_degree: int = 3,
    log_scale=(-3.0, -1.0),
    opacity_logit=(-2.0, 4.0),
) -> GaussianCloud:
    g = torch.Generator().manual_seed(seed)

    def u(lo, hi, *shape):
        return lo + (hi - lo) * torch.rand(*shape, generator=g, dtype=dtype)

    means = u(-spread, spread, n, 3)
    quats = torch.nn.functional.normalize(torch.randn(n, 4, generator=g, dtype=dtype), dim=-1)
    log_scales = u(*log_scale, n, 3)
    logits = u(*opacity_logit, n)
    sh = 0.5 * torch.randn(n, (sh_degree + 1) ** 2, 3, generator=g, dtype=dtype)
    return GaussianCloud(means, quats, log_scales, logits, sh)


def random_camera(seed: int, *, width: int = 48, height: int = 36, distance=(2.5, 4.0)) -> Camera:
    rng = np.random.default_rng(seed)
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    eye = direction * rng.uniform(*distance)
    target = rng.normal(scale=0.2, size=3)
    up = rng.normal(size=3)
    cam = Camera.look_at(eye, target, up, width=width, height=height, fov_x_deg=float(rng.uniform(40, 70)))
    # An off-centre principal point and fx != fy exercise the full intrinsics.
    return Camera(
        cam.fx * 1.05, cam.fy * 0.95, cam.cx + rng.uniform(-3, 3), cam.cy + rng.uniform(-3, 3), width, height, cam.world_to_camera
    )


def brute_force_render(
    gaussians: GaussianCloud, camera: Camera, features: torch.Tensor | None = None, *, alpha_max: float = 0.99, background=None
):
    """(rgb (H,W,3), depth (H,W), alpha (H,W), features (H,W,D) | None), float64, the slow way."""
    from gsplat.cuda._torch_impl import _fully_fused_projection, _quat_scale_to_covar_preci, _spherical_harmonics

    d = torch.float64
    means = gaussians.means.to(d)
    covars, _ = _quat_scale_to_covar_preci(gaussians.quats.to(d), gaussians.scales.to(d), compute_preci=False)
    viewmat = torch.as_tensor(camera.world_to_camera, dtype=d)[None]
    K = torch.as_tensor(camera.K, dtype=d)[None]
    radii, means2d, depths, conics, _ = _fully_fused_projection(means, covars, viewmat, K, camera.width, camera.height)
    means2d, depths, conics = means2d[0], depths[0], conics[0]
    # Every Gaussian in front of the camera takes part (culling boxes are the renderer's business).
    front = (depths > 0.01) & torch.isfinite(means2d).all(-1)
    order = [int(i) for i in torch.argsort(depths) if front[i]]
    center = torch.as_tensor(camera.center, dtype=d)
    colors = torch.clamp_min(_spherical_harmonics(gaussians.sh_degree, means - center, gaussians.sh.to(d)) + 0.5, 0.0)
    opac = gaussians.opacities.to(d)
    columns = [colors, depths[:, None]]
    if features is not None:
        columns.append(features.reshape(len(means), -1).to(d))
    values = torch.cat(columns, 1)

    ys, xs = torch.meshgrid(torch.arange(camera.height, dtype=d), torch.arange(camera.width, dtype=d), indexing="ij")
    px, py = xs.reshape(-1) + 0.5, ys.reshape(-1) + 0.5
    T = torch.ones(len(px), dtype=d)
    done = torch.zeros(len(px), dtype=torch.bool)
    acc = torch.zeros(len(px), values.shape[1], dtype=d)
    for i in order:
        dx, dy = means2d[i, 0] - px, means2d[i, 1] - py
        a, b, c = conics[i]
        sigma = 0.5 * (a * dx * dx + c * dy * dy) + b * dx * dy
        alpha = torch.clamp(opac[i] * torch.exp(-sigma), max=alpha_max)
        live = (sigma >= 0) & (alpha >= 1.0 / 255.0) & ~done
        next_t = T * (1 - alpha)
        stop = live & (next_t <= 1e-4)
        take = live & ~stop
        acc += torch.where(take, alpha * T, 0.0)[:, None] * values[i]
        T = torch.where(take, next_t, T)
        done |= stop
    alpha_img = 1 - T
    rgb = acc[:, :3]
    if background is not None:
        rgb = rgb + T[:, None] * torch.as_tensor(background, dtype=d)
    depth = torch.where(alpha_img > 0, acc[:, 3] / alpha_img.clamp(min=1e-10), 0.0)
    h, w = camera.height, camera.width
    feats = acc[:, 4:].reshape(h, w, -1) if features is not None else None
    return rgb.reshape(h, w, 3), depth.reshape(h, w), alpha_img.reshape(h, w), feats


def orbit_cameras(
    center: np.ndarray,
    radius: float,
    n: int,
    *,
    up=(0.0, 0.0, 1.0),
    elevation_deg: float = 20.0,
    width: int = 160,
    height: int = 120,
    fov_x_deg: float = 50.0,
) -> list[Camera]:
    up = np.asarray(up, dtype=np.float64) / np.linalg.norm(up)
    a = np.cross(up, [1.0, 0.0, 0.0] if abs(up[0]) < 0.9 else [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(up, a)
    cams = []
    el = math.radians(elevation_deg)
    for k in range(n):
        az = 2 * math.pi * k / n
        eye = center + radius * (math.cos(el) * (math.cos(az) * a + math.sin(az) * b) + math.sin(el) * up)
        cams.append(Camera.look_at(eye, center, up, width=width, height=height, fov_x_deg=fov_x_deg))
    return cams
