"""A capture's posed images at the working resolution, and the held-out split."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from trackref3d.errors import ConfigError, SceneFormatError
from trackref3d.scene.camera import Camera
from trackref3d.scene.resample import area_resample
from trackref3d.scene.scene import Scene, read_view_image


@dataclass(frozen=True)
class FitView:
    """One posed image at the working resolution.

    Attributes:
        view_id: the scene's view id.
        camera: the view's camera resized to the working resolution.
        image: (H, W, 3) float32 RGB in [0, 1] (area-downsampled from the capture's image).
        mask: (H, W) float32 foreground coverage in [0, 1], or None when the view has no mask.
    """

    view_id: str
    camera: Camera
    image: Tensor
    mask: Tensor | None


def _resample(planes: np.ndarray, camera: Camera) -> np.ndarray:
    """(C, H, W) float values in [0, 1] area-averaged to the camera's size."""
    return area_resample(planes, (camera.height, camera.width))


def load_views(scene: Scene, size: int, *, progress: Callable[[int, int], None] | None = None) -> list[FitView]:
    """Every view of ``scene`` that has an image, read and downsampled so its long side is at most
    ``size`` pixels (masks with it, as coverages).

    Raises SceneFormatError when no view has an image, or an image or mask is missing, corrupt or
    not the size its camera says.
    """
    posed = [v for v in scene.views if v.image_uri is not None]
    if not posed:
        raise SceneFormatError(scene.uri, "the scene has no posed views with images: fitting needs photos and their cameras")
    out = []
    for i, v in enumerate(posed):
        camera = v.camera.fit(size)
        image = read_view_image(v, scene.uri).astype(np.float32).transpose(2, 0, 1) / 255.0
        mask = scene.load_mask(v)
        image = _resample(image, camera)
        coverage = None if mask is None else torch.from_numpy(_resample(mask[None], camera)[0])
        out.append(FitView(v.view_id, camera, torch.from_numpy(np.ascontiguousarray(image.transpose(1, 2, 0))), coverage))
        if progress:
            progress(i + 1, len(posed))
    return out


def split_views(views: list[FitView], holdout_every: int) -> tuple[list[FitView], list[FitView]]:
    """``(train, held_out)``: views ``0, n, 2n, ...`` held out for ``holdout_every = n`` (none for 0).

    Raises ConfigError when that leaves no training view.
    """
    if holdout_every == 0:
        return list(views), []
    held = [v for i, v in enumerate(views) if i % holdout_every == 0]
    train = [v for i, v in enumerate(views) if i % holdout_every != 0]
    if not train:
        raise ConfigError(
            "--holdout-every", f"holding out every {holdout_every} of {len(views)} view(s) leaves none to train on (0: none)"
        )
    return train, held
