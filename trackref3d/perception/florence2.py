"""Florence-2 (``transformers`` ``Florence2ForConditionalGeneration``) as detector and captioner.

Weights are loaded only from a local directory (``local_files_only=True``): the
transformers-native checkpoints such as ``florence-community/Florence-2-large``, saved with
``save_pretrained`` or taken from a Hugging Face cache folder. The folder needs
``config.json``, the weights, the tokenizer and ``processor_config.json`` /
``preprocessor_config.json``.

Generation follows the public Florence-2 pipelines: beam search (``num_beams=3``),
``do_sample=False``, ``max_new_tokens=1024``; the text (special tokens kept) is parsed by
``Florence2Processor.post_process_generation(text, task=..., image_size=(W, H))``, which
maps ``<loc_k>`` bins (1000 per axis) to pixels of the original image.

Florence-2 gives no per-box confidence; detections get score 1.0 (the method keeps every
prediction and resolves noise later). Boxes are clipped to the image; boxes thinner than
``min_box_size`` pixels and empty labels are dropped (random or broken generations produce
them).
"""

from __future__ import annotations

import re
from collections.abc import Sequence

import numpy as np

from trackref3d.errors import ConfigError
from trackref3d.perception.base import check_image, context_crop, mask_box, ordered_descriptions, select_device
from trackref3d.perception.records import ViewDetections
from trackref3d.perception.weights import CONFIG, PROCESSOR, TOKENIZER, WEIGHTS, from_local, require_files, resolve_model_dir

CAPTION_TASKS = ("<REGION_TO_DESCRIPTION>", "<CAPTION>", "<DETAILED_CAPTION>")
DETECTION_TASKS = ("<OD>", "<DENSE_REGION_CAPTION>", "<OPEN_VOCABULARY_DETECTION>")
LOC_BINS = 1000
_TOKEN_RE = re.compile(r"<loc_\d+>|<pad>|</?s>")


def caption_text(answer: object) -> str:
    """A parsed Florence-2 caption answer as plain text: location and special tokens removed,
    whitespace collapsed."""
    return " ".join(_TOKEN_RE.sub(" ", str(answer)).split())


def normalize_task(task: str, where: str) -> str:
    t = str(task).strip().upper()
    t = t if t.startswith("<") else f"<{t}>"
    return t


def quantize_box(box: Sequence[float], image_size: tuple[int, int]) -> list[int]:
    """Florence-2 location bins of a pixel box ``[x1, y1, x2, y2]`` in an image ``(height, width)``:
    ``floor(x / (W / 1000))`` clamped to 0..999, as the processor's ``quantize``."""
    h, w = image_size
    per = np.array([w, h, w, h], dtype=np.float64) / LOC_BINS
    return [int(v) for v in np.clip(np.floor(np.asarray(box, dtype=np.float64) / per), 0, LOC_BINS - 1)]


def loc_tokens(box: Sequence[float], image_size: tuple[int, int]) -> str:
    return "".join(f"<loc_{b}>" for b in quantize_box(box, image_size))


class Florence2Model:
    """A loaded Florence-2 model and processor with batched generation."""

    def __init__(
        self,
        path: str,
        *,
        where: str | None = None,
        num_beams: int = 3,
        max_new_tokens: int = 1024,
        device: str | None = None,
        dtype: str | None = None,
    ):
        import torch
        from transformers import Florence2ForConditionalGeneration, Florence2Processor

        self.where = where or f"florence2:{path}"
        self.model_dir = resolve_model_dir(path, where=self.where)
        require_files(self.model_dir, [CONFIG, WEIGHTS, TOKENIZER, PROCESSOR], where=self.where)
        self.device, self.dtype = select_device(device, dtype, where=self.where)
        if int(num_beams) < 1 or int(max_new_tokens) < 1:
            raise ConfigError(self.where, "num_beams and max_new_tokens must be >= 1")
        self.num_beams, self.max_new_tokens = int(num_beams), int(max_new_tokens)
        self.processor = from_local(Florence2Processor, self.model_dir, where=self.where, what="Florence-2")
        model = from_local(
            Florence2ForConditionalGeneration, self.model_dir, where=self.where, what="Florence-2", dtype=self.dtype
        )
        if getattr(self.processor, "post_processor_config", None) is None:
            raise ConfigError(
                self.where, f"{self.model_dir}: the processor config has no post_processor_config (needed to parse outputs)"
            )
        self.model = model.to(self.device).eval()
        self._torch = torch

    def generate(self, images: Sequence[np.ndarray], prompts: Sequence[str]) -> list[str]:
        """Generated text (special tokens kept) for each (image, task prompt) pair."""
        torch = self._torch
        inputs = self.processor(text=list(prompts), images=list(images), return_tensors="pt", padding="longest")
        pixel_values = inputs["pixel_values"].to(self.device, self.dtype)
        with torch.inference_mode():
            ids = self.model.generate(
                input_ids=inputs["input_ids"].to(self.device),
                attention_mask=inputs["attention_mask"].to(self.device),
                pixel_values=pixel_values,
                max_new_tokens=self.max_new_tokens,
                num_beams=self.num_beams,
                do_sample=False,
            )
        return self.processor.batch_decode(ids, skip_special_tokens=False)

    def parse(self, text: str, task: str, image_size: tuple[int, int]):
        """``post_process_generation`` for an image of ``(height, width)`` (it takes ``(W, H)``)."""
        h, w = image_size
        return self.processor.post_process_generation(text, task=task, image_size=(w, h))[task]


def detections_from_parsed(
    parsed: dict, view_id: str, image_size: tuple[int, int], *, min_box_size: float = 1.0
) -> ViewDetections:
    """ViewDetections from a parsed Florence-2 detection answer (``bboxes`` + ``labels``, or the
    open-vocabulary form ``bboxes``/``bboxes_labels`` + ``polygons``/``polygons_labels``, whose
    polygons become their bounding boxes)."""
    h, w = image_size
    boxes = [list(map(float, b)) for b in parsed.get("bboxes", [])]
    labels = list(parsed.get("labels", parsed.get("bboxes_labels", [])))
    for polys, label in zip(parsed.get("polygons", []), parsed.get("polygons_labels", [])):
        pts = np.concatenate([np.asarray(p, dtype=np.float64).reshape(-1, 2) for p in polys if len(p) >= 2] or [np.zeros((0, 2))])
        if len(pts):
            boxes.append([pts[:, 0].min(), pts[:, 1].min(), pts[:, 0].max(), pts[:, 1].max()])
            labels.append(label)
    arr = np.asarray(boxes, dtype=np.float32).reshape(-1, 4)
    arr = np.clip(arr, 0, np.array([w, h, w, h], dtype=np.float32))
    labels = [str(lab).strip() for lab in labels]
    keep = [
        i
        for i in range(len(arr))
        if labels[i] and arr[i, 2] - arr[i, 0] >= min_box_size and arr[i, 3] - arr[i, 1] >= min_box_size
    ]
    return ViewDetections(view_id, image_size, arr[keep], tuple(labels[i] for i in keep), np.ones(len(keep), np.float32))


class Florence2Detector:
    """Florence-2 detection: ``<OD>`` (default), ``<DENSE_REGION_CAPTION>``, or
    ``<OPEN_VOCABULARY_DETECTION>`` with ``prompt`` (the text to find).

    ``detect(images)`` runs in batches of ``batch_size`` images.
    """

    def __init__(
        self,
        path: str,
        *,
        where: str | None = None,
        task: str = "<OD>",
        prompt: str | None = None,
        batch_size: int = 4,
        min_box_size: float = 1.0,
        **model_options,
    ):
        self.where = where or f"florence2:{path}"
        self.task = normalize_task(task, self.where)
        if self.task not in DETECTION_TASKS:
            raise ConfigError(self.where, f"task {task!r} is not a detection task; use one of {', '.join(DETECTION_TASKS)}")
        if self.task == "<OPEN_VOCABULARY_DETECTION>" and not prompt:
            raise ConfigError(self.where, "task <OPEN_VOCABULARY_DETECTION> needs prompt=WHAT_TO_FIND")
        if self.task != "<OPEN_VOCABULARY_DETECTION>" and prompt:
            raise ConfigError(self.where, f"task {self.task} takes no prompt")
        if int(batch_size) < 1:
            raise ConfigError(self.where, "batch_size must be >= 1")
        self.prompt = self.task + (str(prompt) if prompt else "")
        self.batch_size = int(batch_size)
        self.min_box_size = float(min_box_size)
        self.florence = Florence2Model(path, where=self.where, **model_options)

    def detect(self, images: Sequence[np.ndarray], view_ids: Sequence[str] | None = None) -> list[ViewDetections]:
        """One ViewDetections per image; boxes ``[x1, y1, x2, y2]`` in pixels of that image."""
        images = [check_image(im, f"{self.where} image {i}") for i, im in enumerate(images)]
        ids = [str(v) for v in view_ids] if view_ids is not None else [str(i) for i in range(len(images))]
        if len(ids) != len(images):
            raise ValueError(f"{self.where}: {len(images)} images but {len(ids)} view ids")
        out: list[ViewDetections] = []
        for start in range(0, len(images), self.batch_size):
            batch = images[start : start + self.batch_size]
            texts = self.florence.generate(batch, [self.prompt] * len(batch))
            for image, vid, text in zip(batch, ids[start:], texts):
                size = image.shape[:2]
                parsed = self.florence.parse(text, self.task, size)
                out.append(detections_from_parsed(parsed, vid, size, min_box_size=self.min_box_size))
        return out

    __call__ = detect


class Florence2Captioner:
    """Descriptions of an object from Florence-2, short to long:

    1. ``<REGION_TO_DESCRIPTION>`` with the mask's box as location tokens, on the whole image;
    2. ``<CAPTION>`` and 3. ``<DETAILED_CAPTION>`` of a context crop around the mask
       (``context_scale`` times the box size).

    The given ``context`` (e.g. the canonical label) is put first, then the descriptions
    short to long; empty and repeated texts are dropped.
    """

    def __init__(
        self, path: str, *, where: str | None = None, context_scale: float = 2.0, max_new_tokens: int = 256, **model_options
    ):
        self.where = where or f"florence2:{path}"
        if float(context_scale) < 1.0:
            raise ConfigError(self.where, "context_scale must be >= 1")
        self.context_scale = float(context_scale)
        self.florence = Florence2Model(path, where=self.where, max_new_tokens=max_new_tokens, **model_options)

    def describe(self, image: np.ndarray, mask: np.ndarray, context: str | None = None) -> list[str]:
        return self.describe_batch([(image, mask, context)])[0]

    def describe_batch(self, items: Sequence[tuple[np.ndarray, np.ndarray, str | None]]) -> list[list[str]]:
        """``describe`` for many ``(image, mask, context)`` triples in one generation batch."""
        images, prompts = [], []
        for k, (image, mask, _) in enumerate(items):
            image = check_image(image, f"{self.where} image {k}")
            mask = np.asarray(mask, dtype=bool)
            if mask.shape != image.shape[:2]:
                raise ValueError(f"{self.where}: mask {mask.shape} does not match image {image.shape[:2]}")
            box = mask_box(mask) or (0.0, 0.0, float(image.shape[1]), float(image.shape[0]))
            crop, _ = context_crop(image, mask, self.context_scale)
            images += [image, crop, crop]
            prompts += [CAPTION_TASKS[0] + loc_tokens(box, image.shape[:2]), *CAPTION_TASKS[1:]]
        texts = self.florence.generate(images, prompts) if images else []
        out = []
        for k, (_, _, context) in enumerate(items):
            found = []
            for text, task in zip(texts[3 * k : 3 * k + 3], CAPTION_TASKS):
                found.append(caption_text(self.florence.parse(text, task, images[3 * k].shape[:2])))
            out.append(ordered_descriptions(context, found))
        return out
