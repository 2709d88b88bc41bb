"""The rendering ceiling of a per-Gaussian referring field: :class:`GaussianLabelPredictor`.

Each Gaussian carries a label (on SynthRef its true object, ``SynthRef.gaussian_object_ids``);
a text is answered with the indicator of its target objects' Gaussians, rendered through the
view's cached contributions (``sum_g w_pg [label_g in target]``, the blended weight of the
target's Gaussians at each pixel). No per-Gaussian field can do better than knowing every
Gaussian's object, so its mIoU is the ceiling any field rendered this way can reach. It knows
the answer to every text it is given: it is an upper bound, never a method.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Mapping, Sequence

import numpy as np
import torch

from trackref3d.errors import ConfigError
from trackref3d.render import Contributions, contributions
from trackref3d.scene import Camera, Scene


def _camera_key(camera: Camera) -> tuple:
    return (camera.width, camera.height, camera.fx, camera.fy, camera.cx, camera.cy, camera.world_to_camera.tobytes())


class GaussianLabelPredictor:
    """Answers texts with the rendered indicator of their target objects (a :class:`MaskPredictor`).

    Args:
        scene: a scene with its Gaussians.
        labels: ``(N,)`` integer label per Gaussian (0: background, never a target).
        vocabulary: ``text -> target labels``; the only texts it can answer.
        device: where the Gaussians, contributions and renders live (default: the cloud's).
        k: keep each pixel's ``k`` largest contributions (None: complete lists, the default);
            a cap lowers the ceiling, which measures what the cap costs.
        cache_size: views whose contributions are kept (least recently used dropped first).
        label: what the predictor is, as reports name it (default ``"rendering ceiling"``).
    """

    def __init__(
        self,
        scene: Scene,
        labels: np.ndarray,
        vocabulary: Mapping[str, Sequence[int]],
        *,
        device: str | torch.device | None = None,
        k: int | None = None,
        cache_size: int = 64,
        label: str = "rendering ceiling",
    ):
        if scene.gaussians is None:
            raise ConfigError(scene.uri, "the rendering ceiling needs the scene's Gaussians (a 3DGS .ply)")
        labels = np.asarray(labels)
        if labels.shape != (len(scene.gaussians),) or not np.issubdtype(labels.dtype, np.integer):
            raise ValueError(f"labels must be ({len(scene.gaussians)},) integers, got {labels.dtype} {labels.shape}")
        self.scene = scene
        self.device = torch.device(device) if device is not None else scene.gaussians.device
        self._gaussians = scene.gaussians.to(self.device)
        self._labels = torch.as_tensor(labels.astype(np.int64), device=self.device)
        self.vocabulary = {str(t): tuple(int(i) for i in ids) for t, ids in vocabulary.items()}
        self.k = k
        self.cache_size = int(cache_size)
        self.label = label
        self._cache: OrderedDict[tuple, Contributions] = OrderedDict()

    @classmethod
    def from_synthref(cls, synth, extra: Mapping[str, Sequence[int]] | None = None, **kwargs) -> GaussianLabelPredictor:
        """The ceiling on a SynthRef scene: Gaussians labelled with their true object.

        Its vocabulary: every category name (all its instances), every object's ``name``
        (``"red mug"``, when unique), descriptions and paraphrases; ``extra`` (e.g. a query
        file's texts and object ids) overrides them. A scene text with two different targets
        is a ConfigError (SynthRef drops ambiguous descriptions, so it does not happen).
        """
        vocab: dict[str, tuple[int, ...]] = {}
        fixed = {str(t): tuple(sorted(int(i) for i in ids)) for t, ids in (extra or {}).items()}

        def add(text: str, ids: Sequence[int], where: str) -> None:
            ids = tuple(sorted(int(i) for i in ids))
            if text in fixed:
                return
            if vocab.get(text, ids) != ids:
                raise ConfigError(where, f"the text {text!r} has two targets, objects {list(vocab[text])} and {list(ids)}")
            vocab[text] = ids

        for cat in dict.fromkeys(o.category for o in synth.objects):
            add(cat, [o.id for o in synth.objects if o.category == cat], synth.uri)
        names = [o.name for o in synth.objects]
        for o in synth.objects:
            if names.count(o.name) == 1:
                vocab.setdefault(o.name, (o.id,))
            for text in (*o.descriptions, *o.paraphrases):
                add(text, [o.id], synth.uri)
        return cls(synth.scene, synth.gaussian_object_ids(), {**vocab, **fixed}, **kwargs)

    def describe(self) -> dict:
        return {
            "name": "GaussianLabelPredictor",
            "label": f"{self.label} (each Gaussian labelled with its true object)",
            "kind": "oracle",
            "gaussians": len(self._gaussians),
            "k": self.k,
        }

    def contributions(self, camera: Camera) -> Contributions:
        """The view's complete contribution lists (computed once, then cached)."""
        key = _camera_key(camera)
        if key in self._cache:
            self._cache.move_to_end(key)
            return self._cache[key]
        with torch.no_grad():
            c = contributions(self._gaussians, camera, k=self.k)
        self._cache[key] = c
        while len(self._cache) > self.cache_size:
            self._cache.popitem(last=False)
        return c

    def indicators(self, texts: Sequence[str]) -> torch.Tensor:
        """(N, T) float32: 1 where the Gaussian's label is one of the text's targets."""
        missing = [t for t in texts if t not in self.vocabulary]
        if missing:
            raise ConfigError(
                "oracle", f"no ground-truth target for {missing[0]!r}: the ceiling answers only texts whose objects it is told"
            )
        cols = []
        for t in texts:
            ids = torch.as_tensor(self.vocabulary[t], dtype=torch.int64, device=self.device)
            cols.append(torch.isin(self._labels, ids) & (self._labels > 0))
        if not cols:
            return torch.zeros(len(self._labels), 0, dtype=torch.float32, device=self.device)
        return torch.stack(cols, dim=1).float()

    def predict(self, camera: Camera, texts: Sequence[str]) -> np.ndarray:
        """float32 ``(T, H, W)``: the blended weight of each text's target Gaussians per pixel."""
        texts = list(texts)
        if not texts:
            return np.zeros((0, camera.height, camera.width), np.float32)
        with torch.no_grad():
            maps = self.contributions(camera).render(self.indicators(texts))  # (H, W, T)
        return maps.permute(2, 0, 1).clamp(0.0, 1.0).cpu().numpy().astype(np.float32)
