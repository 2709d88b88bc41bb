"""The renderer's public entry points: :func:`rasterize` and :func:`contributions`."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from ..errors import ConfigError
from ..scene.camera import Camera
from ..scene.gaussians import GaussianCloud
from .cached import Contributions, weighted_sum
from .composite import ALPHA_MAX, CHUNK_LAYERS, Entries, composite, differentiable_weights
from .geometry import geometry_weights
from .gsplat_backend import gsplat_available, rasterize_gsplat
from .projection import EPS_2D, FAR_PLANE, NEAR_PLANE, Projection, camera_matrices, covariances, may_reach_image, project
from .sh import sh_to_rgb

BACKENDS = ("auto", "torch", "gsplat")
#: gsplat's tile edge in pixels (the torch compositor does not tile).
TILE_SIZE = 16


@dataclass(frozen=True)
class RenderOutput:
    """One rendered view.

    Attributes:
        rgb: (H, W, 3) colour from the SH coefficients, background blended in.
        depth: (H, W) expected camera-space depth ``sum w z / sum w`` (0 where nothing is hit).
        alpha: (H, W) accumulated opacity ``sum w = 1 - T``.
        features: (H, W, D) rendered per-Gaussian features (``(H, W)`` for (N,) input), or None.
        backend: ``"torch"`` or ``"gsplat"``.
        projection: the torch backend's projection of the cloud (None from gsplat). When the
            geometry requires grad it is in the autograd graph: its (N, 2) ``means2d`` is the
            screen-space gradient a densification strategy reads (gsplat's ``info["means2d"]``).
    """

    rgb: Tensor
    depth: Tensor
    alpha: Tensor
    features: Tensor | None
    backend: str
    projection: Projection | None = None


def project_gaussians(
    gaussians: GaussianCloud,
    camera: Camera,
    *,
    eps2d: float = EPS_2D,
    near_plane: float = NEAR_PLANE,
    far_plane: float = FAR_PLANE,
) -> Projection:
    """Screen-space means, conics, depths and radii of every Gaussian in ``camera`` (no gradients)."""
    means = gaussians.means.detach()
    viewmat, K = camera_matrices(camera, device=means.device, dtype=means.dtype)
    with torch.no_grad():
        covars = covariances(gaussians.quats.detach(), gaussians.scales.detach())
        return project(
            means, covars, viewmat, K, camera.width, camera.height, eps2d=eps2d, near_plane=near_plane, far_plane=far_plane
        )


def project_in_view(
    gaussians: GaussianCloud,
    camera: Camera,
    *,
    eps2d: float = EPS_2D,
    near_plane: float = NEAR_PLANE,
    far_plane: float = FAR_PLANE,
) -> Projection:
    """:func:`project_gaussians` for what compositing reads: the Gaussians outside the view's frustum
    (:func:`~.projection.may_reach_image`) are not projected at all and come back culled (radii 0,
    zero centres and conics, depths from their centres); the others are projected exactly as
    :func:`project_gaussians` projects them. A view that sees part of the scene skips the covariances
    and the projection of the rest."""
    means = gaussians.means.detach()
    viewmat, K = camera_matrices(camera, device=means.device, dtype=means.dtype)
    scales = gaussians.scales.detach()
    w, h = camera.width, camera.height
    with torch.no_grad():
        reach = may_reach_image(means, scales, viewmat, K, w, h, eps2d=eps2d, near_plane=near_plane, far_plane=far_plane)
        if bool(reach.all()):
            return project_gaussians(gaussians, camera, eps2d=eps2d, near_plane=near_plane, far_plane=far_plane)
        idx = torch.nonzero(reach).squeeze(1)
        covars = covariances(gaussians.quats.detach()[idx], scales[idx])
        sub = project(means[idx], covars, viewmat, K, w, h, eps2d=eps2d, near_plane=near_plane, far_plane=far_plane)
        n = len(means)
        means2d = means.new_zeros((n, 2))
        conics = means.new_zeros((n, 3))
        radii = torch.zeros((n, 2), dtype=torch.int32, device=means.device)
        depths = means @ viewmat[2, :3] + viewmat[2, 3]
        means2d[idx], conics[idx], radii[idx], depths[idx] = sub.means2d, sub.conics, sub.radii, sub.depths
        return Projection(means2d=means2d, conics=conics, depths=depths, radii=radii)


def geometry_requires_grad(gaussians: GaussianCloud) -> bool:
    """True when a render of ``gaussians`` now would build gradients for the means, scales or rotations."""
    return torch.is_grad_enabled() and any(t.requires_grad for t in (gaussians.means, gaussians.quats, gaussians.log_scales))


def _differentiable_projection(
    gaussians: GaussianCloud, camera: Camera, *, eps2d: float, near_plane: float, far_plane: float
) -> Projection:
    viewmat, K = camera_matrices(camera, device=gaussians.device, dtype=gaussians.means.dtype)
    covars = covariances(gaussians.quats, gaussians.scales)
    return project(
        gaussians.means, covars, viewmat, K, camera.width, camera.height, eps2d=eps2d, near_plane=near_plane, far_plane=far_plane
    )


def _entries(
    gaussians: GaussianCloud,
    camera: Camera,
    *,
    alpha_max: float,
    geometry: bool = False,
    chunk_layers: float = CHUNK_LAYERS,
    **projection,
) -> tuple[Entries, Projection]:
    """The view's entries and the projection they were composited from (in the graph with ``geometry``)."""
    if geometry:
        proj = _differentiable_projection(gaussians, camera, **projection)
    else:
        proj = project_in_view(gaussians, camera, **projection)
    opacities = gaussians.opacities.detach()
    return composite(proj, opacities, camera.width, camera.height, alpha_max=alpha_max, chunk_layers=chunk_layers), proj


def _pick_backend(backend: str, gaussians: GaussianCloud) -> str:
    if backend not in BACKENDS:
        raise ConfigError(f"backend={backend}", f"unknown renderer backend; choose one of {', '.join(BACKENDS)}")
    if backend == "auto":
        return "gsplat" if gaussians.device.type == "cuda" and gsplat_available() else "torch"
    if backend == "gsplat" and not gsplat_available():
        raise ConfigError(
            "backend=gsplat", "needs a CUDA device and an importable gsplat (pip install '.[gpu]'); use backend='torch'"
        )
    return backend


def rasterize(
    gaussians: GaussianCloud,
    camera: Camera,
    *,
    features: Tensor | None = None,
    sh_degree: int | None = None,
    background: Tensor | tuple[float, float, float] | None = None,
    backend: str = "auto",
    near_plane: float = NEAR_PLANE,
    far_plane: float = FAR_PLANE,
    eps2d: float = EPS_2D,
    alpha_max: float = ALPHA_MAX,
    tile_size: int = TILE_SIZE,
    chunk_layers: float = CHUNK_LAYERS,
) -> RenderOutput:
    """Render a Gaussian cloud from a camera.

    Args:
        gaussians: the cloud; its dtype and device are the render's (float64 works, for gradcheck).
        camera: pinhole camera (OpenCV axes, world-to-camera); lens distortion is ignored.
        features: optional (N,) or (N, D) per-Gaussian tensor rendered beside the colour.
        sh_degree: SH degree 0-3 for the colour; default the cloud's own degree.
        background: (3,) RGB blended with the remaining transmittance; default black.
        backend: ``"torch"`` (CPU or CUDA), ``"gsplat"`` (CUDA), or ``"auto"`` (gsplat on CUDA
            when it is importable, torch otherwise).
        near_plane, far_plane: camera-z culling bounds (world units).
        eps2d: low-pass variance added to projected covariances (px^2).
        alpha_max: clamp of a single Gaussian's alpha (3DGS: 0.99; gsplat's kernels use 0.999).
        tile_size: gsplat's tile edge in pixels (the torch backend does not tile).
        chunk_layers: the torch compositor's Gaussian-pixel evaluations per pixel in one depth chunk
            (:func:`.composite.composite`): larger means fewer, larger steps, and less skipping of
            Gaussians behind pixels already ended (what pays on deep scenes, not on a fit's
            semi-transparent start).

    Differentiable w.r.t. ``features``, the SH coefficients, the opacities (through the opacity
    logits) and, when they require grad, the geometry: means, log-scales and rotations, through the
    projection and each contribution's falloff (:mod:`.geometry`; gsplat's backend differentiates
    them itself). The torch backend's set and order of contributions is decided without gradients.
    """
    degree = gaussians.sh_degree if sh_degree is None else int(sh_degree)
    if not 0 <= degree <= gaussians.sh_degree:
        raise ConfigError(
            f"sh_degree={sh_degree}", f"must be 0-{gaussians.sh_degree} for a cloud of SH degree {gaussians.sh_degree}"
        )
    n = len(gaussians)
    if features is not None and features.shape[0] != n:
        raise ValueError(f"features has {features.shape[0]} rows, the cloud has {n} Gaussians")
    dtype, device = gaussians.means.dtype, gaussians.device
    bg = None if background is None else torch.as_tensor(background, dtype=dtype, device=device).reshape(3)
    chosen = _pick_backend(backend, gaussians)
    if chosen == "gsplat":
        flat = None if features is None else features.reshape(n, -1)
        rgb, depth, alpha, feats = rasterize_gsplat(
            gaussians,
            camera,
            features=flat,
            sh_degree=degree,
            background=bg,
            near_plane=near_plane,
            far_plane=far_plane,
            eps2d=eps2d,
            tile_size=tile_size,
        )
        if feats is not None and features is not None:  # the torch backend's shape: (H, W) + features.shape[1:]
            feats = feats.reshape((camera.height, camera.width) + tuple(features.shape[1:]))
        return RenderOutput(rgb, depth, alpha, feats, "gsplat")

    geometry = geometry_requires_grad(gaussians)
    entries, proj = _entries(
        gaussians,
        camera,
        alpha_max=alpha_max,
        geometry=geometry,
        chunk_layers=chunk_layers,
        eps2d=eps2d,
        near_plane=near_plane,
        far_plane=far_plane,
    )
    opacities = gaussians.opacities
    if geometry:
        weights = geometry_weights(entries, proj, opacities, alpha_max=alpha_max)
    elif opacities.requires_grad and torch.is_grad_enabled():
        weights = differentiable_weights(entries, opacities, alpha_max=alpha_max)
    else:
        weights = entries.weights
    center = torch.as_tensor(camera.center, dtype=dtype, device=device)
    means = gaussians.means if geometry else gaussians.means.detach()
    columns = [
        sh_to_rgb(gaussians.sh, means - center, degree),
        proj.depths[:, None],
        torch.ones_like(proj.depths)[:, None],
    ]
    if features is not None:
        columns.append(features.reshape(n, -1).to(dtype))
    out = weighted_sum(entries.offsets, entries.ids, weights, torch.cat(columns, dim=1), n)
    h, w = camera.height, camera.width
    alpha = out[:, 4]
    rgb = out[:, :3]
    if bg is not None:
        rgb = rgb + (1.0 - alpha)[:, None] * bg
    depth = torch.where(alpha > 0, out[:, 3] / alpha.clamp(min=1e-10), torch.zeros_like(alpha))
    feats = None
    if features is not None:
        feats = out[:, 5:].reshape((h, w) + tuple(features.shape[1:]))
    return RenderOutput(rgb.reshape(h, w, 3), depth.reshape(h, w), alpha.reshape(h, w), feats, "torch", proj)


def contributions(
    gaussians: GaussianCloud,
    camera: Camera,
    *,
    k: int | None = None,
    near_plane: float = NEAR_PLANE,
    far_plane: float = FAR_PLANE,
    eps2d: float = EPS_2D,
    alpha_max: float = ALPHA_MAX,
) -> Contributions:
    """Every pixel's contributors (ids and weights ``alpha * T``, front to back) for ``camera``.

    ``k=None`` keeps the complete lists (CSR, ended by the compositing rule, T <= 1e-4);
    ``k`` keeps each pixel's ``k`` largest weights and records the dropped weight. Always
    computed by the torch compositor, on the cloud's device.
    """
    entries, _ = _entries(gaussians, camera, alpha_max=alpha_max, eps2d=eps2d, near_plane=near_plane, far_plane=far_plane)
    return Contributions.from_entries(entries, len(gaussians), k=k)
