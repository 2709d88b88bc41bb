"""Queries of a trained field: rendered masks for any camera, and the Gaussians a text selects.

- :func:`load_field` rebuilds the :class:`ReferringField` from a checkpoint and its scene.
- :class:`FieldPredictor`: ``predict_logits(camera, texts) -> (T, H, W)`` logits,
  ``predict(camera, texts) -> (T, H, W)`` probabilities (``>= 0.5`` is the mask),
  ``iter_predict(cameras, texts)`` one camera at a time, per-Gaussian ``responses(texts)`` and
  ``select(text)``. A view's query runs the field only on the Gaussians visible in it.
- :func:`load_predictor` is the entry point for evaluation and the service.

A query goes through four parts, each its own module:

1. **text resolution** (:mod:`trackref3d.field.resolve`): the texts the field runs for it, its own,
   the trained texts of the tracks a class or relational phrase names (with the lexical back-off, over
   the tracks of the dataset the field was trained on), its lexical variants (``lexicon``;
   :data:`DEFAULT_BACKOFF`) or the nearest training text (``nearest_text``). Both back-offs are arguments of each query, defaulting to the predictor's
   (:func:`load_predictor`'s ``lexicon`` and ``nearest_text``); a query's logits are the maximum over
   the texts it resolved to, its responses likewise.
2. **the field** on those texts, whose word features and per-Gaussian responses are kept in one
   :class:`~trackref3d.field.store.ResponseStore` bounded in bytes (``store_bytes``, default
   :data:`~trackref3d.field.store.STORE_BYTES`), as are the back-offs' look-ups.
3. **post-processing** (:mod:`trackref3d.field.postprocess`), an ordered list of steps
   (:attr:`FieldPredictor.steps`): the spatial median of the responses, then the calibration of the
   rendered logits.
4. **rendering** (:mod:`trackref3d.field.rendering`) through the view's cached contributions.

Logits are calibrated: training weighs a mask's pixels ``pos_weight`` times in the BCE
(:class:`~trackref3d.field.TrainConfig`), whose optimum is then the log-odds of the object plus
``log(pos_weight)``. Read as they are, a field trained with ``pos_weight=4`` marks every pixel that is a
fifth object (object borders, and pixels its noisy training masks only sometimes covered). The whole
of ``log(pos_weight)`` is right only where a field reached the BCE's optimum; a field that fits its
scene loosely (few steps, a tiny scene) has compressed logits that the whole correction empties. So
the offset added to rendered logits (:attr:`FieldPredictor.logit_offset`) is, by ``calibration``:

- ``field`` (:data:`~trackref3d.field.postprocess.DEFAULT_CALIBRATION`): the field's own, chosen at the end of its training on its
  training texts and views and stored in its checkpoint (:mod:`trackref3d.field.calibrate`); a
  checkpoint written before fields were calibrated gets the constant;
- ``constant``: minus :data:`~trackref3d.field.postprocess.CALIBRATION` (half) of ``log(pos_weight)``, a compromise between fields
  that fit well and fields that fit loosely.

The measurements are in ``docs/benchmarks.md#field`` ("Calibration of the logits" for the constant,
"Per-field calibration" for the choice between the two: ``benchmarks/field_bench.py`` on SynthRef seeds 0-4).

Each Gaussian's response is the median over its :data:`~trackref3d.field.smoothing.NEIGHBOURS` nearest
Gaussians (``neighbours``; :mod:`trackref3d.field.smoothing`), which removes isolated speckles.

Rendering has no background term, so a pixel no Gaussian covers has the same logit for every text:
:meth:`FieldPredictor.predict` gives probability 0 where the scene's accumulated opacity is below
``min_alpha`` (0.5: the pixel shows mostly background, which is no object).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from functools import partial

import numpy as np
import torch
from torch import Tensor

from trackref3d.errors import ConfigError
from trackref3d.field.backoff import LexicalBackoff, NearestTexts
from trackref3d.field.checkpoint import check_scene
from trackref3d.field.model import ReferringField, Texts
from trackref3d.field.postprocess import (
    DEFAULT_CALIBRATION,
    Calibration,
    NeighbourMedian,
    Step,
    check_calibration,
    choose_calibration,
    run_logits,
    run_responses,
)
from trackref3d.field.rendering import probabilities, render_logits
from trackref3d.field.resolve import Resolution, TextResolver, lazy_backoff
from trackref3d.field.smoothing import NEIGHBOURS, check_neighbours
from trackref3d.field.store import STORE_BYTES, ResponseStore
from trackref3d.field.texts import encode_words, lazy_track_rules
from trackref3d.field.tracks import TrackRules
from trackref3d.field.views import ViewCache
from trackref3d.language.lexicon import LEXICONS, Lexicon, load_lexicon
from trackref3d.perception.base import select_device
from trackref3d.scene.camera import Camera
from trackref3d.scene.scene import Scene

#: The query-time back-off's default lexicon (``load_predictor``, ``query``, ``eval``, the service's query).
#: ``wordnet`` raised held-out paraphrases and lexical queries on every labelling of
#: ``benchmarks/field_bench.py --seeds 0,1,2,3,4 --variants hts,hts-no-lexicon,hts-relation-aliases``
#: (``docs/benchmarks.md#lexicon``).
DEFAULT_BACKOFF = "wordnet"
#: Texts per forward pass (bounds memory: Gaussians x texts x words).
TEXT_CHUNK = 16
#: Gaussians per forward pass of a view's query (bounds memory: Gaussians x texts x words).
GAUSSIAN_CHUNK = 2**18
#: Texts whose raw responses over every Gaussian :meth:`FieldPredictor.keep_responses` holds at a time
#: (bounds its memory beside what it keeps: N x this x 4 bytes) while each Gaussian's embedding is
#: computed once for all of them.
KEEP_GROUP = 128
#: Bytes of whole views' contribution lists a predictor keeps in memory (about two 960x720 views
#: of a million Gaussians; every view of a SynthRef scene).
VIEW_CACHE_BYTES = 2**30


def _text_list(texts: Sequence[str]) -> list[str]:
    """``texts`` as a list; TypeError for one string (a common slip) or anything not a string,
    ConfigError for an empty one."""
    if isinstance(texts, str):
        raise TypeError("texts must be a sequence of strings, not one string")
    texts = list(texts)
    if any(not isinstance(t, str) for t in texts):
        raise TypeError("texts must be a sequence of strings")
    empty = [i for i, t in enumerate(texts) if not t.strip()]
    if empty:
        raise ConfigError("texts", f"query {empty[0]} is empty")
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


def _rows(values: Tensor, need: Tensor | None) -> Tensor:
    return values if need is None else values[need]


def _chunks(items: list, size: int) -> list[list]:
    return [items[i : i + size] for i in range(0, len(items), size)]


def _union(values: Tensor, rows: list[list[int]], dim: int) -> Tensor:
    """Per query the maximum of its answers' ``values`` along ``dim`` (``rows``: each query's indices)."""
    if all(len(r) == 1 for r in rows) and [r[0] for r in rows] == list(range(values.shape[dim])):
        return values
    out = values.index_select(dim, torch.tensor([r[0] for r in rows], device=values.device))  # one gather for all
    for j, r in enumerate(rows):
        if len(r) > 1:
            out.select(dim, j).copy_(values.index_select(dim, torch.tensor(r, device=values.device)).amax(dim))
    return out


def _flatten(resolved: list[Resolution]) -> tuple[list[str], list[list[int]]]:
    """The distinct texts to run for ``resolved`` and, per query, the indices of its answers among them."""
    flat: dict[str, int] = {}
    rows = [[flat.setdefault(a, len(flat)) for a in r.answers] for r in resolved]
    return list(flat), rows


class FieldPredictor:
    """A trained field ready for queries.

    Args:
        model: the field (on ``device``).
        encoder: the frozen text encoder it was trained with.
        scene: the scene whose Gaussians it lives on.
        state: the checkpoint dictionary (``seen``, ``texts``, training metadata); optional.
        device: where the field runs.
        cache_uri: optional folder for contribution lists of the cameras queried.
        local_dir: local mirror of a remote ``cache_uri`` (default: a temporary folder).
        backoff: the lexical back-off of the field's training texts, or a function building it on first
            use (None: none).
        nearest: the nearest-text back-off of the field's training texts (None: none).
        lexicon, nearest_text: whether a query uses each back-off when it does not say (default:
            whether the predictor has it).
        tracks: the rules resolving class and relational queries over the field's tracks, or a function
            building them over the lexicon (:func:`~trackref3d.field.texts.lazy_track_rules`), or None;
            they run with the lexical back-off (:mod:`trackref3d.field.resolve`).
        calibration: where the logit offset comes from (the module docstring): ``field`` takes the
            checkpoint's ``calibration`` when it records one, else the constant; or ``constant``.
        logit_offset: added to every rendered logit instead (default: from ``calibration``). Per-Gaussian
            responses are left as they are: the BCE supervises rendered pixels, not Gaussians.
        neighbours: each Gaussian's response is the median over this many nearest Gaussians, itself
            included (odd; default :data:`~trackref3d.field.smoothing.NEIGHBOURS`; 1: as computed).
        store: where word features and per-Gaussian responses are kept (default: a new
            :class:`~trackref3d.field.store.ResponseStore` of ``store_bytes``).
        store_bytes: the budget of that store (default :data:`~trackref3d.field.store.STORE_BYTES`).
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
        backoff: LexicalBackoff | Callable[[], LexicalBackoff | None] | None = None,
        nearest: NearestTexts | None = None,
        lexicon: bool | None = None,
        nearest_text: bool | None = None,
        tracks: TrackRules | Callable[[Lexicon], TrackRules | None] | None = None,
        calibration: str = DEFAULT_CALIBRATION,
        logit_offset: float | None = None,
        neighbours: int = NEIGHBOURS,
        store: ResponseStore | None = None,
        store_bytes: int = STORE_BYTES,
    ) -> None:
        self.model, self.encoder, self.scene = model, encoder, scene
        self.state = state or {}
        offset, source = choose_calibration(self.state, calibration)
        if logit_offset is not None:
            offset, source = float(logit_offset), "given"
        #: Where :attr:`logit_offset` came from: ``field`` (the checkpoint's calibration), ``constant`` or
        #: ``given`` (the ``logit_offset`` argument).
        self.calibration = source
        self.device = torch.device(device)
        if scene.gaussians is None:
            raise ConfigError(scene.uri, "the scene has no 3DGS model: the field lives on its Gaussians")
        self.views = ViewCache(scene.gaussians.to(self.device), cache_uri, local_dir=local_dir, max_bytes=VIEW_CACHE_BYTES)
        self.sentence_token = bool(self.state.get("config", {}).get("sentence_token", False))
        self.store = ResponseStore(store_bytes) if store is None else store
        texts = self.state.get("texts") or (nearest.texts if nearest is not None else [])
        self.resolver = TextResolver(
            texts, backoff=backoff, nearest=nearest, lexicon=lexicon, nearest_text=nearest_text, tracks=tracks
        )
        steps: list[Step] = []
        if check_neighbours(neighbours) > 1:
            steps.append(NeighbourMedian(model.means, neighbours))
        steps.append(Calibration(offset))
        #: The post-processing, in order: the neighbour median of responses (unless ``neighbours`` is 1),
        #: then the calibration of rendered logits.
        self.steps: list[Step] = steps
        self.neighbours = neighbours
        self.logit_offset = offset
        #: text -> (N,) responses after the response steps, kept on request (:meth:`keep_responses`).
        self._kept: dict[str, Tensor] = {}

    # ---- text resolution
    @property
    def backoff(self) -> LexicalBackoff | None:
        """The lexical back-off (built on first use), or None."""
        return self.resolver.backoff

    @property
    def nearest(self) -> NearestTexts | None:
        """The nearest-text back-off, or None."""
        return self.resolver.nearest

    @property
    def lexicon(self) -> bool:
        """Whether a query uses the lexical back-off when it does not say."""
        return self.resolver.lexicon

    @property
    def nearest_text(self) -> bool:
        """Whether a query uses the nearest-text back-off when it does not say."""
        return self.resolver.nearest_text

    def resolve(self, texts: Sequence[str], *, lexicon: bool | None = None, nearest_text: bool | None = None) -> list[Resolution]:
        """How each of ``texts`` is answered (:class:`~trackref3d.field.resolve.Resolution`); ``lexicon``
        and ``nearest_text`` turn each back-off on or off (None: the predictor's default)."""
        return self.resolver.resolve(_text_list(texts), lexicon=lexicon, nearest_text=nearest_text)

    def answers(self, text: str, *, lexicon: bool | None = None, nearest_text: bool | None = None) -> list[str]:
        """The texts the field runs for the query ``text``: its nearest training text when the nearest-text
        back-off finds one, else its lexical variants (the query first), else the query itself."""
        return list(self.resolve([text], lexicon=lexicon, nearest_text=nearest_text)[0].answers)

    # ---- the field, its results kept in the store
    def _encode(self, texts: list[str]) -> Texts:
        """The field's projection of ``texts`` (word features kept in the store per text)."""
        found: dict[str, tuple[Tensor, Tensor]] = {}
        for t in dict.fromkeys(texts):
            got = self.store.get(("words", t))
            if got is not None:
                found[t] = got
        todo = [t for t in dict.fromkeys(texts) if t not in found]
        if todo:
            cache = encode_words(self.encoder, todo, sentence_token=self.sentence_token, device=self.device)
            for i, t in enumerate(todo):
                n = int(cache.lengths[i])
                # copies: a slice would hold the whole batch's storage in the store
                found[t] = (cache.features[i, :n].clone(), cache.mask[i, :n].clone())
                self.store.put(("words", t), found[t])
        longest = max(len(found[t][1]) for t in texts)
        words = torch.zeros(len(texts), longest, self.model.text_dim, device=self.device)
        mask = torch.zeros(len(texts), longest, dtype=torch.bool, device=self.device)
        for i, t in enumerate(texts):
            f, m = found[t]
            words[i, : len(m)], mask[i, : len(m)] = f * m[:, None], m
        return self.model.encode_texts(words, mask)

    def _raw_responses(self, texts: list[str]) -> Tensor:
        """(N, T) responses of every Gaussian to ``texts`` as they are, kept in the store per text."""
        if not texts:
            return torch.zeros(self.model.num_gaussians, 0, device=self.device)
        found: dict[str, Tensor] = {}
        for t in dict.fromkeys(texts):
            got = self.store.get(("responses", t))
            if got is not None:
                found[t] = got
        todo = [t for t in dict.fromkeys(texts) if t not in found]
        for start in range(0, len(todo), TEXT_CHUNK):
            chunk = todo[start : start + TEXT_CHUNK]
            r = self.model.responses(self._encode(chunk)).r
            for i, t in enumerate(chunk):
                found[t] = r[:, i].contiguous()
                self.store.put(("responses", t), found[t])
        return torch.stack([found[t] for t in texts], dim=1)

    def _view_responses(self, texts: list[str], index: Tensor) -> Tensor:
        """(n, T) responses of the Gaussians ``index`` only (a view's visible ones and their neighbours),
        chunked over Gaussians; texts whose all-Gaussian responses are in the store reuse them."""
        out = torch.empty(len(index), len(texts), device=self.device)
        todo = []
        for i, t in enumerate(texts):
            kept = self.store.get(("responses", t))
            if kept is None:
                todo.append(i)
            else:
                out[:, i] = kept[index]
        batches = [(cols, self._encode([texts[i] for i in cols])) for cols in _chunks(todo, TEXT_CHUNK)]
        if batches:
            for g in range(0, len(index), GAUSSIAN_CHUNK):
                part = index[g : g + GAUSSIAN_CHUNK]
                h, q = self.model.gaussian_terms(part)  # once per chunk of Gaussians, for every batch of texts
                for cols, encoded in batches:
                    out[g : g + len(part), cols] = self.model.respond(encoded, h, q).r
        return out

    @torch.no_grad()
    def keep_responses(
        self, texts: Sequence[str], *, max_bytes: int, lexicon: bool | None = None, nearest_text: bool | None = None
    ) -> int:
        """Compute, for the texts ``texts`` resolve to, every Gaussian's responses after the response steps
        (the neighbour median) and keep them outside the store until :meth:`release_responses`, so that
        each further view of these texts only gathers and renders them (what an evaluation of many views
        wants). Texts are kept in order while their responses fit ``max_bytes`` (``N x 4`` bytes a text);
        the rest are computed per view as usual. Returns the number of texts kept."""
        resolved = self.resolve(_text_list(texts), lexicon=lexicon, nearest_text=nearest_text)
        flat = [t for t in dict.fromkeys(a for r in resolved for a in r.answers) if t not in self._kept]
        n = self.model.num_gaussians
        room = max(0, int(max_bytes) - sum(v.element_size() * v.nelement() for v in self._kept.values()))
        flat = flat[: room // (4 * n)]
        every = torch.arange(n, device=self.device)
        for group in _chunks(flat, KEEP_GROUP):
            raw = self._view_responses(group, every)
            for start in range(0, len(group), TEXT_CHUNK):  # the steps a batch of texts at a time (the median's gather)
                final = run_responses(self.steps, None, partial(_rows, raw[:, start : start + TEXT_CHUNK]))
                for j, t in enumerate(group[start : start + TEXT_CHUNK]):
                    self._kept[t] = final[:, j].contiguous()
        return len(flat)

    def release_responses(self) -> None:
        """Drop the responses :meth:`keep_responses` kept."""
        self._kept.clear()

    # ---- queries
    @torch.no_grad()
    def responses(
        self, texts: Sequence[str], index: Tensor | None = None, *, lexicon: bool | None = None, nearest_text: bool | None = None
    ) -> Tensor:
        """(n, T) per-Gaussian responses ``r`` (logits) of the Gaussians ``index`` (default all), after the
        response steps (the neighbour median); with back-off, per text the maximum over its answers.

        Responses do not depend on the camera: they are computed once per text over every Gaussian and
        kept in the store, so many views cost one pass per text.
        """
        resolved = self.resolve(texts, lexicon=lexicon, nearest_text=nearest_text)
        if not resolved:
            return torch.zeros(self.model.num_gaussians if index is None else len(index), 0, device=self.device)
        flat, rows = _flatten(resolved)
        raw = self._raw_responses(flat)
        if index is not None:
            index = index.to(self.device)
        values = run_responses(self.steps, index, lambda need: raw if need is None else raw[need])
        return _union(values, rows, 1)

    @torch.no_grad()
    def predict_logits(
        self, camera: Camera, texts: Sequence[str], *, lexicon: bool | None = None, nearest_text: bool | None = None
    ) -> Tensor:
        """(T, H, W) float32 rendered logits of ``texts`` in ``camera`` (with back-off, per text the
        maximum over its answers' logits, :meth:`answers`), after every post-processing step."""
        resolved = self.resolve(texts, lexicon=lexicon, nearest_text=nearest_text)
        view = self.views.get(camera)
        if not resolved:
            return torch.zeros(0, camera.height, camera.width, device=self.device)
        flat, rows = _flatten(resolved)
        visible = view.visible.to(self.device)
        r = torch.empty(len(visible), len(flat), device=self.device)
        todo = [i for i, t in enumerate(flat) if t not in self._kept]
        for i, t in enumerate(flat):
            if t in self._kept:
                r[:, i] = self._kept[t][visible]
        if todo:
            rest = [flat[i] for i in todo]
            r[:, todo] = run_responses(
                self.steps, visible, lambda need: self._view_responses(rest, visible if need is None else need)
            )
        return run_logits(self.steps, _union(render_logits(view, r, camera), rows, 0))

    def predict(
        self,
        camera: Camera,
        texts: Sequence[str],
        *,
        min_alpha: float = 0.5,
        lexicon: bool | None = None,
        nearest_text: bool | None = None,
    ) -> np.ndarray:
        """(T, H, W) float32 probabilities in [0, 1]; the mask is ``>= 0.5``.

        ``sigmoid`` of the rendered logits, and 0 where the scene's accumulated opacity is below
        ``min_alpha`` (pixels that show mostly background; their logit would be the same for any text).
        ``lexicon`` and ``nearest_text`` turn each back-off on or off (None: the predictor's default).
        """
        logits = self.predict_logits(camera, texts, lexicon=lexicon, nearest_text=nearest_text)
        return probabilities(logits, self.views.get(camera), camera, min_alpha)

    def iter_predict(
        self,
        cameras: Sequence[Camera],
        texts: Sequence[str],
        *,
        min_alpha: float = 0.5,
        lexicon: bool | None = None,
        nearest_text: bool | None = None,
    ) -> Iterator[np.ndarray]:
        """:meth:`predict` of every camera in turn: one (T, H, W) array at a time (memory of one view)."""
        texts = _text_list(texts)
        for camera in cameras:
            yield self.predict(camera, texts, min_alpha=min_alpha, lexicon=lexicon, nearest_text=nearest_text)

    def predict_many(
        self,
        cameras: Sequence[Camera],
        texts: Sequence[str],
        *,
        min_alpha: float = 0.5,
        lexicon: bool | None = None,
        nearest_text: bool | None = None,
    ) -> np.ndarray:
        """(V, T, H, W) probabilities for every camera (all of one size) and text (see :meth:`iter_predict`)."""
        return np.stack(list(self.iter_predict(cameras, texts, min_alpha=min_alpha, lexicon=lexicon, nearest_text=nearest_text)))

    @property
    def seen(self) -> Tensor:
        """(N,) bool: Gaussians some training view reached (all True when the checkpoint does not say)."""
        seen = self.state.get("seen")
        if seen is None:
            return torch.ones(self.model.num_gaussians, dtype=torch.bool, device=self.device)
        return seen.to(self.device).bool()

    def select(
        self, text: str, threshold: float = 0.5, *, lexicon: bool | None = None, nearest_text: bool | None = None
    ) -> Tensor:
        """(N,) bool: the Gaussians ``text`` selects: ``sigmoid(r_g) >= threshold`` among the Gaussians
        some training view reached (the others never received a gradient)."""
        if not 0 < threshold < 1:
            raise ConfigError("threshold", f"must be in (0, 1), got {threshold}")
        r = self.responses([text], lexicon=lexicon, nearest_text=nearest_text)[:, 0]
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
    store_bytes: int = STORE_BYTES,
    track_rules: bool = True,
    calibration: str = DEFAULT_CALIBRATION,
    logit_offset: float | None = None,
) -> FieldPredictor:
    """A :class:`FieldPredictor` for a checkpoint (any storage URI).

    Both back-offs are available to every query of the predictor (its ``lexicon`` and ``nearest_text``
    arguments); the ones here are the defaults of queries that do not say.

    Args:
        field_uri: the checkpoint written by training.
        scene_uri: the scene (default: where the checkpoint says it was trained).
        device: ``cpu``, ``cuda``, ... (default: CUDA when available).
        encoder: an already built text encoder (default: rebuilt from the checkpoint's spec).
        cache_uri: optional folder for the queried cameras' contribution lists.
        local_dir: local mirror of a remote ``cache_uri`` (default: a temporary folder).
        lexicon: the lexical back-off's default: ``wordnet`` (the default, :data:`DEFAULT_BACKOFF`),
            ``none`` (queries as they are unless one asks; a query asking loads :data:`DEFAULT_BACKOFF`)
            or a :class:`~trackref3d.language.lexicon.Lexicon` (used when asked). The lexicon is loaded
            when a query first needs it; a checkpoint that lists no training texts has no back-off.
        nearest_text: the nearest-text back-off's default (on; :class:`~trackref3d.field.backoff.NearestTexts`).
        store_bytes: the budget of the predictor's :class:`~trackref3d.field.store.ResponseStore`.
        track_rules: resolve class and relational queries over the field's tracks (with the lexical
            back-off; :mod:`trackref3d.field.tracks`), read from the dataset the checkpoint records
            when a query first needs them; False: never.
        calibration, logit_offset: the logit offset (:class:`FieldPredictor`): the field's own calibration
            by default, the constant for a checkpoint without one.
    """
    from trackref3d.perception.registry import load_text_encoder

    check_calibration(calibration)
    model, state, scene = load_field(field_uri, scene_uri=scene_uri, device=device)
    dev = model.features.device
    if encoder is None:
        encoder = load_text_encoder(state["text_encoder"]["spec"], device=str(dev))
    dim = int(getattr(encoder, "dim", model.text_dim))
    if dim != model.text_dim:
        raise ConfigError(field_uri, f"the text encoder gives {dim}-d words, the field was trained on {model.text_dim}-d")
    if isinstance(lexicon, Lexicon):
        source: Lexicon | str = lexicon
    else:
        name = "none" if lexicon is None else lexicon
        if name not in LEXICONS:
            load_lexicon(name)  # ConfigError naming the choices
        source = DEFAULT_BACKOFF if name == "none" else name
    texts = list(state.get("texts") or [])
    store = ResponseStore(store_bytes)
    backoff: Callable[[], LexicalBackoff | None] | None = None
    nearest: NearestTexts | None = None
    if texts:
        backoff = lazy_backoff(partial(load_lexicon, source), texts, store)
        nearest = NearestTexts(encoder, texts, memo=store)
    return FieldPredictor(
        model,
        encoder,
        scene,
        state=state,
        device=dev,
        cache_uri=cache_uri,
        local_dir=local_dir,
        backoff=backoff,
        nearest=nearest,
        lexicon=lexicon is not None and lexicon != "none",
        nearest_text=nearest_text,
        tracks=lazy_track_rules(state, store) if texts and track_rules else None,
        store=store,
        calibration=calibration,
        logit_offset=logit_offset,
    )
