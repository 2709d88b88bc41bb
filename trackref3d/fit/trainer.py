"""The fitting loop: Adam on every Gaussian parameter through the torch renderer, gsplat's
``DefaultStrategy`` for densification, PSNR / SSIM on the held-out views.

One step renders one training view at the working resolution (:func:`~trackref3d.render.rasterize`
with geometry gradients), takes gsplat's trainer's loss (L1 and D-SSIM) over the image or the
foreground, and steps one Adam per parameter group, with the parameter names gsplat's strategies
expect (``means``, ``scales`` = log-scales, ``quats``, ``opacities`` = logits, ``sh0``, ``shN``).
The strategy reads the screen-space gradient of the means from the render's projection, in its
``info`` layout (``(C, N, 2)`` with ``C = 1``).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from trackref3d.errors import ConfigError
from trackref3d.render.rasterizer import RenderOutput, rasterize
from trackref3d.scene.gaussians import GaussianCloud

from .config import FitConfig
from .init import initial_cloud
from .metrics import photometric_loss, psnr, ssim
from .views import FitView

#: ``progress(stage, done, total, record)``: stage ``fit`` per step (record: loss, gaussians).
Progress = Callable[[str, int, int, dict], None]
BACKGROUND_RGB = {"black": (0.0, 0.0, 0.0), "white": (1.0, 1.0, 1.0)}
#: The compositor's depth chunks, in evaluations per pixel: few pixels of a fit's semi-transparent
#: model end early, so larger chunks than the renderer's default (4) save its per-chunk overhead.
CHUNK_LAYERS = 64
#: What the metrics of each mask mode are taken over.
METRIC_REGION = {
    "none": "whole image",
    "loss": "foreground pixels only",
    "background": "whole image, background replaced by the background colour",
}


@dataclass
class FitResult:
    """A fitted model and what the fit measured.

    Attributes:
        gaussians: the fitted cloud (float32, CPU, SH degree ``config.sh_degree``).
        initial: the metrics of the initial model on the evaluation views (``psnr``, ``ssim``).
        final: the same of the fitted model, and per view (``views``: id -> psnr, ssim).
        history: per step ``{"step", "loss", "gaussians"}`` every ``log_every`` steps.
        seconds: wall time of the optimisation (initialisation and evaluation excluded).
        initial_gaussians: the size of the initial model.
    """

    gaussians: GaussianCloud
    initial: dict
    final: dict
    history: list[dict]
    seconds: float
    initial_gaussians: int


def targets(view: FitView, config: FitConfig) -> tuple[Tensor, Tensor | None]:
    """The (H, W, 3) target image of ``view`` and the (H, W) loss weight (None: every pixel)."""
    if view.mask is None or config.masks == "none":
        return view.image, None
    if config.masks == "loss":
        return view.image, view.mask
    bg = torch.tensor(BACKGROUND_RGB[config.background])
    m = view.mask[..., None]
    return view.image * m + bg * (1 - m), None


def _cloud(params: torch.nn.ParameterDict) -> GaussianCloud:
    sh = torch.cat([params["sh0"], params["shN"]], dim=1)
    return GaussianCloud(params["means"], params["quats"], params["scales"], params["opacities"], sh)


def _render(cloud: GaussianCloud, view: FitView, config: FitConfig, degree: int) -> RenderOutput:
    background = BACKGROUND_RGB[config.background]
    return rasterize(cloud, view.camera, sh_degree=degree, background=background, backend="torch", chunk_layers=CHUNK_LAYERS)


def evaluate(cloud: GaussianCloud, views: list[FitView], config: FitConfig, degree: int) -> dict:
    """Mean PSNR (dB) and SSIM of ``cloud`` on ``views`` over :data:`METRIC_REGION` ``[config.masks]``,
    and per view (``views``: id -> ``{"psnr", "ssim"}``)."""
    per_view = {}
    with torch.no_grad():
        for view in views:
            target, weight = targets(view, config)
            rgb = _render(cloud, view, config, degree).rgb.clamp(0, 1)
            per_view[view.view_id] = {"psnr": psnr(rgb, target, weight), "ssim": ssim(rgb, target, weight)}
    n = max(1, len(per_view))
    return {
        "psnr": sum(v["psnr"] for v in per_view.values()) / n,
        "ssim": sum(v["ssim"] for v in per_view.values()) / n,
        "views": per_view,
    }


def _strategy(config: FitConfig) -> Any:
    try:
        from gsplat.strategy import DefaultStrategy
    except ImportError as exc:
        raise ConfigError(
            "--densify",
            f"densification uses gsplat's DefaultStrategy, which does not import ({exc}); install '.[gpu]' or pass --no-densify",
        ) from None
    # gsplat's reset_every is kept: in 1.5.3 it only starts the pruning of too-large Gaussians, since
    # its opacity-reset test (``step % reset_every == 0 & step > 0``) never holds.
    return DefaultStrategy(
        prune_opa=config.prune_opa,
        grow_grad2d=config.grow_grad2d,
        refine_start_iter=config.refine_start,
        refine_stop_iter=config.refine_stop,
        refine_every=config.refine_every,
    )


def _batched_means2d(means2d: Tensor) -> Tensor:
    """gsplat's ``info["means2d"]`` after the backward pass: a (1, N, 2) tensor carrying the (N, 2) gradient."""
    grad = means2d.grad if means2d.grad is not None else torch.zeros_like(means2d)
    out = torch.zeros((1, *means2d.shape), dtype=means2d.dtype, requires_grad=True)
    out.grad = grad.detach()[None].clone()
    return out


def fit_views(
    train: list[FitView],
    evaluation: list[FitView],
    config: FitConfig,
    *,
    scene_scale: float,
    progress: Progress | None = None,
    log_every: int = 50,
) -> FitResult:
    """Fit a 3DGS model to the ``train`` views and measure it on ``evaluation`` (the held-out views;
    the training views when there are none). ``scene_scale`` sets the means' learning rate and the
    strategy's 3D scale thresholds (:func:`~trackref3d.fit.init.scene_scale`)."""
    torch.manual_seed(config.seed)
    use_masks = config.masks != "none"
    init = initial_cloud(
        train, config.init_gaussians, sh_degree=config.sh_degree, use_masks=use_masks, seed=config.seed, scale=config.init_scale
    )
    # Coefficients of degrees not reached yet are zero (they get no gradient before), so rendering
    # at the final degree is rendering at the degree reached.
    initial = evaluate(init, evaluation, config, config.sh_degree)
    params = torch.nn.ParameterDict(
        {
            "means": init.means,
            "scales": init.log_scales,
            "quats": init.quats,
            "opacities": init.opacity_logits,
            "sh0": init.sh[:, :1].contiguous(),
            "shN": init.sh[:, 1:].contiguous(),
        }
    )
    lrs = {
        "means": config.means_lr * scene_scale,
        "scales": config.scales_lr,
        "quats": config.quats_lr,
        "opacities": config.opacities_lr,
        "sh0": config.sh0_lr,
        "shN": config.shn_lr,
    }
    optimizers = {k: torch.optim.Adam([params[k]], lr=lr, eps=1e-15) for k, lr in lrs.items()}
    decay = torch.optim.lr_scheduler.ExponentialLR(optimizers["means"], gamma=0.01 ** (1.0 / config.steps))
    strategy = _strategy(config) if config.densify else None
    state = strategy.initialize_state(scene_scale=scene_scale) if strategy is not None else {}
    if strategy is not None:
        strategy.check_sanity(params, optimizers)
    order = torch.Generator().manual_seed(config.seed)
    queue: list[int] = []
    history: list[dict] = []
    t0 = time.perf_counter()
    for step in range(config.steps):
        if not queue:
            queue = torch.randperm(len(train), generator=order).tolist()
        view = train[queue.pop()]
        degree = min(step // config.sh_degree_every, config.sh_degree)
        out = _render(_cloud(params), view, config, degree)
        assert out.projection is not None  # the torch backend's
        means2d = out.projection.means2d
        radii = out.projection.radii[None]
        common = {"width": view.camera.width, "height": view.camera.height, "n_cameras": 1, "radii": radii, "gaussian_ids": None}
        if strategy is not None:
            strategy.step_pre_backward(params, optimizers, state, step, {"means2d": means2d, **common})
        target, weight = targets(view, config)
        loss = photometric_loss(out.rgb, target, weight, config.ssim_lambda)
        loss.backward()
        for opt in optimizers.values():
            opt.step()
            opt.zero_grad(set_to_none=True)
        decay.step()
        growing = config.max_gaussians is None or len(params["means"]) < config.max_gaussians
        if strategy is not None and growing:
            strategy.step_post_backward(params, optimizers, state, step, {"means2d": _batched_means2d(means2d), **common})
        record = {"step": step + 1, "loss": float(loss.detach()), "gaussians": len(params["means"])}
        if (step + 1) % log_every == 0 or step + 1 == config.steps:
            history.append(record)
        if progress:
            progress("fit", step + 1, config.steps, record)
    seconds = time.perf_counter() - t0
    with torch.no_grad():
        c = _cloud(params)
        fitted = GaussianCloud(*(t.detach().clone() for t in (c.means, c.quats, c.log_scales, c.opacity_logits, c.sh)))
    final = evaluate(fitted, evaluation, config, config.sh_degree)
    if not all(math.isfinite(v) for v in (final["psnr"], final["ssim"])):
        final["diverged"] = True
    return FitResult(fitted, initial, final, history, seconds, len(init))
