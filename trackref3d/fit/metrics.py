"""Image quality of a fit: PSNR and SSIM, optionally over a weighted region (a foreground mask).

SSIM is that of the 3DGS paper's code (Wang et al. 2004): an 11x11 Gaussian window of sigma 1.5,
zero padding ("same" size), C1 = 0.01^2, C2 = 0.03^2, on images in [0, 1]; its per-pixel map is
averaged over the image or, with a weight, over the weighted pixels.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

WINDOW = 11
SIGMA = 1.5
C1, C2 = 0.01**2, 0.03**2


def _window(dtype: torch.dtype, device: torch.device) -> Tensor:
    """(11,) the normalised 1D Gaussian; the 2D window is its outer product (separable)."""
    x = torch.arange(WINDOW, dtype=dtype, device=device) - (WINDOW - 1) / 2
    g = torch.exp(-(x**2) / (2 * SIGMA**2))
    return g / g.sum()


def ssim_map(pred: Tensor, target: Tensor) -> Tensor:
    """(H, W) per-pixel SSIM (mean over the channels) of (H, W, 3) images in [0, 1]; differentiable."""
    x = pred.permute(2, 0, 1)[None]
    y = target.permute(2, 0, 1)[None].to(x.dtype)
    g = _window(x.dtype, x.device)
    rows, cols = g.reshape(1, 1, WINDOW, 1).expand(3, 1, WINDOW, 1), g.reshape(1, 1, 1, WINDOW).expand(3, 1, 1, WINDOW)

    def blur(t: Tensor) -> Tensor:
        # Two 1D passes with zero padding: the 11x11 window's zero-padded convolution, 5x cheaper.
        t = torch.nn.functional.conv2d(t, cols, padding=(0, WINDOW // 2), groups=3)
        return torch.nn.functional.conv2d(t, rows, padding=(WINDOW // 2, 0), groups=3)

    mu_x, mu_y = blur(x), blur(y)
    sxx = blur(x * x) - mu_x**2
    syy = blur(y * y) - mu_y**2
    sxy = blur(x * y) - mu_x * mu_y
    num = (2 * mu_x * mu_y + C1) * (2 * sxy + C2)
    den = (mu_x**2 + mu_y**2 + C1) * (sxx + syy + C2)
    return (num / den)[0].mean(dim=0)


def _weighted_mean(values: Tensor, weight: Tensor | None) -> Tensor:
    if weight is None:
        return values.mean()
    weight = weight.to(values.dtype)
    return (values * weight).sum() / weight.sum().clamp(min=1e-12)


def ssim(pred: Tensor, target: Tensor, weight: Tensor | None = None) -> float:
    """Mean SSIM of (H, W, 3) images, over the pixels weighted by the optional (H, W) ``weight``."""
    with torch.no_grad():
        return float(_weighted_mean(ssim_map(pred, target), weight))


def psnr(pred: Tensor, target: Tensor, weight: Tensor | None = None) -> float:
    """PSNR in dB of (H, W, 3) images in [0, 1] (peak 1), over the pixels weighted by ``weight``."""
    with torch.no_grad():
        mse = _weighted_mean(((pred - target.to(pred.dtype)) ** 2).mean(dim=-1), weight)
        return float("inf") if float(mse) == 0.0 else -10.0 * math.log10(float(mse))


def photometric_loss(pred: Tensor, target: Tensor, weight: Tensor | None, ssim_lambda: float) -> Tensor:
    """``(1 - lambda) L1 + lambda (1 - SSIM)`` of (H, W, 3) images, over the pixels weighted by the
    optional (H, W) ``weight`` (gsplat's trainer's loss, with lambda 0.2 by default)."""
    l1 = _weighted_mean((pred - target).abs().mean(dim=-1), weight)
    if ssim_lambda == 0:
        return l1
    d_ssim = 1.0 - _weighted_mean(ssim_map(pred, target), weight)
    return (1.0 - ssim_lambda) * l1 + ssim_lambda * d_ssim
