"""Gradients for the geometry: blend weights recomputed from a differentiable projection.

The compositor (:mod:`.composite`) decides, without gradients, which (pixel, Gaussian) pairs
contribute to a view and in which order. That set is piecewise constant in every parameter, so
a render's gradient is the gradient of ``sum_e w_e x_e`` over that fixed set, with each entry's
weight rebuilt from tensors in the autograd graph:

- the projection (:func:`.projection.project` of the means and of the covariances
  ``R diag(exp(log_scales))^2 R^T``) gives each Gaussian's centre ``mu`` (px) and conic
  ``(a, b, c)``, as gsplat's pure-torch reference ``_fully_fused_projection`` computes them;
- each entry's falloff at its pixel centre ``p = (x + 0.5, y + 0.5)`` is ``exp(-sigma)`` with
  ``sigma = 0.5 (a dx^2 + c dy^2) + b dx dy`` and ``(dx, dy) = p - mu`` (gsplat's
  ``accumulate``), its alpha ``min(alpha_max, o * falloff)`` (no gradient where clamped, as in
  gsplat's kernels), its weight ``alpha * T`` with ``T`` the exclusive product of ``1 - alpha``
  in front of it.

Autograd then carries the gradient to the means, log-scales and rotations (and the opacities).
What is not differentiated is what gsplat's kernels do not differentiate either: the culling
radii, the 1/255 skip, the stopping rule and the depth order.
"""

from __future__ import annotations

from torch import Tensor

from .composite import Entries
from .csr import exclusive_transmittance
from .projection import Projection


def entry_falloffs(entries: Entries, proj: Projection) -> Tensor:
    """(E,) ``exp(-sigma)`` of every entry at its pixel centre, differentiable w.r.t. ``proj.means2d``
    and ``proj.conics`` (equal to ``entries.falloffs`` up to rounding when ``proj`` is the projection
    the entries were composited from)."""
    rows = entries.rows
    dtype = proj.means2d.dtype
    px = (rows % entries.width).to(dtype) + 0.5
    py = (rows // entries.width).to(dtype) + 0.5
    ids = entries.ids
    mu = proj.means2d[ids]
    a, b, c = proj.conics[ids].unbind(-1)
    dx, dy = px - mu[:, 0], py - mu[:, 1]
    # The compositor's operation order: the same float rounding as the entries' own falloffs.
    sigma = dx * (0.5 * a * dx + b * dy) + (0.5 * c) * dy * dy
    return (-sigma).exp()


def geometry_weights(entries: Entries, proj: Projection, opacities: Tensor, *, alpha_max: float) -> Tensor:
    """(E,) blend weights ``alpha * T`` of ``entries``, differentiable w.r.t. the projection (hence
    the means, scales and rotations it was computed from) and the (N,) ``opacities``."""
    alpha = (opacities[entries.ids] * entry_falloffs(entries, proj)).clamp(max=alpha_max)
    return alpha * exclusive_transmittance(alpha, entries.offsets)
