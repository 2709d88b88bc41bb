"""Synonymous clustering (METHOD.md, Stage 2, step 2): phi, raw label -> cluster name.

Every distinct raw label is embedded with the scene's :class:`~trackref3d.perception.base.TextEncoder`
(``encode_sentences``, L2-normalised); the distance between two labels is ``1 - cos``; average-linkage
agglomerative clustering (:func:`average_linkage_groups`, over SciPy's ``linkage``) groups them. Two
clusters merge while their average distance is **below** ``1 - tau_sem`` (never at or above it), so
with the paper's ``tau_sem = 0.85`` labels with cosine above 0.85 merge: "mug"/"coffee mug" (0.886
with MiniLM) do, "cup"/"coffee cup" (0.817) do not.

**Normalisation.** Labels are compared after :func:`normalize_label`: lower case, surrounding
whitespace stripped, inner runs of whitespace collapsed to one space ("  Coffee   Mug" -> "coffee
mug"). Labels equal after normalisation are one label; cluster names are normalised strings.

**Cluster names.** Each cluster is named by its shortest surface form (fewest characters, after
normalisation); ties go to the form carried by more detections (``counts``), then to the
alphabetically first.

**Empty labels.** A label that is empty after normalisation is never embedded nor a cluster name:
phi maps it to ``""`` (:data:`ABSTAIN`), and a mask carrying it abstains from voting.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping

import numpy as np

from trackref3d.errors import ConfigError
from trackref3d.perception.base import TextEncoder

#: What phi maps an empty label to: "no label" (such a mask abstains from voting).
ABSTAIN = ""

TAU_SEM = 0.85  # the paper's similarity threshold


def normalize_label(label: object) -> str:
    """``label`` as compared by the consensus: lower case, whitespace stripped and collapsed."""
    return " ".join(str(label).lower().split())


def check_tau(tau_sem: float, where: str = "tau_sem") -> float:
    """``tau_sem`` as a float in (0, 1]; ConfigError otherwise."""
    if isinstance(tau_sem, bool) or not isinstance(tau_sem, (int, float)) or not 0.0 < float(tau_sem) <= 1.0:
        raise ConfigError(where, f"tau_sem must be a cosine similarity in (0, 1], got {tau_sem!r}")
    return float(tau_sem)


def embed_labels(labels: Iterable[str], encoder: TextEncoder) -> dict[str, np.ndarray]:
    """Unit sentence embeddings of the distinct non-empty normalised ``labels``.

    Returns ``{normalised label: float64 (D,)}``, keys sorted alphabetically (so the result does
    not depend on the input order). The encoder's embeddings are re-normalised here (defensively);
    ValueError if the encoder returns the wrong number of rows or a zero or non-finite vector.
    """
    names = sorted({n for n in (normalize_label(v) for v in labels) if n})
    if not names:
        return {}
    raw = encoder.encode_sentences(names)
    if hasattr(raw, "detach"):  # a torch tensor (some encoders return arrays)
        emb = np.asarray(raw.detach().float().cpu().numpy(), dtype=np.float64)
    else:
        emb = np.asarray(raw, dtype=np.float64)
    if emb.ndim != 2 or emb.shape[0] != len(names):
        raise ValueError(f"text encoder {getattr(encoder, 'name', '?')!r}: {len(names)} labels gave embeddings {emb.shape}")
    norms = np.linalg.norm(emb, axis=1, keepdims=True)
    if not np.isfinite(emb).all() or (norms <= 0).any():
        raise ValueError(f"text encoder {getattr(encoder, 'name', '?')!r} returned a zero or non-finite embedding")
    emb = emb / norms
    return {n: emb[i] for i, n in enumerate(names)}


def cosine(embeddings: Mapping[str, np.ndarray], a: str, b: str) -> float:
    """Cosine similarity of two normalised labels present in ``embeddings``; 1.0 when equal."""
    if a == b:
        return 1.0
    return float(np.clip(embeddings[a] @ embeddings[b], -1.0, 1.0))


def _cluster_name(members: list[str], counts: Mapping[str, int]) -> str:
    return min(members, key=lambda m: (len(m), -int(counts.get(m, 0)), m))


def synonym_clusters(
    labels: Iterable[str],
    encoder: TextEncoder | None = None,
    *,
    tau_sem: float = TAU_SEM,
    counts: Mapping[str, int] | None = None,
    embeddings: Mapping[str, np.ndarray] | None = None,
) -> dict[str, str]:
    """phi: every label of ``labels`` (as given) -> its cluster name (a normalised label).

    Args:
        labels: raw labels (repeats allowed; they are counted when ``counts`` is None).
        encoder: the text encoder; may be None when ``embeddings`` is given.
        tau_sem: similarity threshold in (0, 1]; labels merge while their average cosine distance is
            below ``1 - tau_sem``.
        counts: normalised label -> number of detections carrying it (the name tie-break); default:
            the multiplicity in ``labels``.
        embeddings: precomputed :func:`embed_labels` output covering every non-empty label.

    Returns:
        ``{raw label: cluster name}``; empty labels map to :data:`ABSTAIN`. Deterministic: labels are
        clustered in alphabetical order of their normalised forms.
    """
    tau_sem = check_tau(tau_sem)
    raw = list(labels)
    if counts is None:
        tally: dict[str, int] = {}
        for v in raw:
            n = normalize_label(v)
            tally[n] = tally.get(n, 0) + 1
        counts = tally
    names = sorted({n for n in (normalize_label(v) for v in raw) if n})
    if embeddings is None:
        if encoder is None:
            raise ConfigError("synonym_clusters", "needs a text encoder or precomputed embeddings")
        embeddings = embed_labels(names, encoder)
    missing = [n for n in names if n not in embeddings]
    if missing:
        raise ValueError(f"synonym_clusters: no embedding for label(s) {missing[:5]}")
    name_of: dict[str, str] = {}
    if len(names) == 1:
        name_of[names[0]] = names[0]
    elif names:
        emb = np.stack([embeddings[n] for n in names])
        dist = np.clip(1.0 - emb @ emb.T, 0.0, 2.0)
        dist = (dist + dist.T) / 2.0
        np.fill_diagonal(dist, 0.0)
        ids = average_linkage_groups(dist, 1.0 - tau_sem)
        groups: dict[int, list[str]] = {}
        for n, k in zip(names, ids.tolist()):
            groups.setdefault(int(k), []).append(n)
        for members in groups.values():
            cluster = _cluster_name(members, counts)
            for m in members:
                name_of[m] = cluster
    return {v: name_of.get(normalize_label(v), ABSTAIN) for v in raw}


def average_linkage_groups(dist: np.ndarray, threshold: float) -> np.ndarray:
    """Flat clusters of average-linkage agglomerative clustering, merging while the distance between
    two clusters is below ``threshold`` (scikit-learn's ``AgglomerativeClustering(linkage="average",
    metric="precomputed", distance_threshold=threshold)``, without importing scikit-learn).

    Args:
        dist: (n, n) symmetric distances with a zero diagonal.
        threshold: merges at a distance at or above it are not made.

    Returns:
        (n,) int cluster id of each row, ids numbered by first appearance (0, 1, ...).
    """
    from scipy.cluster.hierarchy import linkage

    n = int(dist.shape[0])
    if n < 2:
        return np.zeros(n, dtype=np.intp)
    i, j = np.triu_indices(n, k=1)
    tree = linkage(np.asarray(dist)[i, j], method="average")
    # Average linkage never merges at a smaller distance than an earlier merge, so the merges below
    # the threshold are the tree's first ones: make them, leave the rest.
    made = int(np.count_nonzero(tree[:, 2] < threshold))
    parent = np.arange(n + made)
    for k in range(made):
        parent[int(tree[k, 0])] = parent[int(tree[k, 1])] = n + k
    first: dict[int, int] = {}  # each root's cluster id, by the first leaf under it
    ids = np.empty(n, dtype=np.intp)
    for leaf in range(n):
        node = leaf
        while parent[node] != node:
            node = parent[node]
        ids[leaf] = first.setdefault(int(node), len(first))
    return ids


def identity_clusters(labels: Iterable[str]) -> dict[str, str]:
    """phi for the no-clustering ablation: each label maps to its normalised self (empty: :data:`ABSTAIN`)."""
    return {v: normalize_label(v) for v in labels}


def cluster_members(phi: Mapping[str, str]) -> dict[str, list[str]]:
    """Cluster name -> its normalised member labels (sorted), from a phi; abstentions left out."""
    out: dict[str, set[str]] = {}
    for raw, name in phi.items():
        if name != ABSTAIN:
            out.setdefault(name, set()).add(normalize_label(raw))
    return {k: sorted(v) for k, v in sorted(out.items())}
