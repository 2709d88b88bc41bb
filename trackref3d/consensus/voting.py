"""Trajectory voting (METHOD.md, Stage 2, step 3): a track's canonical identity.

For track T, each mask votes for the cluster name of its raw label, phi(c_t); the most frequent
name is the canonical label c*. Ties: the larger summed detection score of the tied names' votes,
then the shorter name, then the alphabetically first (fully deterministic, independent of the
order of the masks). Masks whose label is empty (phi = :data:`~trackref3d.consensus.clustering.ABSTAIN`)
abstain: they count in the track's size (so they lower its agreement) but vote for nothing. A
track whose every mask abstains gets the canonical label ``""`` and agreement 0.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from trackref3d.consensus.clustering import ABSTAIN, normalize_label


@dataclass(frozen=True)
class Vote:
    """The outcome of one track's vote.

    Attributes:
        winner: the canonical label (a cluster name; ``""`` when every mask abstained).
        agreement: share of the track's masks (abstentions included) voting for ``winner``, in
            [0, 1] (0 only when every mask abstained).
        score: summed detection score of the masks voting for ``winner``.
        label_histogram: raw label (as given) -> masks carrying it, most frequent first (then alphabetical).
        cluster_histogram: cluster name -> masks voting for it, most frequent first (then alphabetical);
            abstentions left out.
        cluster_scores: cluster name -> summed score of its votes.
    """

    winner: str
    agreement: float
    score: float
    label_histogram: dict[str, int]
    cluster_histogram: dict[str, int]
    cluster_scores: dict[str, float]


def _histogram(values: Sequence[str]) -> dict[str, int]:
    counts: dict[str, int] = {}
    for v in values:
        counts[v] = counts.get(v, 0) + 1
    return dict(sorted(counts.items(), key=lambda kv: (-kv[1], kv[0])))


def vote(labels: Sequence[str], scores: Sequence[float] | np.ndarray, phi: Mapping[str, str]) -> Vote:
    """The vote of one track over its masks' raw ``labels`` and detection ``scores`` (same length).

    ``phi`` maps raw labels to cluster names; a label phi lacks maps to its normalised self.
    ValueError for a length mismatch or non-finite scores. An empty track gives winner ``""``.
    """
    scores = np.asarray(scores, dtype=np.float64).reshape(-1)
    if len(labels) != scores.size:
        raise ValueError(f"vote: {len(labels)} labels but {scores.size} scores")
    if not np.isfinite(scores).all():
        raise ValueError("vote: scores must be finite")
    clusters = [phi.get(v, normalize_label(v)) for v in labels]
    counts: dict[str, int] = {}
    summed: dict[str, float] = {}
    for c, s in zip(clusters, scores.tolist()):
        if c == ABSTAIN:
            continue
        counts[c] = counts.get(c, 0) + 1
        summed[c] = summed.get(c, 0.0) + s
    if counts:
        winner = min(counts, key=lambda c: (-counts[c], -summed[c], len(c), c))
        agreement = counts[winner] / len(labels)
        score = summed[winner]
    else:
        winner, agreement, score = ABSTAIN, 0.0, 0.0
    return Vote(
        winner=winner,
        agreement=float(agreement),
        score=float(score),
        label_histogram=_histogram(list(labels)),
        cluster_histogram=_histogram([c for c in clusters if c != ABSTAIN]),
        cluster_scores={c: summed[c] for c in _histogram([c for c in clusters if c != ABSTAIN])},
    )
