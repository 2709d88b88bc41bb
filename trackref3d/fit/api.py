""":func:`fit_scene`: posed photos in, a published scene with a fitted 3DGS model out."""

from __future__ import annotations

import resource
import sys
import time

import torch

from trackref3d import storage
from trackref3d.errors import ConfigError
from trackref3d.scene.scene import load_scene
from trackref3d.versions import package_versions

from .config import FitConfig
from .init import scene_scale
from .publish import FORMAT, VERSION, check_destination, publish_fit
from .trainer import METRIC_REGION, Progress, fit_views
from .views import load_views, split_views


def _peak_rss_mb() -> float:
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return round(peak / (2**20 if sys.platform == "darwin" else 2**10), 1)  # bytes on macOS, KiB on Linux


def fit_scene(
    scene_uri: str,
    out_uri: str,
    config: FitConfig | None = None,
    *,
    overwrite: bool = False,
    progress: Progress | None = None,
) -> dict:
    """Fit a 3DGS model to the posed images of the capture at ``scene_uri`` (any format
    :func:`~trackref3d.scene.load_scene` reads; a model it already has is not used) and publish the
    capture with the model at ``out_uri`` (:mod:`trackref3d.fit.publish`). CPU, torch renderer.

    ``progress(stage, done, total, record)`` is called per image read (``images``) and per step
    (``fit``, record: ``loss``, ``gaussians``).

    Returns the fit report, also published as ``fit.json``: ``steps``, ``gaussians`` (final and
    ``initial_gaussians``), ``psnr`` / ``ssim`` (mean over the held-out views, dB / [0, 1]) with
    ``initial_psnr`` / ``initial_ssim`` of the initial model, ``per_view``, ``metric_region``,
    ``eval_views`` / ``train_views`` (ids; ``eval_on`` says ``held_out`` or ``train`` when nothing is
    held out), ``working_size`` ([w, h] of the first view), ``seconds`` (``fit``: the optimisation;
    ``total``: from reading the scene to the fitted model, publishing excluded), ``peak_rss_mb`` (the process's peak resident memory),
    ``config``, ``scene`` (URI, id, format), ``versions``.

    Raises:
        SceneFormatError: the capture has no posed images, or an image or mask is unreadable.
        ConfigError: an invalid option, no training view left, ``--out`` is the input's folder, or
            the fit diverged.
        StorageError: ``out_uri`` holds something other than a published fit, or a published fit
            without ``overwrite``; a location cannot be read or written.
    """
    t0 = time.perf_counter()
    config = config or FitConfig()
    scene = load_scene(scene_uri, load_gaussians=False)
    out = check_destination(out_uri, scene, overwrite=overwrite)
    views = load_views(scene, config.size, progress=(lambda d, t: progress("images", d, t, {})) if progress else None)
    train, held_out = split_views(views, config.holdout_every)
    evaluation = held_out or train
    result = fit_views(train, evaluation, config, scene_scale=scene_scale([v.camera for v in train]), progress=progress)
    cloud = result.gaussians
    finite = all(
        bool(torch.isfinite(t).all()) for t in (cloud.means, cloud.quats, cloud.log_scales, cloud.opacity_logits, cloud.sh)
    )
    if not finite:
        raise ConfigError("fit", f"the fit of {scene.uri} diverged (parameters are not finite): lower the learning rates")
    report = {
        "format": FORMAT,
        "version": VERSION,
        "scene": {"uri": scene.uri, "scene_id": scene.scene_id, "format": scene.source_format},
        "steps": config.steps,
        "gaussians": len(cloud),
        "initial_gaussians": result.initial_gaussians,
        "psnr": result.final["psnr"],
        "ssim": result.final["ssim"],
        "initial_psnr": result.initial["psnr"],
        "initial_ssim": result.initial["ssim"],
        "per_view": result.final["views"],
        "metric_region": METRIC_REGION[config.masks if scene.has_masks else "none"],
        "eval_on": "held_out" if held_out else "train",
        "eval_views": [v.view_id for v in evaluation],
        "train_views": [v.view_id for v in train],
        "working_size": [train[0].camera.width, train[0].camera.height],
        "history": result.history,
        "seconds": {"fit": round(result.seconds, 2), "total": round(time.perf_counter() - t0, 2)},
        "peak_rss_mb": _peak_rss_mb(),
        "device": "cpu",
        "config": config.to_dict(),
        "versions": package_versions(),
    }
    publish_fit(scene, cloud, report, out, held_out={v.view_id for v in held_out}, overwrite=overwrite)
    report["uri"] = storage.normalize(out)
    return report
