"""The referring field's predictor as it was before its parts were split (text resolution, the
response store, post-processing steps, rendering): kept only as the reference the new
:class:`~trackref3d.field.predict.FieldPredictor` must match (``tests/test_field_predict.py``).

Copied unchanged but for the class names; its unbounded caches are why it was replaced.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence

import numpy as np
import torch
from torch import Tensor

from trackref3d.errors import ConfigError
from trackref3d.field.backoff import LexicalBackoff
from trackref3d.field.model import ReferringField
from trackref3d.field.postprocess import CALIBRATION
from trackref3d.field.predict import GAUSSIAN_CHUNK, TEXT_CHUNK, VIEW_CACHE_BYTES
from trackref3d.field.smoothing import NEIGHBOURS, check_neighbours, nearest_neighbours, neighbour_median
from trackref3d.field.texts import encode_words
from trackref3d.field.views import ViewCache
from trackref3d.scene.camera import Camera
from trackref3d.scene.scene import Scene

#: Bytes of per-Gaussian responses kept per predictor (responses do not depend on the camera).
RESPONSE_CACHE_BYTES = 2**27
#: Queries whose nearest training text a :class:`OldNearestTexts` remembers.
NEAREST_CACHE = 4096
MIN_SIMILARITY = 0.6


def _normal(text: str) -> str:
    return " ".join(text.lower().split())


def _text_list(texts: Sequence[str]) -> list[str]:
    """``texts`` as a list; TypeError for one string (a common slip) or anything not a string."""
    if isinstance(texts, str):
        raise TypeError("texts must be a sequence of strings, not one string")
    texts = list(texts)
    if any(not isinstance(t, str) for t in texts):
        raise TypeError("texts must be a sequence of strings")
    return texts


class OldFieldPredictor:
    """A trained field ready for queries.

    Args:
        model: the field (on ``device``).
        encoder: the frozen text encoder it was trained with.
        scene: the scene whose Gaussians it lives on.
        state: the checkpoint dictionary (``seen``, training metadata); optional.
        device: where the field runs.
        cache_uri: optional folder for contribution lists of the cameras queried.
        local_dir: local mirror of a remote ``cache_uri`` (default: a temporary folder).
        backoff: the lexical back-off of the field's training texts (None: none).
        nearest: the nearest-text back-off of the field's training texts (None: none). With neither,
            texts are queried as they are.
        logit_offset: added to every rendered logit (default ``-CALIBRATION * log(pos_weight)`` of the
            checkpoint's training configuration: the module docstring). Per-Gaussian responses are left as they are:
            the BCE supervises rendered pixels, not Gaussians.
        neighbours: each Gaussian's response is the median over this many nearest Gaussians, itself
            included (odd; default :data:`~trackref3d.field.smoothing.NEIGHBOURS`; 1: as computed).
    """

    def __init__(
        self,
        model: ReferringField,
        encoder,
        scene: Scene,
        *,
        state: dict | None = None,
        device: torch.device | str = "cpu",
        cache_uri: str | None = None,
        local_dir: str | None = None,
        backoff: LexicalBackoff | None = None,
        nearest: OldNearestTexts | None = None,
        logit_offset: float | None = None,
        neighbours: int = NEIGHBOURS,
    ) -> None:
        self.model, self.encoder, self.scene = model, encoder, scene
        self.backoff, self.nearest = backoff, nearest
        self.state = state or {}
        if logit_offset is None:
            logit_offset = -CALIBRATION * math.log(float(self.state.get("config", {}).get("pos_weight", 1.0)))
        self.logit_offset = float(logit_offset)
        self.neighbours = check_neighbours(neighbours)
        self._neighbour_index: Tensor | None = None  # (N, k), computed on the first query
        self.device = torch.device(device)
        if scene.gaussians is None:
            raise ConfigError(scene.uri, "the scene has no 3DGS model: the field lives on its Gaussians")
        self.views = ViewCache(scene.gaussians.to(self.device), cache_uri, local_dir=local_dir, max_bytes=VIEW_CACHE_BYTES)
        self._words: dict[str, tuple[Tensor, Tensor]] = {}
        self.sentence_token = bool(self.state.get("config", {}).get("sentence_token", False))
        self._responses: dict[str, Tensor] = {}
        self._cache_limit = max(TEXT_CHUNK, RESPONSE_CACHE_BYTES // (4 * model.num_gaussians))

    def _texts(self, texts: Sequence[str]):
        if isinstance(texts, str):
            raise TypeError("texts must be a sequence of strings, not one string")
        texts = [str(t) for t in texts]
        empty = [i for i, t in enumerate(texts) if not t.strip()]
        if empty:
            raise ConfigError("texts", f"query {empty[0]} is empty")
        todo = [t for t in dict.fromkeys(texts) if t not in self._words]
        if todo:
            cache = encode_words(self.encoder, todo, sentence_token=self.sentence_token, device=self.device)
            for i, t in enumerate(todo):
                n = int(cache.lengths[i])
                self._words[t] = (cache.features[i, :n], cache.mask[i, :n])
        longest = max(len(self._words[t][1]) for t in texts)
        words = torch.zeros(len(texts), longest, self.model.text_dim, device=self.device)
        mask = torch.zeros(len(texts), longest, dtype=torch.bool, device=self.device)
        for i, t in enumerate(texts):
            f, m = self._words[t]
            words[i, : len(m)], mask[i, : len(m)] = f * m[:, None], m
        return self.model.encode_texts(words, mask)

    def answers(self, text: str) -> list[str]:
        """The texts the field runs for the query ``text``: its nearest training text when the nearest-text
        back-off finds one, else its lexical variants (the query first), else the query itself."""
        variants = self.backoff.variants(text) if self.backoff is not None else [text]
        near = self.nearest.nearest(variants) if self.nearest is not None else None
        return [near] if near is not None else variants

    def _expand(self, texts: list[str]) -> tuple[list[str], list[list[int]]]:
        """The distinct texts to run for ``texts`` (:meth:`answers`) and, per text, the rows of its answers."""
        if self.backoff is None and self.nearest is None:
            return texts, [[i] for i in range(len(texts))]
        flat: dict[str, int] = {}
        rows = []
        for t in texts:
            rows.append([flat.setdefault(v, len(flat)) for v in self.answers(t)])
        return list(flat), rows

    @staticmethod
    def _union(values: Tensor, rows: list[list[int]], dim: int) -> Tensor:
        """Per text the maximum of its variants' ``values`` along ``dim``."""
        if all(len(r) == 1 for r in rows) and [r[0] for r in rows] == list(range(values.shape[dim])):
            return values
        return torch.stack([values.index_select(dim, torch.tensor(r, device=values.device)).amax(dim) for r in rows], dim)

    @torch.no_grad()
    def responses(self, texts: Sequence[str], index: Tensor | None = None) -> Tensor:
        """(n, T) per-Gaussian responses ``r`` (logits) of the Gaussians ``index`` (default all); with
        back-off, per text the maximum over its variants.

        Responses do not depend on the camera: they are computed once per text over every
        Gaussian and kept (up to about RESPONSE_CACHE_BYTES), so many views cost one pass per text.
        """
        texts = _text_list(texts)
        if (self.backoff is not None or self.nearest is not None) and texts:
            flat, rows = self._expand(texts)
            return self._union(self._smoothed(flat, index), rows, 1)
        return self._smoothed(texts, index)

    def _neighbourhoods(self, index: Tensor | None) -> Tensor:
        """(n, k) the nearest Gaussians of ``index`` (all when None), each itself first."""
        if self._neighbour_index is None:
            self._neighbour_index = nearest_neighbours(self.model.means, self.neighbours).to(self.device)
        return self._neighbour_index if index is None else self._neighbour_index[index.to(self.device)]

    def _smoothed(self, texts: list[str], index: Tensor | None) -> Tensor:
        """(n, T) the responses of the Gaussians ``index`` (all when None), each the median over its neighbours'."""
        if self.neighbours == 1 or not texts:
            return self._raw_responses(texts, index)
        return neighbour_median(self._raw_responses(texts, None), self._neighbourhoods(index))

    def _smoothed_view(self, texts: list[str], index: Tensor) -> Tensor:
        """:meth:`_smoothed` computing only the Gaussians ``index`` and their neighbours (a view's visible ones)."""
        if self.neighbours == 1 or not texts:
            return self._view_responses(texts, index)
        need, rows = torch.unique(self._neighbourhoods(index), return_inverse=True)
        return neighbour_median(self._view_responses(texts, need), rows)

    def _raw_responses(self, texts: list[str], index: Tensor | None) -> Tensor:
        """(n, T) responses of ``texts`` as they are (no back-off), cached per text."""
        todo = [t for t in dict.fromkeys(texts) if t not in self._responses]
        fresh: dict[str, Tensor] = {}
        for start in range(0, len(todo), TEXT_CHUNK):
            chunk = todo[start : start + TEXT_CHUNK]
            r = self.model.responses(self._texts(chunk)).r
            fresh.update({t: r[:, i] for i, t in enumerate(chunk)})
        for t, r in fresh.items():
            if len(self._responses) >= self._cache_limit:
                self._responses.pop(next(iter(self._responses)))
            self._responses[t] = r
        if not texts:
            return torch.zeros(self.model.num_gaussians if index is None else len(index), 0, device=self.device)
        r = torch.stack([fresh[t] if t in fresh else self._responses[t] for t in texts], dim=1)
        return r if index is None else r[index]

    @torch.no_grad()
    def _view_responses(self, texts: list[str], index: Tensor) -> Tensor:
        """(n, T) responses of the Gaussians ``index`` only (a view's visible ones), chunked over
        Gaussians; texts whose all-Gaussian responses are kept reuse them."""
        out = torch.empty(len(index), len(texts), device=self.device)
        todo = [i for i, t in enumerate(texts) if t not in self._responses]
        for i, t in enumerate(texts):
            if t in self._responses:
                out[:, i] = self._responses[t][index]
        for start in range(0, len(todo), TEXT_CHUNK):
            cols = todo[start : start + TEXT_CHUNK]
            encoded = self._texts([texts[i] for i in cols])
            for g in range(0, len(index), GAUSSIAN_CHUNK):
                part = index[g : g + GAUSSIAN_CHUNK]
                out[g : g + len(part), cols] = self.model.responses(encoded, part).r
        return out

    @torch.no_grad()
    def predict_logits(self, camera: Camera, texts: Sequence[str]) -> Tensor:
        """(T, H, W) float32 rendered logits of ``texts`` in ``camera`` (with back-off, per text the
        maximum over its answers' logits, :meth:`answers`)."""
        texts = _text_list(texts)
        view = self.views.get(camera)
        if not texts:
            return torch.zeros(0, camera.height, camera.width, device=self.device)
        flat, rows = self._expand(texts)
        r = self._smoothed_view(flat, view.visible)
        logits = self._union(view.render(r).reshape(len(flat), camera.height, camera.width), rows, 0)
        return logits + self.logit_offset

    def predict(self, camera: Camera, texts: Sequence[str], *, min_alpha: float = 0.5) -> np.ndarray:
        """(T, H, W) float32 probabilities in [0, 1]; the mask is ``>= 0.5``.

        ``sigmoid`` of the rendered logits, and 0 where the scene's accumulated opacity is below
        ``min_alpha`` (pixels that show mostly background; their logit would be the same for any text).
        """
        prob = torch.sigmoid(self.predict_logits(camera, texts))
        if min_alpha > 0:
            covered = (1.0 - self.views.get(camera).local.transmittance) >= min_alpha
            prob = prob * covered.reshape(1, camera.height, camera.width).to(prob.dtype)
        return prob.cpu().numpy().astype(np.float32)

    def iter_predict(self, cameras: Sequence[Camera], texts: Sequence[str], *, min_alpha: float = 0.5) -> Iterator[np.ndarray]:
        """:meth:`predict` of every camera in turn: one (T, H, W) array at a time (memory of one view)."""
        texts = _text_list(texts)
        for camera in cameras:
            yield self.predict(camera, texts, min_alpha=min_alpha)

    def predict_many(self, cameras: Sequence[Camera], texts: Sequence[str], *, min_alpha: float = 0.5) -> np.ndarray:
        """(V, T, H, W) probabilities for every camera (all of one size) and text (see :meth:`iter_predict`)."""
        return np.stack(list(self.iter_predict(cameras, texts, min_alpha=min_alpha)))

    @property
    def seen(self) -> Tensor:
        """(N,) bool: Gaussians some training view reached (all True when the checkpoint does not say)."""
        seen = self.state.get("seen")
        if seen is None:
            return torch.ones(self.model.num_gaussians, dtype=torch.bool, device=self.device)
        return seen.to(self.device).bool()

    def select(self, text: str, threshold: float = 0.5) -> Tensor:
        """(N,) bool: the Gaussians ``text`` selects: ``sigmoid(r_g) >= threshold`` among the Gaussians
        some training view reached (the others never received a gradient)."""
        if not 0 < threshold < 1:
            raise ConfigError("threshold", f"must be in (0, 1), got {threshold}")
        r = self.responses([text])[:, 0]
        return (torch.sigmoid(r) >= threshold) & self.seen


class OldNearestTexts:
    """The training text nearest to a query, for a field trained on ``texts``.

    A field answers its own training texts best (they are what its masks were fitted to), and a user
    rephrases them: "of the two cups, the one on the left" for "the left cup", "the box bigger in size
    than the white cup" for "the box larger than the white cup". The text encoder's sentence embeddings
    (mean-pooled, L2-normalised; all-MiniLM-L6-v2 by default, trained on paraphrase pairs) place such
    rephrasings next to each other. :meth:`nearest` gives the training text most similar to any of a
    query's candidates (the query and its lexical variants) when the cosine reaches ``min_similarity``,
    and None for a query that is itself a training text (case and spacing ignored) or that nothing
    trained resembles (it is answered as it is).

    Args:
        encoder: the field's frozen text encoder (``encode_sentences(texts) -> (B, D)``).
        texts: the field's training texts (its checkpoint's ``texts``).
        min_similarity: the least cosine similarity (default :data:`MIN_SIMILARITY`).
    """

    def __init__(self, encoder, texts: Sequence[str], min_similarity: float = MIN_SIMILARITY):
        if not -1.0 <= min_similarity <= 1.0:
            raise ValueError(f"min_similarity must be in [-1, 1], got {min_similarity}")
        self.encoder, self.min_similarity = encoder, float(min_similarity)
        self.texts = list(dict.fromkeys(t for t in texts if t.strip()))
        self._trained = {_normal(t) for t in self.texts}
        self._embeddings: torch.Tensor | None = None  # (T, D), computed on first use
        self._nearest: dict[tuple[str, ...], str | None] = {}

    def is_trained(self, text: str) -> bool:
        """Whether ``text`` is a training text (case and spacing ignored)."""
        return _normal(text) in self._trained

    def _encode(self, texts: Sequence[str]) -> torch.Tensor:
        emb = torch.as_tensor(self.encoder.encode_sentences(list(texts))).float().cpu()
        return torch.nn.functional.normalize(emb, dim=-1)

    def nearest(self, candidates: Sequence[str]) -> str | None:
        """The training text nearest to any of ``candidates`` (the query first), or None (see the class)."""
        key = tuple(candidates)
        if not key or not self.texts or self.is_trained(key[0]):
            return None
        if key not in self._nearest:
            if self._embeddings is None:
                self._embeddings = self._encode(self.texts)
            sims = self._encode(key) @ self._embeddings.T
            best = sims.max(dim=0).values
            j = int(best.argmax())
            if len(self._nearest) >= NEAREST_CACHE:
                self._nearest.pop(next(iter(self._nearest)))
            self._nearest[key] = self.texts[j] if float(best[j]) >= self.min_similarity else None
        return self._nearest[key]
