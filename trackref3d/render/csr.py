"""The two CSR conversions every contribution list needs (row offsets <-> row of each entry)."""

from __future__ import annotations

import torch
from torch import Tensor


def offsets_from_counts(counts: Tensor) -> Tensor:
    """(R + 1,) int64 row offsets from (R,) entries per row."""
    offsets = torch.zeros(len(counts) + 1, dtype=torch.int64, device=counts.device)
    offsets[1:] = torch.cumsum(counts, 0)
    return offsets


def rows_of(offsets: Tensor) -> Tensor:
    """(E,) int64 row index of every entry, from (R + 1,) row offsets."""
    counts = offsets[1:] - offsets[:-1]
    return torch.repeat_interleave(torch.arange(len(counts), device=offsets.device), counts)


def exclusive_transmittance(alpha: Tensor, offsets: Tensor) -> Tensor:
    """(E,) the transmittance in front of every entry: per row, the product of ``1 - alpha`` over the
    entries before it (1 for a row's first entry).

    Taken as a float64 cumulative sum of ``log(1 - alpha)`` restarted at every row, so a whole image's
    running sum loses nothing (``alpha <= alpha_max < 1`` keeps every term finite); differentiable
    w.r.t. ``alpha``. Returned in ``alpha``'s dtype.
    """
    log_through = torch.log1p(-alpha.double())
    exclusive = torch.cumsum(log_through, 0) - log_through
    log_t = exclusive - exclusive[offsets[:-1][rows_of(offsets)]]
    return torch.exp(log_t).to(alpha.dtype)
