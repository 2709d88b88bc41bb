"""The spatial median of per-Gaussian responses: neighbours, the median, and the predictor using it."""

from __future__ import annotations

import pytest
import torch

from trackref3d.field.smoothing import check_neighbours, median_of_9, nearest_neighbours, neighbour_median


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


def test_the_median_network_gives_the_value_a_sort_gives():
    g = torch.Generator().manual_seed(1)
    for trial in range(100):  # ties (small integers) and distinct values, odd shapes
        shape = (int(torch.randint(1, 40, (), generator=g)), 9, int(torch.randint(1, 5, (), generator=g)))
        v = torch.randint(-2, 3, shape, generator=g).float() if trial % 2 else torch.randn(shape, generator=g)
        assert torch.equal(median_of_9(v), v.median(dim=1).values), trial
    values = torch.randn(300, 4, generator=g)
    nine, seven = torch.randint(0, 300, (50, 9), generator=g), torch.randint(0, 300, (50, 7), generator=g)
    assert torch.equal(neighbour_median(values, nine), values[nine].median(dim=1).values)
    assert torch.equal(neighbour_median(values, seven), values[seven].median(dim=1).values)


@pytest.mark.parametrize("k", [0, 2, 8, -1, True, 3.0])
def test_an_even_or_bad_neighbour_count_is_refused(k):
    with pytest.raises(ValueError, match="odd whole number"):
        check_neighbours(k)
