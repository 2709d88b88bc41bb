"""Images and masks resampled to a camera of another size (:meth:`~trackref3d.scene.Camera.resized`).

Stages that work at a lower resolution than the capture (supports, field training) reduce the
detector's full-resolution masks by exact area averaging: every output pixel holds the share of
its area that the mask covers, so a mask's total area is kept whatever the ratio.
"""

from __future__ import annotations

import numpy as np


def area_resample(masks: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Masks reduced to ``size = (h, w)`` by exact area averaging: each output pixel's value is the
    mean of the input over the area it covers (fractions of input pixels at its edges), for any ratio.

    Args:
        masks: (M, H, W) bool or float values (coverages in [0, 1] stay in [0, 1]).
        size: ``(h, w)`` of the output; output pixel ``(y, x)`` covers the input's
            ``[y, y + 1) * H / h`` by ``[x, x + 1) * W / w`` (:meth:`~trackref3d.scene.Camera.resized`).

    Returns:
        (M, h, w) float32 ``Ry @ m @ Rx^T`` with ``Ry`` (h, H) and ``Rx`` (w, W) the overlap matrices
        (:func:`overlap_matrix`). The mean value is preserved (every input pixel's area is shared out
        completely); with an integer factor, each output pixel is the mean of its block.
    """
    from scipy import sparse

    arr = np.asarray(masks)
    if arr.ndim != 3:
        raise ValueError(f"masks must be (M, H, W), got shape {arr.shape}")
    m, height, width = arr.shape
    h, w = int(size[0]), int(size[1])
    if (h, w) == (height, width):
        return arr.astype(np.float32)
    ry = sparse.csr_matrix(overlap_matrix(height, h))  # (h, H)
    rx = sparse.csr_matrix(overlap_matrix(width, w))  # (w, W)
    flat = arr.astype(np.float32).reshape(m * height, width)
    cols = np.asarray(rx @ flat.T)  # (w, M * H)
    rows = cols.reshape(w, m, height).transpose(2, 1, 0).reshape(height, m * w)  # (H, M * w)
    out = np.asarray(ry @ rows)  # (h, M * w)
    return np.ascontiguousarray(out.reshape(h, m, w).transpose(1, 0, 2), dtype=np.float32).clip(0.0, 1.0)


def overlap_matrix(n_in: int, n_out: int) -> np.ndarray:
    """(n_out, n_in) float64: entry ``(i, j)`` is the share of output cell ``i`` (the interval
    ``[i, i + 1) * n_in / n_out``) that input cell ``[j, j + 1)`` covers. Rows sum to 1; each column
    sums to ``n_out / n_in`` (every input cell is shared out completely)."""
    if n_in < 1 or n_out < 1:
        raise ValueError(f"sizes must be positive, got {n_in} -> {n_out}")
    step = n_in / n_out
    lo = np.arange(n_out) * step
    hi = lo + step
    hi[-1] = n_in  # the last edge exactly, whatever the rounding of i * step
    first = np.floor(lo).astype(np.int64)
    span = int(np.ceil(step)) + 1
    j = first[:, None] + np.arange(span)[None, :]  # (n_out, span) candidate input cells
    cover = np.clip(np.minimum(hi[:, None], j + 1) - np.maximum(lo[:, None], j), 0.0, None)
    cover[j >= n_in] = 0.0
    out = np.zeros((n_out, n_in))
    rows = np.repeat(np.arange(n_out), span)
    ok = (j < n_in).ravel()
    out[rows[ok], j.ravel()[ok]] = cover.ravel()[ok]
    return out / out.sum(axis=1, keepdims=True)
