"""The per-field calibration of the logits: the choice of an offset on small tensors (a field's
calibration, its checkpoint round trip and a loosely fitted field: ``test_field_predict.py``)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from trackref3d.field.calibrate import OFFSETS, choose_offset, fit_offset, iou_by_offset, spaced


def test_iou_by_offset_marks_the_pixels_whose_logit_plus_the_offset_is_not_negative():
    logits = torch.tensor([[3.0, 1.0, -1.0, -3.0], [2.0, -torch.inf, 0.5, -0.5]])
    targets = torch.tensor([[True, True, False, False], [False, True, True, False]])
    offsets = torch.tensor([-2.0, 0.0, 2.0, 10.0])
    got = iou_by_offset(logits, targets, offsets)
    # row 0 at -2: {3} of {3, 1} -> 1/2; at 0: {3, 1} -> 1; at 2: {3, 1, -1} -> 2/3; at 10: all four -> 2/4
    # row 1: -inf is never marked; at -2: {2} -> 0/3; at 0: {2, 0.5} -> 1/3; at 2 and 10: {2, 0.5, -0.5} -> 1/4
    want = torch.tensor([[0.5, 1.0, 2 / 3, 0.5], [0.0, 1 / 3, 0.25, 0.25]], dtype=torch.float64)
    torch.testing.assert_close(got, want)
    assert iou_by_offset(torch.tensor([[-1.0]]), torch.tensor([[False]]), torch.tensor([0.0])).item() == 0.0
    with pytest.raises(ValueError, match="same"):
        iou_by_offset(logits, targets[:, :3], offsets)


def test_the_offset_is_the_median_of_the_best_plateau():
    offsets = torch.tensor([-1.0, -0.5, 0.0, 0.5, 1.0])
    assert choose_offset(torch.tensor([0.1, 0.2, 0.9, 0.3, 0.2]), offsets) == 0.0
    assert choose_offset(torch.tensor([0.1, 0.9, 0.9, 0.9, 0.2]), offsets) == 0.0  # a plateau: its middle
    assert choose_offset(torch.tensor([0.1, 0.9, 0.9, 0.2, 0.2]), offsets) == 0.0  # even: the upper middle
    assert choose_offset(torch.tensor([0.9, 0.1, 0.1, 0.1, 0.1]), offsets) == -1.0
    with pytest.raises(ValueError):
        choose_offset(torch.tensor([0.1]), offsets)


def test_fit_offset_maximises_the_mean_iou_over_the_pairs_with_a_target():
    # Two views: the object's logits are 1.2 above the background's in both, the background sits at
    # 0.8 and 1.1, so only an offset in [-2.0, -1.1) separates both (mean IoU 1); the constant does not.
    background = torch.tensor([0.8, 1.1])
    pairs = []
    for b in background.tolist():
        logits = torch.tensor([[b + 1.2, b + 1.2, b, b], [b, b, b, b]])
        targets = torch.tensor([[True, True, False, False], [False, False, False, False]])  # row 1: no target, skipped
        pairs.append((logits, targets))
    fallback = -0.5 * math.log(4.0)
    record = fit_offset(pairs, fallback)
    assert record["pairs"] == 2 and record["miou"] == pytest.approx(1.0)
    assert -2.0 <= record["offset"] < -1.1 and record["offset"] in OFFSETS
    assert record["offset"] == pytest.approx(-1.55, abs=0.051)  # the plateau's middle
    # -0.69 marks every pixel of both views: IoU 2/4 in each
    assert record["fallback"] == fallback and record["fallback_miou"] == pytest.approx(0.5)
    assert record["method"] == "train-iou"
    empty = fit_offset([(torch.zeros(1, 3), torch.zeros(1, 3, dtype=torch.bool))], fallback)
    assert empty["offset"] == fallback and empty["pairs"] == 0


def test_spaced_keeps_the_ends_and_spreads_the_rest():
    assert spaced(list(range(10)), 4) == [0, 3, 6, 9]
    assert spaced(list(range(3)), 4) == [0, 1, 2] and spaced(list(range(3)), None) == [0, 1, 2]
    assert len(set(spaced(list(range(100)), 16))) == 16
    np.testing.assert_array_equal(np.diff(spaced(list(range(31)), 16)), 2)
