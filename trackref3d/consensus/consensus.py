"""The Trajectory-aware Semantic Consensus of one scene: :func:`run_consensus`.

Steps (METHOD.md, Stage 2, after tracking), each a function of its own module:

1. phi over every raw label of ``detections`` (:func:`~trackref3d.consensus.clustering.synonym_clusters`;
   the no-clustering ablation uses :func:`~trackref3d.consensus.clustering.identity_clusters`).
2. Per track, the vote over its masks (:func:`~trackref3d.consensus.voting.vote`): canonical label,
   agreement, histograms. With voting on, every mask of the track takes the canonical label (a mask
   with an empty label too). The **no-voting ablation** keeps each mask's own cluster label as its final
   label (``""`` for an empty one); the track-level ``canonical_label`` is still the vote's winner (its
   plurality label), used for aliases and descriptions.
3. Per track, the keyframe (:func:`~trackref3d.consensus.keyframe.select_keyframe`) over its masks'
   areas in capture order (RLE area; the box area when the detections carry no masks).
4. Senses (with a ``lexicon``, :meth:`~trackref3d.language.lexicon.Lexicon.sense`): per track the
   sense of its canonical label, picked with its label histogram, the glosses' similarity to the label
   and the scene's other canonical labels (the text encoder's sentence embeddings).
   Aliases (:func:`~trackref3d.consensus.aliases.select_aliases`), unless switched off: with a lexicon
   whose ``aliases`` rule is ``relation`` (not the default), by lexical relation to the track's sense.
5. Descriptions by the describer (default :class:`~trackref3d.consensus.describe.GeometryDescriber`),
   unless switched off; keyframe images come from ``images(view_id)`` when given; with a lexicon each
   subject's ``heads`` are its sense's synonyms, hypernyms and generic nouns. Only **confirmed**
   tracks are described and told to the describer: those seen in at least ``describe_min_views``
   views (default 2). A detector's false positive is typically seen once; described, it would become
   "the biggest object" and a landmark of the real tracks' descriptions ("the box behind the bottle"),
   false texts the field then trains on. DEVA likewise accepts a new object only once detected
   repeatedly. Unconfirmed tracks still get their vote, keyframe and aliases (their masks keep a
   label). The rule does not apply to the no-tracking ablation (``tracks.tracker == "none"``), where
   every track is one mask.

The **no-tracking ablation** is the caller's: pass ``TrackSet.singletons(view_ids, detections)``.

Bad input: empty ``detections`` (or no tracked mask) gives an empty :class:`Consensus`; views without
masks simply contribute none; empty labels abstain (clustering, voting); a track or assignment that
disagrees with ``detections`` is a ValueError naming the view and detection.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np

from trackref3d.consensus.aliases import (
    MIN_SHARE,
    MIN_SIMILARITY,
    MIN_VIEWS,
    TrackLabels,
    check_alias_thresholds,
    scene_aliases,
)
from trackref3d.consensus.clustering import (
    TAU_SEM,
    check_tau,
    embed_labels,
    identity_clusters,
    normalize_label,
    synonym_clusters,
)
from trackref3d.consensus.describe import Describer, GeometryDescriber, Subject, describe_tracks
from trackref3d.consensus.keyframe import SIGMA, check_sigma, check_strategy, select_keyframe, track_rng
from trackref3d.consensus.records import Consensus, MaskLabel, TrackConsensus
from trackref3d.consensus.voting import Vote, vote
from trackref3d.errors import ConfigError
from trackref3d.language.lexicon import Lexicon, Sense, encoder_similarity
from trackref3d.perception.base import TextEncoder, check_image
from trackref3d.perception.records import ViewDetections
from trackref3d.rle import decode
from trackref3d.tracking.records import UNTRACKED, TrackSet

WHERE = "consensus"
#: Views a track must be seen in to be described (step 5; see the module docstring).
DESCRIBE_MIN_VIEWS = 2


@dataclass(frozen=True)
class ConsensusConfig:
    """Parameters and ablation switches of :func:`run_consensus` (the paper's defaults).

    Attributes:
        tau_sem: synonym clustering's cosine threshold, in (0, 1].
        sigma: the keyframe weighting's width in pixels (> 0).
        keyframe: ``weighted``, ``max``, ``min``, ``median`` or ``random``.
        clustering: False: phi is the identity after normalisation (ablation).
        voting: False: each mask keeps its own cluster label (ablation).
        aliases: False: no aliases (ablation).
        alias_min_views, alias_min_share, alias_min_similarity: the alias rules
            (:mod:`trackref3d.consensus.aliases`).
        descriptions: False: no descriptions (and no images are read).
        describe_min_views: tracks seen in fewer views are neither described nor named in other
            tracks' descriptions (step 5; 1 describes every track).
        seed: seeds the ``random`` keyframe strategy (per track: ``(seed, track_id)``).
    """

    tau_sem: float = TAU_SEM
    sigma: float = SIGMA
    keyframe: str = "weighted"
    clustering: bool = True
    voting: bool = True
    aliases: bool = True
    alias_min_views: int = MIN_VIEWS
    alias_min_share: float = MIN_SHARE
    alias_min_similarity: float = MIN_SIMILARITY
    descriptions: bool = True
    describe_min_views: int = DESCRIBE_MIN_VIEWS
    seed: int = 0

    def __post_init__(self) -> None:
        check_tau(self.tau_sem, f"{WHERE}.tau_sem")
        check_sigma(self.sigma, f"{WHERE}.sigma")
        check_strategy(self.keyframe, f"{WHERE}.keyframe")
        for name in ("clustering", "voting", "aliases", "descriptions"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"{WHERE}.{name}", f"must be true or false, got {getattr(self, name)!r}")
        check_alias_thresholds(self.alias_min_views, self.alias_min_share, self.alias_min_similarity, f"{WHERE}.aliases")
        v = self.describe_min_views
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ConfigError(f"{WHERE}.describe_min_views", f"must be a whole number >= 1, got {v!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int):
            raise ConfigError(f"{WHERE}.seed", f"must be a whole number, got {self.seed!r}")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class _Mask:
    view_id: str
    det_id: int
    track_id: int
    label: str
    score: float
    area: float


def _collect(tracks: TrackSet, dets: Mapping[str, ViewDetections]) -> list[_Mask]:
    """Every tracked mask in capture order then det_id; ValueError where tracks and detections disagree."""
    order = {v: i for i, v in enumerate(tracks.view_ids)}
    unknown = [v for v in dets if v not in order]
    if unknown:
        raise ValueError(f"{WHERE}: detections of views the track set does not list: {unknown[:5]}")
    try:
        tracks.check(dets)
    except ValueError as exc:
        raise ValueError(f"{WHERE}: the tracks do not match the detections: {exc}") from exc
    for tid, t in tracks.tracks.items():
        for v, d in t.members:
            if v not in dets or not 0 <= d < len(dets[v]):
                raise ValueError(f"{WHERE}: track {tid} holds detection {d} of view {v!r}, which the detections lack")
    out = []
    for vid in tracks.view_ids:
        det = dets.get(vid)
        if det is None or len(det) == 0:
            continue
        a = tracks.assignment[vid]
        for d in np.flatnonzero(a != UNTRACKED).tolist():
            if det.masks is not None:
                area = float(det.masks[d].area())
            else:
                x1, y1, x2, y2 = (float(v) for v in det.boxes[d])
                area = max(0.0, x2 - x1) * max(0.0, y2 - y1)
            out.append(_Mask(vid, d, int(a[d]), det.labels[d], float(det.scores[d]), area))
    return out


def run_consensus(
    tracks: TrackSet,
    detections: Mapping[str, ViewDetections],
    *,
    encoder: TextEncoder,
    describer: Describer | None = None,
    images: Callable[[str], np.ndarray] | None = None,
    config: ConsensusConfig = ConsensusConfig(),
    lexicon: Lexicon | None = None,
) -> Consensus:
    """The consensus of one scene (see the module docstring).

    Args:
        tracks: the scene's tracks (any tracker; ``TrackSet.singletons`` for the no-tracking ablation).
        detections: view id -> its detections (labels, scores, masks); every view of ``tracks`` that has
            detections, at most the views ``tracks`` lists.
        encoder: text encoder for clustering and alias similarity (unused when both are switched off).
        describer: default :class:`~trackref3d.consensus.describe.GeometryDescriber`.
        images: view id -> RGB uint8 ``(H, W, 3)`` image, read for keyframes only; None: describers get no
            image (the geometry describer then names no colours).
        config: parameters and ablation switches.
        lexicon: senses, lexical aliases and description heads (None: none of them, and the result is
            the same as without this step).

    Returns:
        :class:`~trackref3d.consensus.records.Consensus`: ``tracks`` by id, ``clusters`` (phi over every raw
        label of ``detections``), ``masks`` (one per tracked mask, capture order then det_id), ``config``.
    """
    if not isinstance(config, ConsensusConfig):
        raise ConfigError(WHERE, f"config must be a ConsensusConfig, got {type(config).__name__}")
    dets = dict(detections)
    masks = _collect(tracks, dets)
    all_labels = [lab for d in dets.values() for lab in d.labels]
    need_embeddings = config.clustering or config.aliases or lexicon is not None
    embeddings = embed_labels(all_labels, encoder) if need_embeddings and all_labels else {}
    phi = _clusters(all_labels, embeddings, config)
    by_track: dict[int, list[_Mask]] = {}
    for m in masks:
        by_track.setdefault(m.track_id, []).append(m)
    votes = {tid: vote([m.label for m in ms], [m.score for m in ms], phi) for tid, ms in sorted(by_track.items())}
    keyframes = _keyframes(by_track, config)
    least = 1 if tracks.tracker == "none" else config.describe_min_views
    confirmed = {tid: v for tid, v in votes.items() if len(by_track[tid]) >= least}
    senses: dict[int, Sense] = {}
    if lexicon is not None:  # confirmed tracks only, as for descriptions: a false detection's words are false texts
        senses = _senses(lexicon, confirmed, encoder)
    aliases: dict[int, tuple[str, ...]] = {tid: () for tid in votes}
    if config.aliases:
        aliases = _aliases(votes, phi, embeddings, senses, lexicon, config)
    descriptions: Mapping[int, tuple[str, ...]] = {tid: () for tid in votes}
    describer_name = None
    if config.descriptions and votes:
        describer = describer if describer is not None else GeometryDescriber()
        describer_name = getattr(describer, "name", type(describer).__name__)
        subjects = _subjects(tracks, dets, confirmed, keyframes, aliases, images, senses)
        descriptions = describe_tracks(describer, subjects) if subjects else {}
    out_tracks = {
        tid: TrackConsensus(
            track_id=tid,
            canonical_label=v.winner,
            agreement=v.agreement,
            label_histogram=v.label_histogram,
            cluster_histogram=v.cluster_histogram,
            aliases=aliases[tid],
            keyframe_view=keyframes[tid].view_id,
            descriptions=tuple(descriptions.get(tid, ())),
            n_views=len(by_track[tid]),
            score=v.score,
            sense=senses.get(tid),
        )
        for tid, v in votes.items()
    }
    meta = {
        **config.to_dict(),
        "tracker": tracks.tracker,
        "encoder": getattr(encoder, "name", type(encoder).__name__) if need_embeddings else None,
        "describer": describer_name,
    }
    if lexicon is not None:  # absent without a lexicon, so such a consensus records what it did before
        meta["lexicon"] = {"source": lexicon.source, **lexicon.config.to_dict()}
    mask_labels = _mask_labels(masks, phi, votes, config.voting)
    return Consensus(tracks=out_tracks, clusters=dict(sorted(phi.items())), masks=mask_labels, config=meta)


def _clusters(all_labels: list[str], embeddings: Mapping[str, np.ndarray], config: ConsensusConfig) -> dict[str, str]:
    """Step 1: phi, raw label -> cluster name, over ``all_labels`` (every raw label of the scene, repeats
    included: they break ties between names of a cluster). ``embeddings``: each label's text embedding
    (read only with ``config.clustering``; switched off, phi is the normalisation)."""
    if not config.clustering:
        return identity_clusters(all_labels)
    counts: dict[str, int] = {}
    for lab in all_labels:
        n = normalize_label(lab)
        counts[n] = counts.get(n, 0) + 1
    return synonym_clusters(all_labels, tau_sem=config.tau_sem, counts=counts, embeddings=embeddings)


def _keyframes(by_track: Mapping[int, list[_Mask]], config: ConsensusConfig) -> dict[int, _Mask]:
    """Step 3: per track id, the mask of its keyframe, chosen from its masks' areas (``by_track``: each
    track's masks in capture order) by ``config.keyframe`` (``random`` seeded per ``(seed, track_id)``)."""
    keyframes: dict[int, _Mask] = {}
    for tid, ms in by_track.items():
        rng = track_rng(config.seed, tid) if config.keyframe == "random" else None
        keyframes[tid] = ms[select_keyframe([m.area for m in ms], config.keyframe, sigma=config.sigma, rng=rng)]
    return keyframes


def _aliases(
    votes: Mapping[int, Vote],
    phi: Mapping[str, str],
    embeddings: Mapping[str, np.ndarray],
    senses: Mapping[int, Sense],
    lexicon: Lexicon | None,
    config: ConsensusConfig,
) -> dict[int, tuple[str, ...]]:
    """Step 4: per track id (every key of ``votes``), its aliases by the rules of
    :func:`~trackref3d.consensus.aliases.scene_aliases` with ``config``'s thresholds; with a lexicon
    whose ``aliases`` rule is ``relation``, a sensed track's candidates are also judged by their lexical
    relation to its sense (``senses``: track id -> sense)."""
    relation_lexicon = lexicon if lexicon is not None and lexicon.config.aliases == "relation" else None
    return scene_aliases(
        {tid: TrackLabels(v.label_histogram, v.winner) for tid, v in votes.items()},
        phi,
        embeddings,
        min_views=config.alias_min_views,
        min_share=config.alias_min_share,
        min_similarity=config.alias_min_similarity,
        relation=(lambda tid, label: relation_lexicon.relation(label, senses[tid].offset))
        if relation_lexicon is not None
        else None,
        sensed=set(senses),
    )


def _mask_labels(masks: list[_Mask], phi: Mapping[str, str], votes: Mapping[int, Vote], voting: bool) -> list[MaskLabel]:
    """One :class:`MaskLabel` per tracked mask, in the order of ``masks``: its raw label, its cluster
    (``phi``, or the normalised label for one phi lacks) and its final label (the track's winner with
    ``voting``, else its own cluster)."""
    out = []
    for m in masks:
        cluster = phi.get(m.label, normalize_label(m.label))
        final = votes[m.track_id].winner if voting else cluster
        out.append(MaskLabel(m.view_id, m.det_id, m.track_id, m.label, cluster, final))
    return out


def _subjects(
    tracks: TrackSet,
    dets: Mapping[str, ViewDetections],
    votes: Mapping[int, Vote],
    keyframes: Mapping[int, _Mask],
    aliases: Mapping[int, tuple[str, ...]],
    images: Callable[[str], np.ndarray] | None,
    senses: Mapping[int, Sense],
) -> list[Subject]:
    cache: dict[str, np.ndarray] = {}
    out = []
    for tid, v in votes.items():
        key = keyframes[tid]
        det = dets[key.view_id]
        mask = decode(det.masks[key.det_id]) if det.masks is not None else None
        image = None
        if images is not None:
            if key.view_id not in cache:
                img = check_image(images(key.view_id), f"{WHERE}: image of view {key.view_id!r}")
                if img.shape[:2] != det.image_size:
                    raise ValueError(
                        f"{WHERE}: image of view {key.view_id!r} is {img.shape[1]}x{img.shape[0]}, "
                        f"its detections {det.width}x{det.height}"
                    )
                cache[key.view_id] = img
            image = cache[key.view_id]
        t = tracks.tracks[tid]
        heads = senses[tid].heads if tid in senses else ()
        out.append(Subject(tid, v.winner, key.view_id, mask, image, t.centroid, t.extent, aliases[tid], heads))
    return out


def _senses(lexicon: Lexicon, votes: Mapping[int, Vote], encoder: TextEncoder) -> dict[int, Sense]:
    """The sense of every track with a canonical label that has a physical sense (one pick per distinct
    canonical label and label histogram; the scene's other canonical labels are the context)."""
    similarity = encoder_similarity(encoder)
    cached: dict[str, list[float]] = {}

    def cosines(text: str, texts):  # the glosses of a label are compared with the same texts again and again
        key = "\x00".join([text, *texts])
        if key not in cached:
            cached[key] = [float(x) for x in similarity(text, texts)]
        return cached[key]

    labels = sorted({v.winner for v in votes.values() if v.winner})
    out = {}
    for tid, v in votes.items():
        if not v.winner:
            continue
        sense = lexicon.sense(v.winner, v.label_histogram, cosines, context=[c for c in labels if c != v.winner])
        if sense is not None:
            out[tid] = sense
    return out
