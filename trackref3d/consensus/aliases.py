"""Aliases: the other names a track collected across its views, kept as extra positive texts.

A track's label histogram holds free paraphrases of its identity ("coffee mug", "mugs" for a mug)
next to noise ("container", "vase"). A candidate is every normalised raw label of the track and
every cluster name its labels map to, except the canonical label itself. Its **support** is the
number of the track's masks carrying it (a raw label) or voting for it (a cluster name; the larger
of the two when a string is both). A candidate is kept when all of these hold:

1. support >= ``min_views`` (default 2) and support >= ``min_share`` (default 0.05) of the track's masks;
2. cosine similarity to the canonical label >= ``min_similarity`` (default 0.6, with the scene's text
   encoder), so hypernyms and confusions with unrelated things drop out (the MiniLM cosines of such
   pairs: ``docs/benchmarks.md#lexicon``);
3. neither the candidate nor its cluster name is the canonical label of another track of the scene
   whose canonical label differs from this one's (a mug track does not take "cup" when the scene
   has a cup track; two mug tracks may share "coffee mug");
4. (scene level, :func:`scene_aliases`) no track of another canonical label keeps it as an alias
   too: "fruit" kept by an apple track and a banana track names neither, so both lose it.

Aliases are returned by decreasing support, then similarity, then alphabetically.

**By lexical relation** (``related`` given, :func:`scene_aliases` ``related``): for a track whose
canonical label has a lexicon sense, rule 2 becomes "the lexicon relates the candidate to the track's
sense (synonym, hypernym or hyponym)", whatever its cosine, so hypernyms the cosine rule misses are
kept and a confusion such as "vase" for a bottle, no relation of it, drops out; rule 3 spares a
hypernym (a "container" track of a false detection does not take the word from the bottle). Rule 4
then drops an alias only where the lexicon does not relate it to every track of the scene that kept
it (a hypernym may name several objects), and a hypernym alias is given to every track whose sense it
is a hypernym of, so its target is the union of the objects it names. Tracks without a sense keep
the cosine rule. ``LexiconConfig(aliases="relation")`` selects it; the default stays the cosine rule,
which measured better with ``benchmarks/field_bench.py --seeds 0,1,2,3,4 --variants
hts,hts-no-lexicon,hts-relation-aliases`` (``docs/benchmarks.md#lexicon``).

The thresholds' defaults were chosen with ``benchmarks/consensus_bench.py --seeds 5`` against
``--alias-min-share 0.1 --alias-min-similarity 0.5`` (not recorded exactly;
``docs/benchmarks.md#consensus``, "Keyframes, aliases, descriptions, time").
"""

from __future__ import annotations

from collections.abc import Callable, Collection, Mapping
from typing import NamedTuple

import numpy as np

from trackref3d.consensus.clustering import ABSTAIN, cosine, normalize_label
from trackref3d.errors import ConfigError

MIN_VIEWS = 2
MIN_SHARE = 0.05
MIN_SIMILARITY = 0.6


def check_alias_thresholds(min_views: int, min_share: float, min_similarity: float, where: str = "aliases") -> None:
    if isinstance(min_views, bool) or not isinstance(min_views, int) or min_views < 1:
        raise ConfigError(where, f"alias_min_views must be a whole number >= 1, got {min_views!r}")
    for name, v, lo in (("alias_min_share", min_share, 0.0), ("alias_min_similarity", min_similarity, -1.0)):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not lo <= float(v) <= 1.0:
            raise ConfigError(where, f"{name} must be a number in [{lo:g}, 1], got {v!r}")


def select_aliases(
    label_histogram: Mapping[str, int],
    canonical: str,
    phi: Mapping[str, str],
    embeddings: Mapping[str, np.ndarray],
    *,
    other_canonicals: Collection[str] = (),
    min_views: int = MIN_VIEWS,
    min_share: float = MIN_SHARE,
    min_similarity: float = MIN_SIMILARITY,
    relation: Callable[[str], str | None] | None = None,
) -> tuple[str, ...]:
    """The aliases of one track.

    Args:
        label_histogram: raw label -> number of the track's masks carrying it (all its masks, so the
            total is the track's size).
        canonical: the track's canonical label (a cluster name; ``""``: no aliases).
        phi: raw label -> cluster name (labels phi lacks map to their normalised selves).
        embeddings: normalised label -> unit embedding, for every candidate and the canonical label.
        other_canonicals: the canonical labels of the scene's other tracks.
        min_views, min_share, min_similarity: the thresholds of the module docstring.
        relation: ``relation(candidate)``, how the lexicon relates it to the track's sense (``synonym``,
            ``hypernym``, ``hyponym`` or None); given, it replaces the cosine rule, and rule 3 does not
            apply to a hypernym (module docstring).
    """
    check_alias_thresholds(min_views, min_share, min_similarity)
    total = sum(int(v) for v in label_histogram.values())
    if not canonical or total == 0:
        return ()
    raw_support: dict[str, int] = {}
    cluster_support: dict[str, int] = {}
    cluster_of: dict[str, str] = {}
    for raw, n in label_histogram.items():
        label, cluster = normalize_label(raw), phi.get(raw, normalize_label(raw))
        if not label or cluster == ABSTAIN:
            continue
        raw_support[label] = raw_support.get(label, 0) + int(n)
        cluster_support[cluster] = cluster_support.get(cluster, 0) + int(n)
        cluster_of[label] = cluster
    cluster_of.update({c: c for c in cluster_support})
    support = {k: max(raw_support.get(k, 0), cluster_support.get(k, 0)) for k in set(raw_support) | set(cluster_support)}
    taken = {normalize_label(c) for c in other_canonicals} - {canonical, ABSTAIN}
    kept: list[tuple[int, float, str]] = []
    for cand, n in support.items():
        if cand == canonical or n < min_views or n < min_share * total:
            continue
        rel = relation(cand) if relation is not None else None
        if (cand in taken or cluster_of[cand] in taken) and rel != "hypernym":
            continue
        if relation is not None:
            if rel is not None:
                known = cand in embeddings and canonical in embeddings
                kept.append((n, cosine(embeddings, cand, canonical) if known else 0.0, cand))
            continue
        if cand not in embeddings or canonical not in embeddings:
            raise ValueError(f"select_aliases: no embedding for {cand!r} or {canonical!r}")
        sim = cosine(embeddings, cand, canonical)
        if sim >= min_similarity:
            kept.append((n, sim, cand))
    return tuple(c for _, _, c in sorted(kept, key=lambda t: (-t[0], -t[1], t[2])))


class TrackLabels(NamedTuple):
    """What :func:`scene_aliases` needs of one track: its raw label histogram and canonical label."""

    label_histogram: Mapping[str, int]
    canonical: str


def scene_aliases(
    tracks: Mapping[int, TrackLabels],
    phi: Mapping[str, str],
    embeddings: Mapping[str, np.ndarray],
    *,
    min_views: int = MIN_VIEWS,
    min_share: float = MIN_SHARE,
    min_similarity: float = MIN_SIMILARITY,
    relation: Callable[[int, str], str | None] | None = None,
    sensed: Collection[int] = (),
) -> dict[int, tuple[str, ...]]:
    """The aliases of every track of a scene: :func:`select_aliases` per track (rules 1-3, the other
    tracks' canonical labels taken from ``tracks``), then rule 4: an alias kept by tracks of two or
    more canonical labels is dropped from all of them.

    ``relation(track_id, label)``: how the lexicon relates ``label`` to the track's sense (``synonym``,
    ``hypernym``, ``hyponym``; None when unrelated), called only for the tracks in ``sensed`` (those with a
    sense); given, aliases follow the lexical rules of the module docstring."""
    canonicals = {tid: t.canonical for tid, t in tracks.items()}
    labels = {normalize_label(c) for c in canonicals.values()}  # select_aliases ignores the track's own label
    found = {}
    for tid, t in tracks.items():
        rel = None if relation is None or tid not in sensed else (lambda c, tid=tid: relation(tid, c))
        found[tid] = select_aliases(
            t.label_histogram,
            t.canonical,
            phi,
            embeddings,
            other_canonicals=labels,
            min_views=min_views,
            min_share=min_share,
            min_similarity=min_similarity,
            relation=rel,
        )
    owners: dict[str, set[int]] = {}
    for tid, names in found.items():
        for a in names:
            owners.setdefault(a, set()).add(tid)

    def shared_ok(a: str) -> bool:
        if len({canonicals[t] for t in owners[a]}) == 1:
            return True
        return relation is not None and all(t in sensed and relation(t, a) is not None for t in owners[a])

    out = {tid: [a for a in names if shared_ok(a)] for tid, names in found.items()}
    if relation is not None:  # a hypernym names every object under it
        for a in sorted({a for names in out.values() for a in names}):
            for tid in tracks:
                if a not in out[tid] and a != canonicals[tid] and tid in sensed and relation(tid, a) == "hypernym":
                    out[tid].append(a)
    return {tid: tuple(names) for tid, names in out.items()}
