"""The HTS losses against hand-computed values, the contrastive positives and negatives of
both objectives, union targets of shared texts, and the field's exact response shortcut."""

from __future__ import annotations

import math

import pytest
import torch

from trackref3d.field.losses import contrastive_loss, positive_pairs, segmentation_loss, select_top, top_ratio
from trackref3d.field.model import ReferringField, _WordAttention


def test_segmentation_loss_by_hand():
    logits = torch.tensor([[0.0, 2.0], [-1.0, 0.5]])
    targets = torch.tensor([[1.0, 0.0], [0.0, 1.0]])

    def sig(x):
        return 1 / (1 + math.exp(-x))

    expected = -(math.log(sig(0.0)) + math.log(1 - sig(2.0)) + math.log(1 - sig(-1.0)) + math.log(sig(0.5))) / 4
    assert segmentation_loss(logits, targets).item() == pytest.approx(expected, abs=1e-6)
    assert segmentation_loss(logits, targets.bool()).item() == pytest.approx(expected, abs=1e-6)
    weighted = -(3 * math.log(sig(0.0)) + math.log(1 - sig(2.0)) + math.log(1 - sig(-1.0)) + 3 * math.log(sig(0.5))) / 4
    assert segmentation_loss(logits, targets, pos_weight=3.0).item() == pytest.approx(weighted, abs=1e-6)
    with pytest.raises(ValueError, match="shape"):
        segmentation_loss(logits, targets[:1])


def test_contrastive_loss_by_hand():
    # Unit vectors: cosines are exact. Query 0 = +x, query 1 = +y; pool: +x, +y, -x (scaled: cosine ignores length).
    queries = torch.tensor([[2.0, 0.0], [0.0, 1.0], [1.0, 1.0]])
    pool = torch.tensor([[1.0, 0.0], [0.0, 3.0], [-1.0, 0.0]])
    positives = torch.tensor([[True, True, False], [False, True, False], [False, False, False]])
    tau = 0.5
    z0 = math.exp(2) + math.exp(0) + math.exp(-2)  # cosines 1, 0, -1 over tau
    l0 = -(math.log(math.exp(2) / z0) + math.log(math.exp(0) / z0)) / 2
    z1 = math.exp(0) + math.exp(2) + math.exp(0)
    l1 = -math.log(math.exp(2) / z1)
    # Query 2 has no positive: it is left out of the mean.
    got = contrastive_loss(queries, pool, positives, tau=tau).item()
    assert got == pytest.approx((l0 + l1) / 2, abs=1e-6)
    assert contrastive_loss(queries, pool, torch.zeros(3, 3, dtype=torch.bool)).item() == 0.0
    with pytest.raises(ValueError, match="tau"):
        contrastive_loss(queries, pool, positives, tau=0.0)


def test_top_ratio_schedule_and_selection():
    assert top_ratio(0) == pytest.approx(0.1)
    assert top_ratio(1999) == pytest.approx(0.1)
    assert top_ratio(2000) == pytest.approx(0.06)
    assert top_ratio(4000) == pytest.approx(0.036)
    assert top_ratio(10**6) == pytest.approx(0.005)  # the floor
    r = torch.tensor([[0.1, 5.0], [0.9, 4.0], [0.5, -1.0], [0.3, 0.0]])  # 4 Gaussians, 2 texts
    sel = select_top(r, 0.5)  # ceil(0.5 * 4) = 2 per text
    assert sorted(sel[0].tolist()) == [1, 2] and sorted(sel[1].tolist()) == [0, 1]
    assert select_top(r, 0.01).shape == (2, 1)  # at least one Gaussian


def test_positive_pairs_share_an_identity():
    # texts: "mug" (tracks 1, 2), "the red mug" (1), "the blue mug" (2), "ball" (3)
    incidence = torch.tensor([[1, 1, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=torch.bool)
    pos = positive_pairs(incidence)
    assert pos.tolist() == [
        [True, True, True, False],
        [True, True, False, False],
        [True, False, True, False],
        [False, False, False, True],
    ]


def _field_and_texts():
    torch.manual_seed(0)
    field = ReferringField(torch.randn(40, 3), 12, width=16, hidden=16, attn_dim=8).double()
    field.features.data.normal_()
    lengths = [1, 3, 7, 2, 5, 6, 4, 7, 1, 2, 3]
    mask = torch.zeros(len(lengths), 7, dtype=torch.bool)
    for i, n in enumerate(lengths):
        mask[i, :n] = True
    words = torch.randn(len(lengths), 7, 12, dtype=torch.float64)
    return field, words, mask


def test_response_shortcut_equals_explicit_g_prime():
    field, words, mask = _field_and_texts()
    texts = field.encode_texts(words * mask[..., None], mask)
    resp = field.responses(texts)
    g = field.g_prime(texts)  # (n, T, C), materialised
    explicit = torch.einsum("ntc,tlc->nt", g, texts.words)  # sum over unpadded words of <g', w_j>
    assert torch.allclose(resp.r, explicit, atol=1e-10)
    selected = torch.randint(0, 40, (len(texts), 5))
    fq = field.query_features(resp, texts, selected)
    assert torch.allclose(fq, g[selected, torch.arange(len(texts))[:, None]].mean(dim=1), atol=1e-10)


def test_padding_is_masked_everywhere():
    field, words, mask = _field_and_texts()
    base = field.responses(field.encode_texts(words, mask)).r
    garbage = torch.where(mask[..., None], words, torch.full_like(words, 1e3))  # junk at padding
    longer = torch.cat([garbage, torch.randn(len(words), 3, 12, dtype=torch.float64)], dim=1)
    longer_mask = torch.cat([mask, torch.zeros(len(words), 3, dtype=torch.bool)], dim=1)
    assert torch.allclose(field.responses(field.encode_texts(longer, longer_mask)).r, base, atol=1e-10)


def test_fused_attention_gradients():
    q = torch.randn(9, 4, dtype=torch.float64, requires_grad=True)
    k = torch.randn(3, 5, 4, dtype=torch.float64, requires_grad=True)
    c = torch.randn(3, 5, dtype=torch.float64, requires_grad=True)
    m = torch.tensor([[1, 1, 0, 0, 0], [1, 1, 1, 1, 1], [1, 0, 0, 0, 0]]).bool()
    bias = torch.zeros(3, 5, dtype=torch.float64).masked_fill(~m, float("-inf"))
    assert torch.autograd.gradcheck(lambda q, k, c: _WordAttention.apply(q, k, c * m, bias, 0.5), (q, k, c))
