"""Queries of a trained field: rendered masks for any camera, and the Gaussians a text selects.

- :func:`load_field` rebuilds the :class:`ReferringField` from a checkpoint and its scene.
- :class:`FieldPredictor`: ``predict_logits(camera, texts) -> (T, H, W)`` logits,
  ``predict(camera, texts) -> (T, H, W)`` probabilities (``>= 0.5`` is the mask),
  ``iter_predict(cameras, texts)`` one camera at a time, per-Gaussian ``responses(texts)`` and
  ``select(text)``. A view's query runs the field only on the Gaussians visible in it.
- :func:`load_predictor` is the entry point for evaluation.
- **Lexical back-off** (``lexicon``; on by default, :data:`DEFAULT_BACKOFF`): a query word no training text contains is answered
  through the trained words the lexicon relates it to (:mod:`trackref3d.field.backoff`): the logits of a
  query are the maximum over its variants' logits, its responses likewise.
- **Nearest-text back-off** (``nearest_text``; on by default): a query that is not a training text is
  answered by the training text nearest to it or to one of its lexical variants, in the text encoder's
  sentence space, when their cosine similarity reaches
  :data:`~trackref3d.field.backoff.MIN_SIMILARITY` (:class:`~trackref3d.field.backoff.NearestTexts`).

Logits are calibrated: training weighs a mask's pixels ``pos_weight`` times in the BCE
(:class:`~trackref3d.field.TrainConfig`), whose optimum is then the log-odds of the object plus
``log(pos_weight)``. Read as they are, a field trained with ``pos_weight=4`` marks every pixel that is a
fifth object (object borders, and pixels its noisy training masks only sometimes covered). The
predictor subtracts :data:`CALIBRATION` (half) of ``log(pos_weight)`` from rendered logits
(:attr:`FieldPredictor.logit_offset`): the whole of it is right only where a field reached the BCE's
optimum, and a field that fits its scene loosely (few steps, a tiny scene) has compressed logits that
the whole correction empties. The measurements that chose half are in ``docs/benchmarks.md#field``
("Calibration of the logits": ``benchmarks/field_bench.py`` on SynthRef seeds 0-4).

Each Gaussian's response is the median over its :data:`~trackref3d.field.smoothing.NEIGHBOURS` nearest
Gaussians' (``neighbours``; :mod:`trackref3d.field.smoothing`), which removes isolated speckles.

Rendering has no background term, so a pixel no Gaussian covers has the same logit for every text:
:meth:`FieldPredictor.predict` gives probability 0 where the scene's accumulated opacity is below
``min_alpha`` (0.5: the pixel shows mostly background, which is no object).
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence

import numpy as np
import torch
from torch import Tensor

from trackref3d.errors import ConfigError
from trackref3d.field.backoff import LexicalBackoff, NearestTexts
from trackref3d.field.checkpoint import check_scene
from trackref3d.field.model import ReferringField
from trackref3d.field.smoothing import NEIGHBOURS, check_neighbours, nearest_neighbours, neighbour_median
from trackref3d.field.texts import encode_words
from trackref3d.field.views import ViewCache
from trackref3d.language.lexicon import Lexicon, load_lexicon
from trackref3d.perception.base import select_device
from trackref3d.scene.camera import Camera
from trackref3d.scene.scene import Scene

#: The query-time back-off's default lexicon (``load_predictor``, ``query``, ``eval``, the service's query).
#: ``wordnet`` raised held-out paraphrases and lexical queries on every labelling of
#: ``benchmarks/field_bench.py --seeds 0,1,2,3,4 --variants hts,hts-no-lexicon,hts-relation-aliases``
#: (``docs/benchmarks.md#lexicon``).
DEFAULT_BACKOFF = "wordnet"
#: The share of ``log(pos_weight)`` subtracted from rendered logits (:attr:`FieldPredictor.logit_offset`;
#: the module docstring says why half).
CALIBRATION = 0.5
#: Texts per forward pass (bounds memory: Gaussians x texts x words).
TEXT_CHUNK = 16
#: Gaussians per forward pass of a view's query (bounds memory: Gaussians x texts x words).
GAUSSIAN_CHUNK = 2**18
#: Bytes of per-Gaussian responses kept per predictor (responses do not depend on the camera).
RESPONSE_CACHE_BYTES = 2**27
#: Bytes of whole views' contribution lists a predictor keeps in memory (about two 960x720 views
#: of a million Gaussians; every view of a SynthRef scene).
VIEW_CACHE_BYTES = 2**30


def _text_list(texts: Sequence[str]) -> list[str]:
    """``texts`` as a list; TypeError for one string (a common slip) or anything not a string."""
    if isinstance(texts, str):
        raise TypeError("texts must be a sequence of strings, not one string")
    texts = list(texts)
    if any(not isinstance(t, str) for t in texts):
        raise TypeError("texts must be a sequence of strings")
    return texts


def build_field(state: dict, gaussians, device: torch.device, where: str) -> ReferringField:
    """The checkpoint's field over ``gaussians`` (checked against the recorded cloud)."""
    check_scene(state, gaussians, where)
    spec = state["model"]
    model = ReferringField(
        gaussians.means.to(device),
        spec["text_dim"],
        feature_dim=spec["feature_dim"],
        width=spec["width"],
        hidden=spec["hidden"],
        attn_dim=spec["attn_dim"],
    )
    model.load_state_dict({k: v.to(device) for k, v in state["state"].items()})
    return model.eval()


class FieldPredictor:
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
        nearest: NearestTexts | None = None,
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


def load_field(
    field_uri: str, scene: Scene | None = None, scene_uri: str | None = None, device: str | None = None
) -> tuple[ReferringField, dict, Scene]:
    """``(field, checkpoint state, scene)`` of the published field at ``field_uri``
    (:func:`~trackref3d.field.publish.load_published`: FieldNotPublishedError for one still training
    or interrupted); the scene is loaded from ``scene_uri`` or the checkpoint's record."""
    from trackref3d.field.publish import load_published
    from trackref3d.scene.scene import load_scene

    state = load_published(field_uri)
    if scene is None:
        uri = scene_uri or state["scene"].get("uri")
        if not uri:
            raise ConfigError(field_uri, "the checkpoint does not record its scene: pass the scene URI")
        scene = load_scene(uri)
    if scene.gaussians is None:
        raise ConfigError(scene.uri, "the scene has no 3DGS model: the field lives on its Gaussians")
    dev, _ = select_device(device, where="device")
    return build_field(state, scene.gaussians, dev, field_uri), state, scene


def load_predictor(
    field_uri: str,
    scene_uri: str | None = None,
    device: str | None = None,
    *,
    encoder=None,
    cache_uri: str | None = None,
    local_dir: str | None = None,
    lexicon: str | Lexicon | None = DEFAULT_BACKOFF,
    nearest_text: bool = True,
) -> FieldPredictor:
    """A :class:`FieldPredictor` for a checkpoint (any storage URI).

    Args:
        field_uri: the checkpoint written by training.
        scene_uri: the scene (default: where the checkpoint says it was trained).
        device: ``cpu``, ``cuda``, ... (default: CUDA when available).
        encoder: an already built text encoder (default: rebuilt from the checkpoint's spec).
        cache_uri: optional folder for the queried cameras' contribution lists.
        local_dir: local mirror of a remote ``cache_uri`` (default: a temporary folder).
        lexicon: the lexical back-off's lexicon: ``wordnet`` (the default, :data:`DEFAULT_BACKOFF`),
            ``none`` (queries as they are) or a
            :class:`~trackref3d.language.lexicon.Lexicon`; a checkpoint that lists no training texts has none.
        nearest_text: the nearest-text back-off (on by default; :class:`~trackref3d.field.backoff.NearestTexts`);
            a checkpoint that lists no training texts has none.
    """
    from trackref3d.perception.registry import load_text_encoder

    model, state, scene = load_field(field_uri, scene_uri=scene_uri, device=device)
    dev = model.features.device
    if encoder is None:
        encoder = load_text_encoder(state["text_encoder"]["spec"], device=str(dev))
    dim = int(getattr(encoder, "dim", model.text_dim))
    if dim != model.text_dim:
        raise ConfigError(field_uri, f"the text encoder gives {dim}-d words, the field was trained on {model.text_dim}-d")
    lex = load_lexicon(lexicon)
    backoff = LexicalBackoff(lex, state["texts"]) if lex is not None and state.get("texts") else None
    nearest = NearestTexts(encoder, state["texts"]) if nearest_text and state.get("texts") else None
    return FieldPredictor(
        model, encoder, scene, state=state, device=dev, cache_uri=cache_uri, local_dir=local_dir, backoff=backoff, nearest=nearest
    )
