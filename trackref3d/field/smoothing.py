"""Spatial median of per-Gaussian responses: each Gaussian answers with the median over its nearest
Gaussians (itself included), so an isolated Gaussian that responds unlike its neighbours is outvoted.

A field trained at a working resolution fits a few hundred pixels per object and view; at a query's full
resolution single small Gaussians whose features were fitted badly show as speckles on other objects,
which the median removes. Its effect on the 1.12M-Gaussian SynthRef room and on SynthRef's small scenes
is in ``docs/benchmarks.md#field`` ("Spatial median": ``benchmarks/field_bench.py`` against
``FieldPredictor(neighbours=1)``, the exact command not recorded). An odd count makes the median one
of the values (torch's median of an even count is the lower middle one, a bias towards "no").

Neighbours are by distance between centres (scipy's k-d tree), computed once per cloud: ``N x k`` int64
indices (72 MB for a million Gaussians, k = 9; the time they take: the same entry).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

#: Gaussians (itself included) whose median a Gaussian's response becomes (1: no smoothing).
NEIGHBOURS = 9
#: Rows of (rows, k, texts) gathered at a time.
ROW_CHUNK = 2**16


def check_neighbours(k: int) -> int:
    """``k`` when it is an odd whole number >= 1, else ValueError."""
    if isinstance(k, bool) or not isinstance(k, int) or k < 1 or k % 2 == 0:
        raise ValueError(f"neighbours must be an odd whole number >= 1 (a median of its values), got {k!r}")
    return k


def nearest_neighbours(means: Tensor, k: int = NEIGHBOURS) -> Tensor:
    """(N, k') int64 indices of each centre's ``k' = min(k, N)`` nearest centres, itself first.

    Args:
        means: (N, 3) Gaussian centres (world units).
        k: how many, itself included (odd).
    """
    from scipy.spatial import cKDTree

    check_neighbours(k)
    pts = means.detach().cpu().double().numpy()
    k = min(k, len(pts))
    k -= 1 - k % 2  # odd
    if k <= 1:
        return torch.arange(len(pts)).unsqueeze(1)
    _, idx = cKDTree(pts).query(pts, k=k, workers=-1)
    idx = np.asarray(idx, dtype=np.int64).reshape(len(pts), k)
    idx[:, 0] = np.arange(len(pts))  # itself first even among coincident centres
    return torch.from_numpy(idx)


#: Paeth's median-of-9 network: 19 compare-exchanges ``(a, b)`` (``a`` gets the smaller value) after
#: which position 4 holds the median (the fifth smallest) of nine values.
MEDIAN_OF_9 = (
    (1, 2),
    (4, 5),
    (7, 8),
    (0, 1),
    (3, 4),
    (6, 7),
    (1, 2),
    (4, 5),
    (7, 8),
    (0, 3),
    (5, 8),
    (4, 7),
    (3, 6),
    (1, 4),
    (2, 5),
    (4, 7),
    (4, 2),
    (6, 4),
    (4, 2),
)


def median_of_9(values: Tensor) -> Tensor:
    """(rows, T) median over axis 1 of (rows, 9, T) ``values``: the same value as ``median(dim=1)``,
    found with elementwise minima and maxima (:data:`MEDIAN_OF_9`) instead of a sort per row, about
    four times faster on a CPU."""
    p = list(values.unbind(1))
    for a, b in MEDIAN_OF_9:
        p[a], p[b] = torch.minimum(p[a], p[b]), torch.maximum(p[a], p[b])
    return p[4]


def neighbour_median(values: Tensor, neighbours: Tensor) -> Tensor:
    """(n, T) median of ``values`` over each row's ``neighbours``.

    Args:
        values: (m, T) per-Gaussian values.
        neighbours: (n, k) int64 rows of ``values`` (k odd).
    """
    out = torch.empty(len(neighbours), values.shape[1], dtype=values.dtype, device=values.device)
    if neighbours.shape[1] == 1:
        return values[neighbours[:, 0]]
    for start in range(0, len(neighbours), ROW_CHUNK):
        rows = neighbours[start : start + ROW_CHUNK]
        gathered = values[rows]
        out[start : start + len(rows)] = median_of_9(gathered) if rows.shape[1] == 9 else gathered.median(dim=1).values
    return out
