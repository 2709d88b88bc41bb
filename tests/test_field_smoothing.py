"""The spatial median of per-Gaussian responses: neighbours, the median, and the predictor using it."""

from __future__ import annotations

import pytest
import torch

from trackref3d.field.smoothing import check_neighbours, nearest_neighbours, neighbour_median


def test_nearest_neighbours_match_brute_force_with_itself_first():
    g = torch.Generator().manual_seed(0)
    means = torch.rand(200, 3, generator=g)
    nn = nearest_neighbours(means, 5)
    assert nn.shape == (200, 5) and nn.dtype == torch.int64
    assert torch.equal(nn[:, 0], torch.arange(200))
    brute = torch.cdist(means.double(), means.double()).argsort(dim=1)[:, :5]
    assert all(set(nn[i].tolist()) == set(brute[i].tolist()) for i in range(200))
    # fewer centres than asked: as many as there are, kept odd
    assert nearest_neighbours(means[:4], 9).shape == (4, 3)
    assert nearest_neighbours(means[:1], 9).shape == (1, 1)


def test_neighbour_median_outvotes_an_isolated_value():
    values = torch.tensor([[0.0, 5.0], [9.0, 1.0], [0.0, 2.0], [1.0, 3.0]])
    neighbours = torch.tensor([[1, 0, 2], [1, 2, 3], [3, 3, 3]])
    got = neighbour_median(values, neighbours)
    assert torch.equal(got, torch.tensor([[0.0, 2.0], [1.0, 2.0], [1.0, 3.0]]))
    assert torch.equal(neighbour_median(values, torch.tensor([[2], [0]])), values[[2, 0]])


@pytest.mark.parametrize("k", [0, 2, 8, -1, True, 3.0])
def test_an_even_or_bad_neighbour_count_is_refused(k):
    with pytest.raises(ValueError, match="odd whole number"):
        check_neighbours(k)
