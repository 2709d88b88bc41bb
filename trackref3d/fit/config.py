"""``FitConfig``: every setting of fitting a 3DGS model to posed images, declared once.

``trackref3d fit`` offers them all from here (:mod:`trackref3d.options`). This module imports no
torch, so the command line reads it cheaply.

The learning rates, the loss (L1 and D-SSIM, weight 0.2), the initial opacity and scale rule and
the densification thresholds are those of gsplat's own trainer (``examples/simple_trainer.py``,
``DefaultStrategy``); the step count, the working resolution, the initial Gaussian count and scale
(0.5 of gsplat's: a quarter of the Gaussian-pixel evaluations of the first steps) and the
densification schedule are sized for the CPU renderer: they are what ``benchmarks/fit_bench.py`` ran on
``ethiopian_head`` at half resolution (``docs/benchmarks.md#fitting``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from trackref3d.errors import ConfigError
from trackref3d.options import check, option

#: How foreground masks are used: not at all; the loss is taken over foreground pixels only; or the
#: target is the object alone (pixels outside the mask take the background colour).
MASK_MODES = ("none", "loss", "background")
BACKGROUNDS = ("black", "white")


@dataclass(frozen=True)
class FitConfig:
    """Fitting settings (see the module docstring for where the defaults come from).

    Attributes:
        steps: optimiser steps, one training view each.
        size: working resolution, the long side in pixels (images are area-downsampled, never upscaled).
        holdout_every: every n-th view (0, n, 2n, ...) is held out for the PSNR / SSIM of the report
            (the LLFF convention); 0 holds out none and reports on the training views.
        init_gaussians: Gaussians of the initial model.
        init_scale: their initial standard deviation, times the mean distance to their 3 nearest
            neighbours (gsplat's ``init_scale``).
        sh_degree: the final SH degree of the colours; one degree is added every ``sh_degree_every`` steps.
        masks: ``none``, ``loss`` (the loss and the metrics over foreground pixels only) or
            ``background`` (the target is the object on the background colour), for views with masks.
        background: the colour blended behind the Gaussians.
        ssim_lambda: weight of the D-SSIM term (1 - that of L1).
        means_lr .. shn_lr: Adam learning rates (the means' is times the scene scale and decays
            exponentially to 1% over the run).
        densify: run gsplat's ``DefaultStrategy`` (duplicate, split, prune).
        refine_start, refine_stop, refine_every: its schedule, in steps.
        grow_grad2d: its threshold on the mean screen-space gradient (normalised to [-1, 1] coordinates).
        prune_opa: Gaussians below this opacity are pruned.
        max_gaussians: densification stops once the model holds this many (None: no cap).
        seed: seeds the initial model, the view order and the splits of densification.
    """

    steps: int = option(600, "Optimiser steps (one training view each).", minimum=1)
    size: int = option(250, "Working resolution: the long side in pixels (never upscaled).", minimum=8)
    holdout_every: int = option(8, "Hold out every n-th view for the report (0: none, report on training views).", minimum=0)
    init_gaussians: int = option(5000, "Gaussians of the initial model.", minimum=1)
    init_scale: float = option(0.5, "Initial scale: times the mean distance to the 3 nearest neighbours.", greater_than=0)
    sh_degree: int = option(3, "Final SH degree of the colours.", minimum=0, maximum=3)
    sh_degree_every: int = option(200, "Steps between two SH degrees.", minimum=1)
    masks: str = option("none", "Use of foreground masks: none, loss (foreground pixels only) or background.", choices=MASK_MODES)
    background: str = option("black", "Colour behind the Gaussians.", choices=BACKGROUNDS)
    ssim_lambda: float = option(0.2, "Weight of the D-SSIM term of the loss.", minimum=0, maximum=1)
    means_lr: float = option(1.6e-4, "Adam learning rate of the means (times the scene scale).", greater_than=0)
    scales_lr: float = option(5e-3, "Adam learning rate of the log-scales.", greater_than=0)
    quats_lr: float = option(1e-3, "Adam learning rate of the rotations.", greater_than=0)
    opacities_lr: float = option(5e-2, "Adam learning rate of the opacity logits.", greater_than=0)
    sh0_lr: float = option(2.5e-3, "Adam learning rate of the DC colour.", greater_than=0)
    shn_lr: float = option(2.5e-3 / 20, "Adam learning rate of the higher SH coefficients.", greater_than=0)
    densify: bool = option(True, "Densify and prune with gsplat's DefaultStrategy.")
    refine_start: int = option(100, "First densification step.", minimum=0)
    refine_stop: int = option(500, "Last densification step.", minimum=0)
    refine_every: int = option(100, "Steps between two densifications.", minimum=1)
    grow_grad2d: float = option(2e-4, "Screen-space gradient above which Gaussians grow.", greater_than=0)
    prune_opa: float = option(0.005, "Opacity below which Gaussians are pruned.", minimum=0, less_than=1)
    max_gaussians: int | None = option(100_000, "Densification stops at this many Gaussians.", minimum=1, unbounded="no cap")
    seed: int = option(0, "Seeds the initial model, the view order and densification.", minimum=0, maximum=2**31 - 1)

    def __post_init__(self) -> None:
        check(self)
        if self.densify and self.refine_stop < self.refine_start:
            raise ConfigError("--refine-stop", f"must be at least --refine-start ({self.refine_start}), got {self.refine_stop}")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)
