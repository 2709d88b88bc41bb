"""Differentiable Gaussian rasterizer (pure torch on CPU or CUDA; gsplat on CUDA).

Entry points: :func:`rasterize` (rgb, expected depth, alpha, N-d features) and
:func:`contributions` (each pixel's contributors and blend weights, cacheable), with
:func:`render_cached` rendering any per-Gaussian tensor through those lists.
"""

from .cached import Contributions, render_cached
from .projection import Projection, covariances, project, quat_to_rotmat
from .rasterizer import BACKENDS, RenderOutput, contributions, project_gaussians, rasterize
from .sh import sh_basis, sh_to_rgb

__all__ = [
    "BACKENDS",
    "Contributions",
    "Projection",
    "RenderOutput",
    "contributions",
    "covariances",
    "project",
    "project_gaussians",
    "quat_to_rotmat",
    "rasterize",
    "render_cached",
    "sh_basis",
    "sh_to_rgb",
]
