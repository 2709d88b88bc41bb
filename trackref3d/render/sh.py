"""Real spherical harmonics up to degree 3, in the basis and sign convention of 3DGS.

Colour of a Gaussian seen along unit direction ``d`` (from the camera centre to the
Gaussian) is ``max(0, 0.5 + sum_k Y_k(d) c_k)``, as in the INRIA renderer and gsplat.
"""

from __future__ import annotations

import torch
from torch import Tensor

C0 = 0.28209479177387814
C1 = 0.4886025119029199
C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792, 0.5462742152960396)
C3 = (
    -0.5900435899266435,
    2.890611442640554,
    -0.4570457994644658,
    0.3731763325901154,
    -0.4570457994644658,
    1.445305721320277,
    -0.5900435899266435,
)


def sh_basis(degree: int, dirs: Tensor) -> Tensor:
    """(..., (degree + 1)^2) basis values at (..., 3) directions (normalised here)."""
    if not 0 <= degree <= 3:
        raise ValueError(f"SH degree must be 0-3, got {degree}")
    d = torch.nn.functional.normalize(dirs, dim=-1)
    x, y, z = d.unbind(-1)
    out = [torch.full_like(x, C0)]
    if degree >= 1:
        out += [-C1 * y, C1 * z, -C1 * x]
    if degree >= 2:
        xx, yy, zz = x * x, y * y, z * z
        out += [C2[0] * x * y, C2[1] * y * z, C2[2] * (2 * zz - xx - yy), C2[3] * x * z, C2[4] * (xx - yy)]
    if degree >= 3:
        out += [
            C3[0] * y * (3 * xx - yy),
            C3[1] * x * y * z,
            C3[2] * y * (4 * zz - xx - yy),
            C3[3] * z * (2 * zz - 3 * xx - 3 * yy),
            C3[4] * x * (4 * zz - xx - yy),
            C3[5] * z * (xx - yy),
            C3[6] * x * (xx - 3 * yy),
        ]
    return torch.stack(out, dim=-1)


def sh_to_rgb(sh: Tensor, dirs: Tensor, degree: int) -> Tensor:
    """(N, 3) colours from (N, K, 3) coefficients seen along (N, 3) directions.

    Uses the first ``(degree + 1)^2`` coefficients; differentiable w.r.t. ``sh``.
    """
    k = (degree + 1) ** 2
    if sh.shape[1] < k:
        raise ValueError(f"SH degree {degree} needs {k} coefficients per channel, the cloud has {sh.shape[1]}")
    basis = sh_basis(degree, dirs).to(sh.dtype)  # (N, k)
    return torch.clamp_min(torch.einsum("nk,nkc->nc", basis, sh[:, :k]) + 0.5, 0.0)
