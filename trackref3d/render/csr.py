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
