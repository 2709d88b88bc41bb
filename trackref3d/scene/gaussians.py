"""The frozen 3D Gaussian Splatting model of a scene."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import torch

#: Zeroth-order real spherical harmonic, Y_0^0 = 1 / (2 sqrt(pi)); colour = 0.5 + C0 * sh_dc.
SH_C0 = 0.28209479177387814
#: 3DGS (and gsplat's renderers) use spherical harmonics up to degree 3: 16 coefficients.
MAX_SH_DEGREE = 3


def sh_degree_from_coefficients(n_coeffs: int) -> int:
    """Degree ``d`` with ``(d + 1)^2 == n_coeffs``; raises ValueError for other counts."""
    for d in range(0, MAX_SH_DEGREE + 1):
        if (d + 1) ** 2 == n_coeffs:
            return d
    raise ValueError(f"{n_coeffs} SH coefficients per channel is not (d+1)^2 for any degree 0-{MAX_SH_DEGREE}")


@dataclass
class GaussianCloud:
    """N anisotropic Gaussians, all tensors float32 on one device.

    Attributes:
        means: (N, 3) centres, world coordinates.
        quats: (N, 4) rotations as unit quaternions ``(w, x, y, z)``.
        log_scales: (N, 3) natural log of the per-axis standard deviations (world units).
        opacity_logits: (N,) pre-sigmoid opacities (may be large, e.g. 400: use
            :attr:`opacities`, which is overflow-safe).
        sh: (N, K, 3) spherical-harmonic colour coefficients, ``K = (degree + 1)^2`` with
            ``sh[:, 0]`` the DC term; RGB in the last axis.
    """

    means: torch.Tensor
    quats: torch.Tensor
    log_scales: torch.Tensor
    opacity_logits: torch.Tensor
    sh: torch.Tensor

    def __post_init__(self) -> None:
        n = self.means.shape[0]
        expected = {
            "means": (n, 3),
            "quats": (n, 4),
            "log_scales": (n, 3),
            "opacity_logits": (n,),
        }
        for name, shape in expected.items():
            t = getattr(self, name)
            if tuple(t.shape) != shape:
                raise ValueError(f"GaussianCloud.{name} has shape {tuple(t.shape)}, expected {shape}")
        if self.sh.ndim != 3 or self.sh.shape[0] != n or self.sh.shape[2] != 3:
            raise ValueError(f"GaussianCloud.sh has shape {tuple(self.sh.shape)}, expected (N, K, 3)")
        sh_degree_from_coefficients(self.sh.shape[1])

    # ---- derived
    def __len__(self) -> int:
        return int(self.means.shape[0])

    @property
    def num_gaussians(self) -> int:
        return len(self)

    @property
    def sh_degree(self) -> int:
        return sh_degree_from_coefficients(self.sh.shape[1])

    @property
    def opacities(self) -> torch.Tensor:
        """(N,) opacities in [0, 1]; ``torch.sigmoid`` does not overflow for logits like 400."""
        return torch.sigmoid(self.opacity_logits)

    @property
    def scales(self) -> torch.Tensor:
        """(N, 3) standard deviations in world units."""
        return torch.exp(self.log_scales)

    @property
    def base_colors(self) -> torch.Tensor:
        """(N, 3) view-independent RGB from the DC term, clamped to [0, 1]."""
        return (0.5 + SH_C0 * self.sh[:, 0]).clamp(0.0, 1.0)

    @property
    def device(self) -> torch.device:
        return self.means.device

    def bounds(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(3,), (3,): per-axis min and max of the centres."""
        return self.means.min(dim=0).values, self.means.max(dim=0).values

    def center(self) -> torch.Tensor:
        """(3,) robust centre: per-axis median of the means."""
        return self.means.median(dim=0).values

    # ---- transforms
    def to(self, device: torch.device | str) -> GaussianCloud:
        return GaussianCloud(*(t.to(device) for t in self._tensors()))

    def subset(self, index: torch.Tensor) -> GaussianCloud:
        """The Gaussians selected by a boolean mask or an index tensor."""
        return GaussianCloud(*(t[index] for t in self._tensors()))

    def with_sh_degree(self, degree: int) -> GaussianCloud:
        """Truncate (or zero-pad) the SH coefficients to ``degree``."""
        k = (degree + 1) ** 2
        sh = self.sh[:, :k]
        if sh.shape[1] < k:
            pad = torch.zeros(len(self), k - sh.shape[1], 3, dtype=sh.dtype, device=sh.device)
            sh = torch.cat([sh, pad], dim=1)
        return GaussianCloud(self.means, self.quats, self.log_scales, self.opacity_logits, sh)

    def _tensors(self) -> tuple[torch.Tensor, ...]:
        return (self.means, self.quats, self.log_scales, self.opacity_logits, self.sh)

    def equal(self, other: GaussianCloud) -> bool:
        """Bitwise equality of every tensor."""
        return all(
            a.shape == b.shape and a.dtype == b.dtype and torch.equal(a, b) for a, b in zip(self._tensors(), other._tensors())
        )

    def content_hash(self) -> str:
        """SHA-256 of the tensors' bytes (float32, C order): identical clouds hash alike."""
        h = hashlib.sha256()
        for t in self._tensors():
            h.update(str(tuple(t.shape)).encode())
            h.update(t.detach().to("cpu", torch.float32).contiguous().numpy().tobytes())
        return h.hexdigest()
