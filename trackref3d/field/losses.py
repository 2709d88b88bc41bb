"""The Hybrid Training Strategy's losses as pure functions of tensors (METHOD.md, Stage 3).

- :func:`segmentation_loss`: BCE with logits between rendered logit images and pseudo masks.
- :func:`contrastive_loss`: the multi-positive contrastive loss over a pool of text embeddings.
- :func:`top_ratio` / :func:`select_top`: which Gaussians make a query's feature ``f_q``.
- :func:`positive_pairs`: the positives of each query among the pool, from identity sets.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor

# METHOD.md's defaults, declared with the training options (importable without torch).
from trackref3d.field.config import RATIO_DECAY, RATIO_EVERY, RATIO_FLOOR, RATIO_START, TAU


def segmentation_loss(logits: Tensor, targets: Tensor, pos_weight: float = 1.0) -> Tensor:
    """Mean binary cross-entropy with logits.

    Args:
        logits: (T, P) (or any shape) rendered logits, one row per query.
        targets: the pseudo masks, same shape, bool or float in [0, 1].
        pos_weight: weight of the positive term (1: plain BCE).

    Returns:
        A scalar: ``mean(-w y log sigmoid(x) - (1 - y) log(1 - sigmoid(x)))`` over every element.
    """
    if logits.shape != targets.shape:
        raise ValueError(f"logits {tuple(logits.shape)} and targets {tuple(targets.shape)} differ in shape")
    weight = None if pos_weight == 1.0 else torch.tensor(float(pos_weight), dtype=logits.dtype, device=logits.device)
    return F.binary_cross_entropy_with_logits(logits, targets.to(logits.dtype), pos_weight=weight)


def contrastive_loss(queries: Tensor, pool: Tensor, positives: Tensor, tau: float = TAU) -> Tensor:
    """Multi-positive contrastive loss, averaged over the queries that have a positive.

    ``L_q = -(1/|P_q|) sum_{p in P_q} log( exp(s(f_q, e_p)/tau) / sum_{e in D} exp(s(f_q, e)/tau) )``
    with ``s`` the cosine similarity.

    Args:
        queries: (T, C) query features ``f_q``.
        pool: (M, C) text embeddings of the pool D.
        positives: (T, M) bool, ``positives[q, m]``: pool text m is a positive of query q.
        tau: temperature (> 0).

    Returns:
        A scalar (0 when no query has a positive).
    """
    if tau <= 0:
        raise ValueError(f"tau must be > 0, got {tau}")
    if positives.shape != (queries.shape[0], pool.shape[0]):
        raise ValueError(f"positives is {tuple(positives.shape)}, expected ({queries.shape[0]}, {pool.shape[0]})")
    sim = F.normalize(queries, dim=-1) @ F.normalize(pool, dim=-1).T / tau
    log_p = torch.log_softmax(sim, dim=-1)
    pos = positives.to(log_p.dtype)
    count = pos.sum(dim=-1)
    has = count > 0
    if not bool(has.any()):
        return log_p.sum() * 0.0
    per_query = -(log_p * pos).sum(dim=-1)[has] / count[has]
    return per_query.mean()


def top_ratio(
    step: int, start: float = RATIO_START, decay: float = RATIO_DECAY, every: int = RATIO_EVERY, floor: float = RATIO_FLOOR
) -> float:
    """The share of Gaussians that make ``f_q`` at optimiser step ``step`` (0-based):
    ``max(floor, start * decay ** (step // every))``."""
    if step < 0:
        raise ValueError(f"step must be >= 0, got {step}")
    return max(float(floor), float(start) * float(decay) ** (int(step) // int(every)))


def select_top(responses: Tensor, ratio: float) -> Tensor:
    """(T, k) indices of the ``k = max(1, ceil(ratio * n))`` largest responses per query.

    Args:
        responses: (n, T) per-Gaussian responses ``r`` (n Gaussians, T queries).
        ratio: in (0, 1].
    """
    if not 0 < ratio <= 1:
        raise ValueError(f"ratio must be in (0, 1], got {ratio}")
    n = responses.shape[0]
    k = min(n, max(1, math.ceil(ratio * n)))
    return torch.topk(responses.detach().T, k, dim=1).indices


def positive_pairs(identities: Tensor) -> Tensor:
    """(T, T) bool: texts ``i`` and ``j`` are positives when they share an identity.

    Args:
        identities: (T, K) bool incidence, ``identities[t, k]``: text t belongs to identity k
            (a track for ``hts``, a category for ``descriptions-only``).
    """
    a = identities.to(torch.float32)
    return (a @ a.T) > 0
