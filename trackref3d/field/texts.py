"""What the field trains on: every training text, its identities, and per view which texts
target which masks (METHOD.md Stage 3, "every text of a track, short or long, is a training
query for that track's mask").

Objectives:

- ``hts`` (Hybrid Training Strategy): the texts of a mask are its canonical label (the mask's
  own label when the consensus ran without voting), the track's aliases, the words of its lexicon
  sense when it has one (synonyms, hypernyms, plurals: :attr:`~trackref3d.language.lexicon.Sense.texts`)
  and all its descriptions; the identity of a text is the track (texts of one track are positives of
  each other).
- ``descriptions-only`` (the ReferSplat-style baseline): descriptions only; the identity is
  the track's category (texts of tracks with the same canonical label are positives). A
  description that only names the track ("the bowl", "a mug": an article and the canonical label,
  an alias or a word of its sense) is left out: ReferSplat trains on referring sentences, and such a text is the
  short category query that HTS adds (the geometry describer writes it for a category's only
  instance, so keeping it would hand the baseline HTS's category texts).

A text that several masks of a view carry (the canonical label ``mug`` of two mugs, the hypernym
``container`` of a bottle and a box, the plural ``mugs``) targets the union of those masks; a text
belongs to every identity that carries it.

A trained field's tracks (:func:`track_facts`, :func:`lazy_track_rules`): each track the training
took, with the training texts its masks carried, its sense and its geometry, read back from the
dataset the checkpoint records; the query rules of :mod:`trackref3d.field.tracks` resolve over them.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from trackref3d.dataset.records import ConsensusDataset, MaskRecord, TrackRecord
from trackref3d.dataset.store import mask_array, read_dataset, read_manifest
from trackref3d.errors import ConfigError, TrackRef3DError
from trackref3d.field.config import OBJECTIVES
from trackref3d.field.store import ResponseStore
from trackref3d.field.tracks import TrackFacts, TrackRules
from trackref3d.language.lexicon import Lexicon
from trackref3d.scene.resample import area_resample

log = logging.getLogger(__name__)


def check_objective(objective: str, where: str = "objective") -> str:
    if objective not in OBJECTIVES:
        raise ConfigError(where, f"unknown objective {objective!r} (choose from {', '.join(OBJECTIVES)})")
    return objective


def _clean(texts: Sequence[str | None]) -> list[str]:
    return list(dict.fromkeys(t.strip() for t in texts if t is not None and t.strip()))


_ARTICLES = ("the", "a", "an")


def names_only(text: str, names: Sequence[str]) -> bool:
    """Whether ``text`` is one of ``names`` with at most a leading article (case and spacing ignored):
    ``names_only("The  mug", ["mug"])`` is True, ``names_only("the red mug", ["mug"])`` False."""
    words = text.lower().split()
    if words[:1] and words[0] in _ARTICLES:
        words = words[1:]
    return " ".join(words) in {" ".join(n.lower().split()) for n in names}


def mask_texts(mask: MaskRecord, track: TrackRecord, objective: str, *, aliases: bool = True) -> list[str]:
    """The training texts of one mask of ``track`` under ``objective`` (stripped, no repeats, in order)."""
    lexical = track.sense.texts if track.sense is not None else ()
    if objective == "descriptions-only":
        names = [track.canonical_label, *track.aliases, *lexical]
        return [t for t in _clean(track.descriptions) if not names_only(t, names)]
    label = mask.canonical_label if mask.canonical_label is not None else track.canonical_label
    return _clean([label, *(track.aliases if aliases else ()), *lexical, *track.descriptions])


@dataclass
class ViewTargets:
    """The training queries of one view.

    Attributes:
        view_id: the view.
        masks: (K, H*W) bool, the view's tracked pseudo masks (flattened, row-major), or float32
            coverages in [0, 1] where the view trains at a working resolution (``sizes`` of
            :func:`training_texts`).
        text_ids: (T_v,) int64 indices into :attr:`TrainingTexts.texts` of the texts queried in this view.
        membership: (T_v, K) bool, which masks each text targets (its target is their union).
    """

    view_id: str
    masks: Tensor
    text_ids: Tensor
    membership: Tensor

    def targets(self, rows: Tensor, pixels: Tensor | None = None) -> Tensor:
        """(len(rows), H*W) float targets of the view's text rows ``rows`` (or (len(rows), S) at
        (S,) flat ``pixels``: only those columns of the masks are read)."""
        masks = self.masks if pixels is None else self.masks[:, pixels]
        return (self.membership[rows].to(torch.float32) @ masks.to(torch.float32)).clamp_max(1.0)


@dataclass
class TrainingTexts:
    """The training texts of a dataset under one objective.

    Attributes:
        objective: ``hts`` or ``descriptions-only``.
        texts: every distinct training text; its index is the text id.
        identities: identity names (``track:<id>`` for hts, ``category:<label>`` otherwise).
        incidence: (len(texts), len(identities)) bool: text t belongs to identity k.
        views: the per-view queries, in the order of the training views.
    """

    objective: str
    texts: list[str]
    identities: list[str]
    incidence: Tensor
    views: list[ViewTargets]

    @property
    def num_pairs(self) -> int:
        """(view, text) training pairs: what one epoch goes over."""
        return sum(len(v.text_ids) for v in self.views)


def training_texts(
    ds: ConsensusDataset,
    view_ids: Sequence[str],
    objective: str = "hts",
    *,
    aliases: bool = True,
    sizes: Mapping[str, tuple[int, int]] | None = None,
    min_views: int = 1,
) -> TrainingTexts:
    """The queries of ``ds`` on the training views ``view_ids`` (see the module docstring).

    ``sizes`` maps a view to the ``(height, width)`` it trains at when that is not its masks' size:
    its masks are then area-resampled (:func:`~trackref3d.scene.resample.area_resample`) one at a
    time into float32 coverages, so no view's full-resolution masks are all kept.
    Masks of untracked detections (track -1) and masks without an RLE are not used, nor the masks of
    tracks seen in fewer than ``min_views`` views (:attr:`~trackref3d.dataset.records.TrackRecord.n_views`;
    mostly a detector's false positives): like untracked ones, their pixels are negatives of every
    text. The minimum does not apply to a dataset labelled without tracking (tracker ``"none"``), where
    every track is one mask. Raises ConfigError when the views hold no usable query.
    """
    check_objective(objective)
    least = 1 if ds.tracking.get("tracker") == "none" else min_views
    tracks = {t.track_id: t for t in ds.tracks if t.n_views >= least}
    index: dict[str, int] = {}
    members: list[set[str]] = []
    views: list[ViewTargets] = []
    by_view: dict[str, list[MaskRecord]] = {}
    for m in ds.masks:
        by_view.setdefault(m.view_id, []).append(m)
    for vid in view_ids:
        masks: list[np.ndarray] = []
        text_rows: dict[int, set[int]] = {}  # text index -> rows of masks it describes
        size = (sizes or {}).get(vid)
        for m in by_view.get(vid, []):
            if m.track_id < 0 or m.rle is None or m.track_id not in tracks:
                continue
            track = tracks[m.track_id]
            texts = mask_texts(m, track, objective, aliases=aliases)
            if not texts:
                continue
            identity = f"track:{track.track_id}" if objective == "hts" else f"category:{track.canonical_label}"
            k = len(masks)
            full = mask_array(ds, m)
            if size is not None and tuple(size) != full.shape:
                h, w = size
                full = area_resample(full[None], (h, w))[0]
            masks.append(full.reshape(-1))
            for t in texts:
                if t not in index:
                    index[t] = len(index)
                    members.append(set())
                members[index[t]].add(identity)
                text_rows.setdefault(index[t], set()).add(k)
        if not masks:
            continue
        ids = sorted(text_rows)
        membership = np.zeros((len(ids), len(masks)), bool)
        for row, ti in enumerate(ids):
            membership[row, sorted(text_rows[ti])] = True
        views.append(
            ViewTargets(
                vid, torch.from_numpy(np.stack(masks)), torch.tensor(ids, dtype=torch.int64), torch.from_numpy(membership)
            )
        )
    if not views:
        raise ConfigError(
            f"{ds.name}/{ds.scene_id}",
            f"no tracked masks with {objective} texts in the {len(view_ids)} training views"
            + (f" (tracks seen in at least {least} views)" if least > 1 else ""),
        )
    identities = sorted(set().union(*members))
    col = {name: i for i, name in enumerate(identities)}
    incidence = torch.zeros(len(index), len(identities), dtype=torch.bool)
    for row, names in enumerate(members):
        incidence[row, [col[i] for i in names]] = True
    return TrainingTexts(objective, list(index), identities, incidence, views)


def track_facts(
    ds: ConsensusDataset,
    view_ids: Sequence[str],
    trained: Sequence[str],
    objective: str = "hts",
    *,
    aliases: bool = True,
    min_views: int = 1,
) -> list[TrackFacts]:
    """The tracks a field trained on ``ds`` (its training views ``view_ids``, objective and settings as
    :func:`training_texts` took them) knows, as :class:`~trackref3d.field.tracks.TrackFacts`: each with
    the texts of ``trained`` (the checkpoint's training texts) that its masks in those views carry, its
    sense's WordNet offset, centroid and extent. Tracks none of whose texts were trained are left out."""
    check_objective(objective)
    least = 1 if ds.tracking.get("tracker") == "none" else min_views
    known = set(trained)
    views = set(view_ids)
    carried: dict[int, dict[str, None]] = {}
    tracks = {t.track_id: t for t in ds.tracks if t.n_views >= least}
    for m in ds.masks:
        if m.view_id in views and m.rle is not None and m.track_id in tracks:
            said = mask_texts(m, tracks[m.track_id], objective, aliases=aliases)
            carried.setdefault(m.track_id, {}).update(dict.fromkeys(t for t in said if t in known))
    out = []
    for tid, texts in sorted(carried.items()):
        if texts:
            t = tracks[tid]
            sense = t.sense.offset if t.sense is not None else None
            out.append(TrackFacts(tid, t.canonical_label, tuple(texts), sense, t.centroid, t.extent))
    return out


def lazy_track_rules(state: dict, memo: ResponseStore | None = None) -> Callable[[Lexicon], TrackRules | None]:
    """A function building the :class:`~trackref3d.field.tracks.TrackRules` of a checkpoint's field over a
    lexicon: its tracks are read from the dataset the checkpoint records (its URI; the same content hash),
    with the texts of each that the field was trained on. None (the rules do not apply; logged) when
    the checkpoint lists no texts, or the dataset is not there or has changed since training."""

    def build(lexicon: Lexicon) -> TrackRules | None:
        recorded = state.get("dataset") or {}
        uri, texts = recorded.get("uri"), list(state.get("texts") or [])
        if not uri or not texts:
            return None
        try:
            if recorded.get("content_hash") not in (None, read_manifest(uri).get("content_hash")):
                log.warning("%s: changed since the field was trained; class and relation queries are off", uri)
                return None
            ds = read_dataset(uri)
        except TrackRef3DError as exc:
            log.warning("%s: class and relation queries are off (%s)", uri, exc)
            return None
        # read key by key: a checkpoint may record settings this version does not know
        config = state.get("config") or {}
        facts = track_facts(
            ds,
            list(state.get("views") or []),
            texts,
            str(config.get("objective", "hts")),
            aliases=bool(config.get("aliases", True)),
            min_views=int(config.get("min_track_views", 1)),
        )
        return TrackRules(facts, lexicon, memo)

    return build


@dataclass
class WordCache:
    """Frozen word features of a list of texts, computed once.

    Attributes:
        features: (T, L, D) float32 word features (zero at padding), L the longest text.
        mask: (T, L) bool, False at padding.
        lengths: (T,) int64 position of each text's last token plus one.
    """

    features: Tensor
    mask: Tensor
    lengths: Tensor

    def batch(self, ids: Tensor, device: torch.device | str | None = None) -> tuple[Tensor, Tensor]:
        """``(words (B, L_b, D), mask (B, L_b))`` for text ids ``ids``, trimmed to their longest."""
        ids = ids.to(self.features.device)
        longest = int(self.lengths[ids].max()) if len(ids) else 1
        words, mask = self.features[ids, :longest], self.mask[ids, :longest]
        return (words, mask) if device is None else (words.to(device), mask.to(device))


def encode_words(
    encoder, texts: Sequence[str], *, sentence_token: bool = False, batch_size: int = 64, device: torch.device | str = "cpu"
) -> WordCache:
    """Word features of ``texts`` from a frozen :class:`~trackref3d.perception.base.TextEncoder`.

    With ``sentence_token`` every text gets one more token in front: the mean of its word features
    (the encoder's own mean-pooled sentence feature, before normalisation).
    """
    texts = list(texts)
    if not texts:
        raise ValueError("no texts to encode")
    chunks = []
    with torch.no_grad():
        for start in range(0, len(texts), batch_size):
            feats, mask = encoder.encode_words(texts[start : start + batch_size])
            feats, mask = feats.detach().float().to(device), mask.detach().bool().to(device)
            feats = feats * mask[..., None]
            if sentence_token:
                pooled = feats.sum(dim=1) / mask.sum(dim=1, keepdim=True).clamp_min(1)
                feats = torch.cat([pooled[:, None], feats], dim=1)
                mask = torch.cat([torch.ones_like(mask[:, :1]), mask], dim=1)
            chunks.append((feats, mask))
    longest = max(f.shape[1] for f, _ in chunks)
    dim = chunks[0][0].shape[2]
    features = torch.zeros(len(texts), longest, dim, device=device)
    mask = torch.zeros(len(texts), longest, dtype=torch.bool, device=device)
    row = 0
    for f, m in chunks:
        features[row : row + len(f), : f.shape[1]] = f
        mask[row : row + len(f), : f.shape[1]] = m
        row += len(f)
    positions = torch.arange(1, longest + 1, device=device)
    return WordCache(features, mask, (mask * positions).max(dim=1).values.to(torch.int64))
