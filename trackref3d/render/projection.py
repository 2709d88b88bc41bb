"""EWA projection of 3D Gaussians into a pinhole camera.

The math follows the 3DGS paper (Kerbl et al. 2023, eq. 5) and matches gsplat's pure-torch
reference ``gsplat.cuda._torch_impl._fully_fused_projection`` term for term (the tests hold
it to 1e-5): the Jacobian of the perspective map is evaluated at the centre clamped to 1.3x
the field of view (so Gaussians far outside the image do not blow up), a 0.3 px^2 low-pass
is added to the 2D covariance, and each Gaussian's screen extent is a 3.33-sigma box per
axis (3 sigma plus the margin at which an opaque Gaussian falls below alpha 1/255).

Lens distortion is not modelled: distorted cameras are rendered with their pinhole part.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from ..scene.camera import Camera

#: Variance (px^2) added to every projected covariance: the EWA low-pass filter of 3DGS.
EPS_2D = 0.3
#: Gaussians whose centre is nearer than this (camera z, world units) are culled.
NEAR_PLANE = 0.01
FAR_PLANE = 1e10
#: Half extent of a Gaussian's screen box, in standard deviations per axis (gsplat's value).
EXTENT_SIGMAS = 3.33


@dataclass(frozen=True)
class Projection:
    """Per-Gaussian screen-space quantities of one view.

    Attributes:
        means2d: (N, 2) projected centres, pixels (pixel centres at ``x + 0.5``).
        conics: (N, 3) ``(a, b, c)`` of the inverse 2D covariance: the Gaussian's exponent at
            offset ``(dx, dy)`` is ``-(0.5 * (a dx^2 + c dy^2) + b dx dy)``.
        depths: (N,) camera-space z (world units).
        radii: (N, 2) int32 half extents in pixels of the 3.33-sigma box; ``0`` where the
            Gaussian is culled (behind the near plane, degenerate, or off-screen).
    """

    means2d: Tensor
    conics: Tensor
    depths: Tensor
    radii: Tensor

    @property
    def visible(self) -> Tensor:
        """(N,) bool: not culled."""
        return (self.radii > 0).all(dim=-1)

    def cov2d_diagonal(self) -> Tensor:
        """(N, 2) the 2D covariance's variances (px^2), recovered from the conic."""
        a, b, c = self.conics.unbind(-1)
        det = (a * c - b * b).clamp(min=1e-30)
        return torch.stack([c / det, a / det], dim=-1)


def camera_matrices(camera: Camera, *, device=None, dtype=torch.float32) -> tuple[Tensor, Tensor]:
    """``(viewmat, K)``: (4, 4) world-to-camera (OpenCV axes) and (3, 3) intrinsics as tensors."""
    # A copy: a camera that came through Ray's object store holds a read-only array.
    viewmat = torch.tensor(np.array(camera.world_to_camera), dtype=dtype, device=device)
    K = torch.as_tensor(camera.K, dtype=dtype, device=device)
    return viewmat, K


def quat_to_rotmat(quats: Tensor) -> Tensor:
    """(N, 4) quaternions ``(w, x, y, z)`` (normalised here) -> (N, 3, 3) rotation matrices."""
    w, x, y, z = torch.nn.functional.normalize(quats, dim=-1).unbind(-1)
    return torch.stack(
        [
            1 - 2 * (y * y + z * z),
            2 * (x * y - w * z),
            2 * (x * z + w * y),
            2 * (x * y + w * z),
            1 - 2 * (x * x + z * z),
            2 * (y * z - w * x),
            2 * (x * z - w * y),
            2 * (y * z + w * x),
            1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    ).reshape(quats.shape[:-1] + (3, 3))


def covariances(quats: Tensor, scales: Tensor) -> Tensor:
    """(N, 3, 3) world covariances ``R diag(s^2) R^T`` from (N, 4) quaternions and (N, 3) std devs."""
    m = quat_to_rotmat(quats) * scales[..., None, :]
    return m @ m.transpose(-1, -2)


def project(
    means: Tensor,
    covars: Tensor,
    viewmat: Tensor,
    K: Tensor,
    width: int,
    height: int,
    *,
    eps2d: float = EPS_2D,
    near_plane: float = NEAR_PLANE,
    far_plane: float = FAR_PLANE,
) -> Projection:
    """Project (N, 3) means and (N, 3, 3) covariances through one pinhole camera.

    ``viewmat`` is the (4, 4) world-to-camera transform (OpenCV axes), ``K`` the (3, 3)
    intrinsics in pixels; the result is differentiable but the renderer does not need it to be.
    """
    r, t = viewmat[:3, :3], viewmat[:3, 3]
    means_c = means @ r.T + t
    covars_c = r @ covars @ r.T
    tx, ty, tz = means_c.unbind(-1)
    in_depth = (tz > near_plane) & (tz < far_plane)
    # Culled Gaussians still flow through the arithmetic; a safe z keeps it finite.
    tz = torch.where(in_depth, tz, torch.ones_like(tz))

    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    tan_fovx, tan_fovy = 0.5 * width / fx, 0.5 * height / fy
    lim_x_pos, lim_x_neg = (width - cx) / fx + 0.3 * tan_fovx, cx / fx + 0.3 * tan_fovx
    lim_y_pos, lim_y_neg = (height - cy) / fy + 0.3 * tan_fovy, cy / fy + 0.3 * tan_fovy
    jx = tz * torch.clamp(tx / tz, min=-lim_x_neg, max=lim_x_pos)
    jy = tz * torch.clamp(ty / tz, min=-lim_y_neg, max=lim_y_pos)
    zero = torch.zeros_like(tz)
    J = torch.stack([fx / tz, zero, -fx * jx / tz**2, zero, fy / tz, -fy * jy / tz**2], dim=-1).reshape(-1, 2, 3)
    cov2d = J @ covars_c @ J.transpose(-1, -2) + eps2d * torch.eye(2, dtype=means.dtype, device=means.device)

    means2d = torch.stack([fx * tx / tz + cx, fy * ty / tz + cy], dim=-1)
    det = (cov2d[:, 0, 0] * cov2d[:, 1, 1] - cov2d[:, 0, 1] * cov2d[:, 1, 0]).clamp(min=1e-10)
    conics = torch.stack([cov2d[:, 1, 1] / det, -(cov2d[:, 0, 1] + cov2d[:, 1, 0]) / 2.0 / det, cov2d[:, 0, 0] / det], dim=-1)

    radius = torch.ceil(EXTENT_SIGMAS * torch.sqrt(torch.stack([cov2d[:, 0, 0], cov2d[:, 1, 1]], dim=-1).clamp(min=0)))
    keep = (
        in_depth
        & (means2d[:, 0] + radius[:, 0] > 0)
        & (means2d[:, 0] - radius[:, 0] < width)
        & (means2d[:, 1] + radius[:, 1] > 0)
        & (means2d[:, 1] - radius[:, 1] < height)
    )
    radii = torch.where(keep[:, None], radius, torch.zeros_like(radius)).to(torch.int32)
    return Projection(means2d=means2d, conics=conics, depths=means_c[:, 2], radii=radii)


def may_reach_image(
    means: Tensor,
    scales: Tensor,
    viewmat: Tensor,
    K: Tensor,
    width: int,
    height: int,
    *,
    eps2d: float = EPS_2D,
    near_plane: float = NEAR_PLANE,
    far_plane: float = FAR_PLANE,
) -> Tensor:
    """(N,) bool: False only for Gaussians that :func:`project` is sure to cull (outside the view's
    frustum), from their centres and largest scale alone, without their covariances.

    :func:`project`'s screen box has half extent ``3.33 sqrt(cov2d_xx)`` (and ``_yy``) with
    ``cov2d_xx = j0 C j0^T + eps2d``, where ``j0 = (fx / z) (1, 0, -u)`` is the Jacobian's first row
    (``u``: the clamped ``x / z``) and ``C`` the camera-space covariance, whose largest eigenvalue
    is the largest squared scale ``s^2``: so ``cov2d_xx <= (fx / z)^2 (1 + u^2) s^2 + eps2d``.
    Computed in the means' dtype, with a margin of 2 px plus 1e-3 relative on the box and 1e-3
    relative on the depth bounds: far above the rounding of either side in float32, so :func:`project`
    never keeps a Gaussian this drops. ``near_plane <= 0`` keeps every Gaussian.
    """
    n = means.shape[0]
    if near_plane <= 0 or n == 0:
        return torch.ones(n, dtype=torch.bool, device=means.device)
    v, k = viewmat.detach().to(means.dtype), K.detach().to(means.dtype)
    tx, ty, tz = (means.detach() @ v[:3, :3].T + v[:3, 3]).unbind(-1)
    in_depth = (tz > near_plane * (1.0 - 1e-3)) & (tz < far_plane * (1.0 + 1e-3))
    inv_z = 1.0 / torch.where(in_depth, tz, torch.ones_like(tz))
    fx, fy, cx, cy = k[0, 0], k[1, 1], k[0, 2], k[1, 2]
    tan_fovx, tan_fovy = 0.5 * width / fx, 0.5 * height / fy
    ux = torch.clamp(tx * inv_z, min=-(cx / fx + 0.3 * tan_fovx), max=(width - cx) / fx + 0.3 * tan_fovx)
    uy = torch.clamp(ty * inv_z, min=-(cy / fy + 0.3 * tan_fovy), max=(height - cy) / fy + 0.3 * tan_fovy)
    s2 = (scales.detach().amax(dim=-1) * inv_z) ** 2
    grow = EXTENT_SIGMAS * (1.0 + 1e-3)
    rx = grow * torch.sqrt(fx * fx * (1 + ux * ux) * s2 + eps2d) + 2.0
    ry = grow * torch.sqrt(fy * fy * (1 + uy * uy) * s2 + eps2d) + 2.0
    mx, my = fx * tx * inv_z + cx, fy * ty * inv_z + cy
    # NaN scales compare False: project() culls those too (its comparisons with NaN are False).
    return in_depth & (mx + rx > 0) & (mx - rx < width) & (my + ry > 0) & (my - ry < height)
