"""Protocols of the per-view perception stages, and device/dtype selection.

Every stage is a plain, Ray-free class; ``__call__`` is the batched entry point so the
classes can later serve as Ray Data ``map_batches`` callables.

Images are RGB ``uint8`` arrays of shape ``(H, W, 3)``; boxes are float ``[x1, y1, x2, y2]``
in pixels of that image; masks are bool ``(H, W)`` arrays (or RLE in records).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Protocol, runtime_checkable

import numpy as np

from trackref3d.errors import ConfigError
from trackref3d.perception.records import ViewDetections

if TYPE_CHECKING:
    import torch


@runtime_checkable
class Detector(Protocol):
    """Open-vocabulary detection: boxes with free-text labels and scores per image."""

    def detect(self, images: Sequence[np.ndarray], view_ids: Sequence[str] | None = None) -> list[ViewDetections]:
        """One :class:`ViewDetections` per image (boxes in pixels of that image, masks None
        unless the backend produces them). ``view_ids`` default to ``"0", "1", ...``."""
        ...


@runtime_checkable
class Segmenter(Protocol):
    """Box-prompted segmentation: one mask per box."""

    def segment(self, image: np.ndarray, boxes: np.ndarray) -> np.ndarray:
        """Bool masks ``(N, H, W)`` for float boxes ``(N, 4)`` in pixels of ``image`` (H, W, 3)."""
        ...


@runtime_checkable
class Captioner(Protocol):
    """Describes one object (its mask in an image) at several granularities."""

    def describe(self, image: np.ndarray, mask: np.ndarray, context: str | None = None) -> list[str]:
        """Descriptions ordered short to long. ``context`` is what is already known about
        the object (e.g. its canonical label); backends may use it in the prompt."""
        ...


@runtime_checkable
class TextEncoder(Protocol):
    """A frozen text encoder: per-token features and sentence embeddings."""

    name: str
    dim: int

    def encode_words(self, texts: Sequence[str]) -> tuple[torch.Tensor, torch.Tensor]:
        """``(features, attention_mask)``: float32 ``(B, L, D)`` and bool ``(B, L)`` (False at padding)."""
        ...

    def encode_sentences(self, texts: Sequence[str]) -> torch.Tensor:
        """L2-normalised float32 ``(B, D)`` sentence embeddings."""
        ...


def segment_views(segmenter: Segmenter, images: Sequence[np.ndarray], boxes: Sequence[np.ndarray]) -> list:
    """One ``(N_i, H, W)`` mask array per image for its boxes: the segmenter's ``segment_batch`` when it
    has one (a batched forward pass), else ``segment`` image by image."""
    batched = getattr(segmenter, "segment_batch", None)
    if batched is not None:
        return list(batched(images, boxes))
    return [segmenter.segment(im, b) for im, b in zip(images, boxes)]


def select_device(
    device: str | None = None, dtype: str | None = None, *, where: str = "device"
) -> tuple[torch.device, torch.dtype]:
    """``(device, dtype)`` for a model.

    Default: CUDA when available, with bfloat16 where the GPU supports it, else float16;
    otherwise CPU with float32. ``device`` ("cpu", "cuda", "cuda:1", "mps") and ``dtype``
    ("float32", "float16", "bfloat16", or "fp32"/"fp16"/"bf16") override either choice.
    Half precision on the CPU is allowed but slow.
    """
    import torch

    if device in (None, "", "auto"):
        dev = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    else:
        try:
            dev = torch.device(device)
        except (RuntimeError, TypeError) as exc:
            raise ConfigError(where, f"unknown device {device!r} (use cpu, cuda, cuda:N or mps)") from exc
        if dev.type == "cuda" and not torch.cuda.is_available():
            raise ConfigError(where, f"device {device!r} requested but CUDA is not available here")
    if dtype in (None, "", "auto"):
        if dev.type == "cuda":
            dt = torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
        else:
            dt = torch.float32
    else:
        names = {
            "float32": torch.float32,
            "fp32": torch.float32,
            "float": torch.float32,
            "float16": torch.float16,
            "fp16": torch.float16,
            "half": torch.float16,
            "bfloat16": torch.bfloat16,
            "bf16": torch.bfloat16,
        }
        if str(dtype).lower() not in names:
            raise ConfigError(where, f"unknown dtype {dtype!r} (use float32, float16 or bfloat16)")
        dt = names[str(dtype).lower()]
    return dev, dt


def check_image(image: object, where: str) -> np.ndarray:
    """The image as a contiguous ``(H, W, 3)`` uint8 array; ValueError if it is not one."""
    arr = np.asarray(image)
    if arr.ndim != 3 or arr.shape[2] != 3 or arr.dtype != np.uint8 or arr.shape[0] == 0 or arr.shape[1] == 0:
        raise ValueError(f"{where}: expected an RGB uint8 image (H, W, 3), got {arr.dtype} {arr.shape}")
    return np.ascontiguousarray(arr)


def mask_box(mask: np.ndarray) -> tuple[float, float, float, float] | None:
    """Tight box ``[x1, y1, x2, y2]`` of a bool mask in continuous pixels (``x2 = last column + 1``), None if empty."""
    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    if rows.size == 0:
        return None
    return (float(cols[0]), float(rows[0]), float(cols[-1] + 1), float(rows[-1] + 1))


def context_crop(
    image: np.ndarray, mask: np.ndarray, scale: float = 2.0, min_size: int = 32
) -> tuple[np.ndarray, tuple[int, int, int, int]]:
    """A crop around the mask's box, ``scale`` times its size (at least ``min_size`` px), clipped to the image.

    Returns the crop ``(h, w, 3)`` and its ``(x0, y0, x1, y1)`` integer pixel bounds (x1, y1 exclusive).
    """
    h, w = mask.shape
    box = mask_box(mask) or (0.0, 0.0, float(w), float(h))
    cx, cy = (box[0] + box[2]) / 2, (box[1] + box[3]) / 2
    half_w = max((box[2] - box[0]) * scale, min_size) / 2
    half_h = max((box[3] - box[1]) * scale, min_size) / 2
    x0, x1 = max(0, int(np.floor(cx - half_w))), min(w, int(np.ceil(cx + half_w)))
    y0, y1 = max(0, int(np.floor(cy - half_h))), min(h, int(np.ceil(cy + half_h)))
    return image[y0:y1, x0:x1], (x0, y0, x1, y1)


def ordered_descriptions(context: str | None, texts: Sequence[str]) -> list[str]:
    """What a captioner returns: ``context`` first (when given), then the other non-empty texts,
    stripped, without repeats (nor the context again), sorted short to long (stable)."""
    first = [context.strip()] if context and context.strip() else []
    rest = dict.fromkeys(t for t in (str(t).strip() for t in texts) if t and t not in first)
    return first + sorted(rest, key=len)
