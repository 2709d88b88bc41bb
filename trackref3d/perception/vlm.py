"""Any local ``transformers`` image-text-to-text model as a captioner (``vlm:/path?prompt=...``).

Loaded with ``AutoProcessor`` + ``AutoModelForImageTextToText`` from local files only; used
only when a path is given. The object is shown as a context crop around its mask
(``context_scale`` times its box); the prompt goes through the processor's chat template.
``prompt`` may contain ``{label}``, replaced by the ``context`` passed to ``describe`` (or
"object"). The answer is split into lines (list markers removed), one description per line;
the result is the context (when given) followed by the descriptions, short to long.

The processor must be a multimodal one with a tokenizer and a chat template (checked at
load). The rendered chat is tokenised without the tokenizer's own special tokens when it
already starts with the BOS token (as ``apply_chat_template(tokenize=True)`` does), so
Llama-style tokenizers do not get a second BOS. Floating inputs (``pixel_values``) are cast
to the model's dtype. Decoder-only models return the prompt before the answer; it is cut off.
"""

from __future__ import annotations

import re
from collections.abc import Sequence

import numpy as np

from trackref3d.errors import ConfigError
from trackref3d.perception.base import check_image, context_crop, ordered_descriptions, select_device
from trackref3d.perception.weights import CONFIG, PROCESSOR, WEIGHTS, from_local, require_files, resolve_model_dir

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
        what = "an image-text-to-text model"
        self.processor = from_local(AutoProcessor, self.model_dir, where=self.where, what=what)
        model = from_local(AutoModelForImageTextToText, self.model_dir, where=self.where, what=what, dtype=self.dtype)
        tokenizer = getattr(self.processor, "tokenizer", None)
        if tokenizer is None or not callable(getattr(self.processor, "apply_chat_template", None)):
            raise ConfigError(
                self.where,
                f"{self.model_dir}: {type(self.processor).__name__} is not a multimodal processor with a tokenizer "
                "(needs processor_config.json and the tokenizer files)",
            )
        if not (getattr(self.processor, "chat_template", None) or getattr(tokenizer, "chat_template", None)):
            raise ConfigError(
                self.where,
                f"{self.model_dir}: the processor has no chat template (chat_template.jinja or chat_template in "
                "processor_config.json / tokenizer_config.json); a vlm captioner needs an instruction-tuned model",
            )
        if getattr(model.config, "is_encoder_decoder", False):
            raise ConfigError(
                self.where, f"{self.model_dir}: {type(model).__name__} is encoder-decoder; vlm needs a chat (decoder-only) model"
            )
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
            inputs = self.model_inputs(crop, self.prompt.replace("{label}", context or "object"))
            with self._torch.inference_mode():
                ids = self.model.generate(**inputs, max_new_tokens=self.max_new_tokens, do_sample=False)
            answer = self.processor.batch_decode(ids[:, inputs["input_ids"].shape[1] :], skip_special_tokens=True)[0]
            out.append(ordered_descriptions(context, split_descriptions(answer)))
        return out

    def model_inputs(self, crop: np.ndarray, text: str) -> dict:
        """Processor outputs for one image and one user message, on the model's device (floats in its dtype)."""
        messages = [{"role": "user", "content": [{"type": "image"}, {"type": "text", "text": text}]}]
        try:
            chat = self.processor.apply_chat_template(messages, add_generation_prompt=True, tokenize=False)
        except (ValueError, TypeError, KeyError) as exc:
            raise ConfigError(self.where, f"{self.model_dir}: cannot apply the chat template: {exc}") from exc
        bos = getattr(self.processor.tokenizer, "bos_token", None)
        kwargs = {"add_special_tokens": False} if bos and chat.startswith(bos) else {}
        inputs = self.processor(text=chat, images=[crop], return_tensors="pt", **kwargs)
        return {
            k: (v.to(self.device, self.dtype) if v.is_floating_point() else v.to(self.device))
            for k, v in inputs.items()
            if hasattr(v, "is_floating_point")
        }
