"""SAM-2 (``transformers`` ``Sam2Model``) prompted with boxes, with our own pre/post-processing.

The ``transformers`` SAM-2 processors import torchvision, which is not usable here, so this
module reimplements what they do (read from ``Sam2ImageProcessor`` / ``Sam2Processor`` of
transformers 5.27.1 and the SAM-2 model card):

- **pre-processing**: the RGB image is resized, *without* keeping the aspect ratio, to the
  model's square input (``size`` of ``preprocessor_config.json``, else the prompt encoder's
  ``image_size``, 1024 for the released models) with bilinear, antialiased interpolation;
  scaled to [0, 1]; normalised with the ImageNet mean/std. Box corners are scaled by the
  same per-axis factors ``(S / W, S / H)``.
- **post-processing**: the low-resolution mask logits (``S / 4`` square) are upsampled
  bilinearly (``align_corners=False``) straight to the original ``(H, W)`` and thresholded at
  0 (``mask_threshold``).

With ``multimask_output=False`` (default, as in the paper) the decoder returns one mask per
box; with ``True`` it returns three and the one with the best predicted IoU is kept.
"""

from __future__ import annotations

import json
from collections.abc import Sequence

import numpy as np

from trackref3d.errors import ConfigError
from trackref3d.perception.base import check_image, select_device
from trackref3d.perception.records import check_boxes
from trackref3d.perception.weights import CONFIG, WEIGHTS, from_local, require_files, resolve_model_dir

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def preprocess_image(image: np.ndarray, size: int, mean=IMAGENET_MEAN, std=IMAGENET_STD):
    """``(3, size, size)`` float32 tensor of an ``(H, W, 3)`` uint8 image: square bilinear
    (antialiased) resize, [0, 1] scaling, per-channel ``(x - mean) / std``."""
    import torch
    import torch.nn.functional as F

    image = np.ascontiguousarray(image)
    if not image.flags.writeable:
        image = image.copy()  # torch refuses read-only arrays
    x = torch.from_numpy(image).permute(2, 0, 1)[None].float()
    x = F.interpolate(x, size=(size, size), mode="bilinear", align_corners=False, antialias=True)
    x = x.clamp_(0, 255) / 255.0
    m = torch.tensor(mean, dtype=torch.float32).view(1, 3, 1, 1)
    s = torch.tensor(std, dtype=torch.float32).view(1, 3, 1, 1)
    return ((x - m) / s)[0]


def scale_boxes(boxes: np.ndarray, image_size: tuple[int, int], size: int) -> np.ndarray:
    """Boxes ``[x1, y1, x2, y2]`` in pixels of an ``(H, W)`` image -> pixels of the ``size x size`` model input."""
    h, w = image_size
    factors = np.array([size / w, size / h, size / w, size / h], dtype=np.float64)
    return (np.asarray(boxes, dtype=np.float64).reshape(-1, 4) * factors).astype(np.float32)


def upsample_masks(low_res_logits, image_size: tuple[int, int], threshold: float | None = 0.0):
    """``(N, h, w)`` mask logits -> ``(N, H, W)`` logits (``threshold=None``) or bool masks ``> threshold``."""
    import torch
    import torch.nn.functional as F

    logits = torch.as_tensor(low_res_logits).float()
    if logits.ndim != 3:
        raise ValueError(f"low-res masks must be (N, h, w), got shape {tuple(logits.shape)}")
    if logits.shape[0] == 0:
        out = logits.new_zeros((0, *image_size))
    else:
        out = F.interpolate(logits[:, None], size=tuple(image_size), mode="bilinear", align_corners=False)[:, 0]
    return out if threshold is None else out > threshold


class Sam2Segmenter:
    """Box-prompted SAM-2: ``segment(image, boxes) -> (N, H, W) bool``.

    The image is encoded once and all its boxes are decoded together (``box_batch_size`` at a
    time); ``segment_batch`` encodes ``batch_size`` images per backbone pass.
    """

    def __init__(
        self,
        path: str,
        *,
        where: str | None = None,
        multimask_output: bool = False,
        mask_threshold: float = 0.0,
        batch_size: int = 4,
        box_batch_size: int = 64,
        device: str | None = None,
        dtype: str | None = None,
    ):
        import torch
        from transformers import Sam2Model

        self.where = where or f"sam2:{path}"
        self.model_dir = resolve_model_dir(path, where=self.where)
        require_files(self.model_dir, [CONFIG, WEIGHTS], where=self.where)
        config = self._read_json("config.json")
        if config.get("model_type") != "sam2":
            raise ConfigError(
                self.where, f"{self.model_dir}/config.json has model_type {config.get('model_type')!r}, expected 'sam2'"
            )
        if int(batch_size) < 1 or int(box_batch_size) < 1:
            raise ConfigError(self.where, "batch_size and box_batch_size must be >= 1")
        self.device, self.dtype = select_device(device, dtype, where=self.where)
        self.multimask_output = bool(multimask_output)
        self.mask_threshold = float(mask_threshold)
        self.batch_size, self.box_batch_size = int(batch_size), int(box_batch_size)
        model = from_local(Sam2Model, self.model_dir, where=self.where, what="SAM-2", dtype=self.dtype)
        self.model = model.to(self.device).eval()
        self.input_size, self.mean, self.std = self._input_config(model.config)
        self._torch = torch

    def _read_json(self, name: str) -> dict:
        p = self.model_dir / name
        try:
            obj = json.loads(p.read_text())
        except (OSError, ValueError) as exc:
            raise ConfigError(self.where, f"{p}: not readable JSON ({exc})") from exc
        if not isinstance(obj, dict):
            raise ConfigError(self.where, f"{p}: expected a JSON object")
        return obj

    def _input_config(self, config) -> tuple[int, tuple, tuple]:
        size = int(config.prompt_encoder_config.image_size)
        mean, std = IMAGENET_MEAN, IMAGENET_STD
        if (self.model_dir / "preprocessor_config.json").is_file():
            pre = self._read_json("preprocessor_config.json")
            s = pre.get("size") or {}
            if isinstance(s, dict) and "height" in s and "width" in s:
                if int(s["height"]) != int(s["width"]):
                    raise ConfigError(self.where, f"preprocessor_config.json size {s} is not square")
                if int(s["height"]) != size:
                    raise ConfigError(
                        self.where, f"preprocessor_config.json size {s['height']} disagrees with the model's image_size {size}"
                    )
            mean = tuple(pre.get("image_mean", mean))
            std = tuple(pre.get("image_std", std))
        return size, mean, std

    def predict(self, image: np.ndarray, boxes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(masks (N, H, W) bool, predicted IoU (N,) float32)`` for one image."""
        return self.predict_batch([image], [boxes])[0]

    def segment(self, image: np.ndarray, boxes: np.ndarray) -> np.ndarray:
        """Bool masks ``(N, H, W)`` for boxes ``(N, 4)`` in pixels of ``image``."""
        return self.predict(image, boxes)[0]

    def segment_batch(self, images: Sequence[np.ndarray], boxes: Sequence[np.ndarray]) -> list[np.ndarray]:
        return [m for m, _ in self.predict_batch(images, boxes)]

    __call__ = segment_batch

    def predict_batch(self, images: Sequence[np.ndarray], boxes: Sequence[np.ndarray]) -> list[tuple[np.ndarray, np.ndarray]]:
        if len(images) != len(boxes):
            raise ValueError(f"{self.where}: {len(images)} images but {len(boxes)} box arrays")
        images = [check_image(im, f"{self.where} image {i}") for i, im in enumerate(images)]
        boxes = [check_boxes(b, f"{self.where} boxes {i}") for i, b in enumerate(boxes)]
        out: list[tuple[np.ndarray, np.ndarray]] = []
        for start in range(0, len(images), self.batch_size):
            chunk = [i for i in range(start, min(start + self.batch_size, len(images))) if len(boxes[i])]
            embeddings = self._embed([images[i] for i in chunk]) if chunk else None
            for i in range(start, min(start + self.batch_size, len(images))):
                h, w = images[i].shape[:2]
                if not len(boxes[i]):
                    out.append((np.zeros((0, h, w), bool), np.zeros(0, np.float32)))
                    continue
                if embeddings is None:  # chunk holds i, so it is not empty
                    raise RuntimeError(f"{self.where}: image {i} has boxes but was not embedded")
                j = chunk.index(i)
                out.append(self._decode([e[j : j + 1] for e in embeddings], boxes[i], (h, w)))
        return out

    def _embed(self, images: list[np.ndarray]):
        torch = self._torch
        pixel_values = torch.stack([preprocess_image(im, self.input_size, self.mean, self.std) for im in images])
        with torch.inference_mode():
            return self.model.get_image_embeddings(pixel_values.to(self.device, self.dtype))

    def _decode(self, embeddings, boxes: np.ndarray, image_size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
        torch = self._torch
        masks, ious = [], []
        for start in range(0, len(boxes), self.box_batch_size):
            b = scale_boxes(boxes[start : start + self.box_batch_size], image_size, self.input_size)
            with torch.inference_mode():
                res = self.model(
                    image_embeddings=embeddings,
                    input_boxes=torch.from_numpy(b)[None].to(self.device, self.dtype),
                    multimask_output=self.multimask_output,
                )
            logits, iou = res.pred_masks[0].float(), res.iou_scores[0].float()  # (n, k, h, w), (n, k)
            best = iou.argmax(dim=1)
            idx = torch.arange(len(b), device=logits.device)
            masks.append(upsample_masks(logits[idx, best], image_size, self.mask_threshold).cpu().numpy())
            ious.append(iou[idx, best].cpu().numpy())
        return np.concatenate(masks), np.concatenate(ious).astype(np.float32)
