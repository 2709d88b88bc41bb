"""Text encoders: the packaged MiniLM and a BERT-style folder through the specs."""

from __future__ import annotations

import shutil

import pytest
import torch

from trackref3d.errors import ConfigError
from trackref3d.perception import load_text_encoder

from perception_models import build_bert


@pytest.fixture(scope="module")
def minilm():
    return load_text_encoder("minilm")


def test_minilm_synonyms_are_closer(minilm):
    e = minilm.encode_sentences(["cup", "mug", "banana"])
    assert e.shape == (3, 384) and e.dtype == torch.float32
    assert torch.allclose(e.norm(dim=1), torch.ones(3), atol=1e-5)
    cos = e @ e.T
    assert cos[0, 1] > cos[0, 2] + 0.2
    # Mean pooling with padding masked reproduces sentence-transformers (ENV-NOTES: cup/mug 0.71, mug/noodles 0.29).
    assert float(cos[0, 1]) == pytest.approx(0.71, abs=0.01)
    mn = minilm.encode_sentences(["mug", "noodles"])
    assert float(mn[0] @ mn[1]) == pytest.approx(0.29, abs=0.01)


def test_padding_does_not_change_a_sentence(minilm):
    alone = minilm.encode_sentences(["a red coffee mug"])
    padded = minilm.encode_sentences(["a red coffee mug", "the small ceramic bowl of ramen next to the chopsticks on the table"])
    assert torch.allclose(alone[0], padded[0], atol=1e-5)
    feats, mask = minilm.encode_words(["a red coffee mug", "the small ceramic bowl of ramen next to the chopsticks"])
    assert feats.dtype == torch.float32 and mask.dtype == torch.bool and feats.shape[:2] == mask.shape
    assert feats.shape[2] == 384 and mask[0].sum() < mask[1].sum() and not mask[0, -1]
    single, _ = minilm.encode_words(["a red coffee mug"])
    n = int(mask[0].sum())
    assert torch.allclose(single[0, :n], feats[0, :n], atol=1e-4)
    assert minilm.encode_sentences([]).shape == (0, 384)
    with pytest.raises(TypeError):
        minilm.encode_sentences("cup")


def test_bert_folder(tmp_path_factory, tmp_path):
    d = build_bert(tmp_path_factory.getbasetemp() / "models" / "bert")
    enc = load_text_encoder(f"bert:{d}?max_length=16")
    feats, mask = enc.encode_words(["cup", "a very long description " * 10])
    assert enc.dim == 24 and feats.shape == (2, 16, 24) and mask[1].all() and mask[0].sum() == 3
    assert enc.encode_sentences(["cup", "mug"]).shape == (2, 24)
    assert enc.config()["name"] == "bert"
    with pytest.raises(ConfigError, match="needs a local model directory"):
        load_text_encoder("bert")
    broken = tmp_path / "broken"
    shutil.copytree(d, broken)
    for name in ("tokenizer.json", "vocab.txt"):
        (broken / name).unlink()
    with pytest.raises(ConfigError, match="no tokenizer.json or vocab.json or vocab.txt"):
        load_text_encoder(f"bert:{broken}")
