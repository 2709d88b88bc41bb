"""Any local ``transformers`` image-text-to-text model as a captioner (``vlm:/path?prompt=...``).

Loaded with ``AutoProcessor`` + ``AutoModelForImageTextToText`` from local files only; used
only when a path is given. The object is shown as a context crop around its mask
(``context_scale`` times its box); the prompt goes through the processor's chat template.
``prompt`` may contain ``{label}``, replaced by the ``context`` passed to ``describe`` (or
"object"). The answer is split into lines (list markers removed), one description per line,
and returned short to long.
"""

from __future__ import annotations

import re
from collections.abc import Sequence

import numpy as np

from trackref3d.errors import ConfigError
from trackref3d.perception.base import check_image, context_crop, select_device
from trackref3d.perception.weights import CONFIG, PROCESSOR, WEIGHTS, require_files, resolve_model_dir

DEFAULT_PROMPT = (
    "Describe the {label} in the centre of this image at three levels of detail, one per line: "
    "its category; its colour, material and shape; and where it is relative to nearby objects."
)
_BULLET = re.compile(r"^\s*(?:[-*\u2022]|\d+[.)]|[A-Za-z][.)])\s*")


def split_descriptions(text: str) -> list[str]:
    """Non-empty lines of ``text`` without list markers, de-duplicated, sorted short to long."""
    lines = [_BULLET.sub("", ln).strip() for ln in str(text).splitlines()]
    return sorted(dict.fromkeys(ln for ln in lines if ln), key=len)


class VlmCaptioner:
    def __init__(
        self,
        path: str,
        *,
        where: str | None = None,
        prompt: str = DEFAULT_PROMPT,
        max_new_tokens: int = 128,
        context_scale: float = 2.0,
        device: str | None = None,
        dtype: str | None = None,
    ):
        import torch
        from transformers import AutoModelForImageTextToText, AutoProcessor

        self.where = where or f"vlm:{path}"
        self.model_dir = resolve_model_dir(path, where=self.where)
        require_files(self.model_dir, [CONFIG, WEIGHTS, PROCESSOR], where=self.where)
        if not str(prompt).strip():
            raise ConfigError(self.where, "prompt must not be empty")
        if int(max_new_tokens) < 1 or float(context_scale) < 1.0:
            raise ConfigError(self.where, "max_new_tokens must be >= 1 and context_scale >= 1")
        self.prompt, self.max_new_tokens, self.context_scale = str(prompt), int(max_new_tokens), float(context_scale)
        self.device, self.dtype = select_device(device, dtype, where=self.where)
        try:
            self.processor = AutoProcessor.from_pretrained(str(self.model_dir), local_files_only=True)
            model = AutoModelForImageTextToText.from_pretrained(str(self.model_dir), local_files_only=True, dtype=self.dtype)
        except (OSError, ValueError, KeyError, TypeError, ImportError) as exc:
            raise ConfigError(self.where, f"cannot load an image-text-to-text model from {self.model_dir}: {exc}") from exc
        self.model = model.to(self.device).eval()
        self._torch = torch

    def describe(self, image: np.ndarray, mask: np.ndarray, context: str | None = None) -> list[str]:
        return self.describe_batch([(image, mask, context)])[0]

    def describe_batch(self, items: Sequence[tuple[np.ndarray, np.ndarray, str | None]]) -> list[list[str]]:
        out = []
        for k, (image, mask, context) in enumerate(items):
            image = check_image(image, f"{self.where} image {k}")
            mask = np.asarray(mask, dtype=bool)
            if mask.shape != image.shape[:2]:
                raise ValueError(f"{self.where}: mask {mask.shape} does not match image {image.shape[:2]}")
            crop, _ = context_crop(image, mask, self.context_scale)
            text = self.prompt.replace("{label}", context or "object")
            messages = [{"role": "user", "content": [{"type": "image"}, {"type": "text", "text": text}]}]
            chat = self.processor.apply_chat_template(messages, add_generation_prompt=True)
            inputs = self.processor(text=chat, images=[crop], return_tensors="pt")
            inputs = {
                k: (v.to(self.device, self.dtype) if v.is_floating_point() else v.to(self.device)) for k, v in inputs.items()
            }
            with self._torch.inference_mode():
                ids = self.model.generate(**inputs, max_new_tokens=self.max_new_tokens, do_sample=False)
            answer = self.processor.batch_decode(ids[:, inputs["input_ids"].shape[1] :], skip_special_tokens=True)[0]
            found = ([context] if context else []) + split_descriptions(answer)
            out.append(sorted(dict.fromkeys(found), key=len))
        return out
