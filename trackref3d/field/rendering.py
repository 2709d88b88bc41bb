"""Rendering a field's per-Gaussian answers into a view: logits and probability maps.

Rendering has no background term, so a pixel no Gaussian covers has the same logit for every text:
:func:`probabilities` gives 0 where the view's accumulated opacity is below ``min_alpha``.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from trackref3d.field.views import VisibleView
from trackref3d.scene.camera import Camera


def render_logits(view: VisibleView, responses: Tensor, camera: Camera) -> Tensor:
    """(T, H, W) alpha-blended ``responses`` ((n, T), one row per Gaussian of ``view.visible``), contiguous
    (the blend gives pixels as rows: every later step per text reads its own image in one piece)."""
    return view.render(responses).reshape(responses.shape[1], camera.height, camera.width).contiguous()


def covered(view: VisibleView, camera: Camera, min_alpha: float = 0.5) -> Tensor:
    """(H, W) bool: pixels whose accumulated opacity is at least ``min_alpha`` (the others show mostly background)."""
    return ((1.0 - view.local.transmittance) >= min_alpha).reshape(camera.height, camera.width)


def probabilities(logits: Tensor, view: VisibleView, camera: Camera, min_alpha: float = 0.5) -> np.ndarray:
    """(T, H, W) float32 ``sigmoid(logits)``, 0 where the view's accumulated opacity is below
    ``min_alpha`` (pixels that show mostly background; 0 keeps every pixel)."""
    prob = torch.sigmoid(logits)
    if min_alpha > 0:
        prob.mul_(covered(view, camera, min_alpha)[None].to(prob.device, prob.dtype))
    return np.ascontiguousarray(prob.cpu().numpy(), dtype=np.float32)
