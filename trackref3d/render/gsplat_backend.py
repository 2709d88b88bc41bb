"""gsplat's CUDA rasterizer behind the same interface (``backend="gsplat"``).

gsplat 1.5.3 compiles its kernels at first use and has no CPU path, so this backend needs a
CUDA device. Conventions are the same as the torch backend (OpenCV world-to-camera, pixel
centres at +0.5, SH colours ``max(0, 0.5 + sum Y c)``, expected depth) except one fixed in
gsplat's kernels: alpha is clamped at 0.999 there (0.99 in the torch backend by default).
"""

from __future__ import annotations

import torch
from torch import Tensor

from ..errors import ConfigError
from ..scene.camera import Camera
from ..scene.gaussians import GaussianCloud
from .projection import camera_matrices


def gsplat_available() -> bool:
    """True when gsplat imports and a CUDA device is present."""
    if not torch.cuda.is_available():
        return False
    try:
        import gsplat  # noqa: F401
    except Exception:
        return False
    return True


def rasterize_gsplat(
    gaussians: GaussianCloud,
    camera: Camera,
    *,
    features: Tensor | None,
    sh_degree: int,
    background: Tensor | None,
    near_plane: float,
    far_plane: float,
    eps2d: float,
    tile_size: int,
) -> tuple[Tensor, Tensor, Tensor, Tensor | None]:
    """``(rgb (H,W,3), depth (H,W), alpha (H,W), features (H,W,D) | None)`` rendered by gsplat."""
    if gaussians.device.type != "cuda":
        raise ConfigError("backend=gsplat", f"gsplat renders CUDA tensors only; the Gaussians are on {gaussians.device}")
    try:
        import gsplat
    except Exception as exc:
        raise ConfigError("backend=gsplat", f"gsplat is not importable ({type(exc).__name__}: {exc}); install .[gpu]") from None
    viewmat, K = camera_matrices(camera, device=gaussians.device, dtype=torch.float32)
    common = dict(
        means=gaussians.means.float(),
        quats=gaussians.quats.float(),
        scales=gaussians.scales.float(),
        opacities=gaussians.opacities.float(),
        viewmats=viewmat[None],
        Ks=K[None],
        width=camera.width,
        height=camera.height,
        near_plane=near_plane,
        far_plane=far_plane,
        eps2d=eps2d,
        tile_size=tile_size,
        packed=False,
    )
    sh = gaussians.sh[:, : (sh_degree + 1) ** 2].float()
    backgrounds = None if background is None else background.float().reshape(1, 3)
    rgbd, alphas, _ = gsplat.rasterization(
        colors=sh, sh_degree=sh_degree, backgrounds=backgrounds, render_mode="RGB+ED", **common
    )
    rgb, depth, alpha = rgbd[0, ..., :3], rgbd[0, ..., 3], alphas[0, ..., 0]
    alpha_zero = alpha <= 0
    depth = torch.where(alpha_zero, torch.zeros_like(depth), depth)
    rendered = None
    if features is not None:
        rendered, _, _ = gsplat.rasterization(colors=features.float(), sh_degree=None, render_mode="RGB", **common)
        rendered = rendered[0]
    return rgb, depth, alpha, rendered
