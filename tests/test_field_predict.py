"""The field predictor's parts: the byte-bounded response store, text resolution on plain data, the
predictor matching the one before the split, back-off per query (the service loads a field once),
and memory that stays flat over many distinct queries."""

from __future__ import annotations

import gc
import os
import subprocess
import sys
import tracemalloc
import zlib
from pathlib import Path

import numpy as np
import pytest
import torch
from field_fixtures import tiny_inputs
from field_reference import OldFieldPredictor, OldNearestTexts

from trackref3d.dataset.store import field_uri
from trackref3d.errors import ConfigError
from trackref3d.field import FieldPredictor, TrainConfig, load_predictor, train_field
from trackref3d.field.backoff import LexicalBackoff, NearestTexts
from trackref3d.field.resolve import TextResolver
from trackref3d.field.store import ResponseStore, nbytes
from trackref3d.perception import load_text_encoder

ROOT = Path(__file__).resolve().parents[1]
FAST = dict(texts_per_step=6, width=32, hidden=32, attn_dim=16, mlp_lr=3e-3, feature_lr=1e-2, word_dropout=0.0)
#: Queries of every kind: training texts (one in other case and spacing), a duplicate, lexical ones
#: (a vessel: the mugs), rephrasings of training texts and texts like none.
QUERIES = [
    "the green ball",
    "The  Red mug",
    "mug",
    "the red vessel",
    "a red mug",
    "a green ball on the right",
    "a blue cube",
    "the mug",
    "mug",
]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    inputs = tiny_inputs(tmp_path_factory, "predict")
    scene_id = inputs["dataset"].rstrip("/").rsplit("/", 1)[1]
    datasets = inputs["dataset"].rstrip("/").rsplit("/", 1)[0]
    out = field_uri(datasets, scene_id)  # where the service looks for the scene's field
    cfg = TrainConfig(epochs=4, text_encoder=inputs["bert"], **FAST)
    encoder = load_text_encoder(inputs["bert"])
    train_field(inputs["dataset"], out, cfg, encoder=encoder)
    return {**inputs, "encoder": encoder, "field": out, "datasets": datasets, "scene_id": scene_id}


@pytest.fixture(scope="module")
def lexicon():
    from wordnet_db import require_wordnet

    from trackref3d.language.lexicon import Lexicon

    return Lexicon(db=require_wordnet())


class _BagOfWords:
    """A sentence encoder whose cosine is word overlap: ``cos("a red mug", "the red mug") = 2/3``."""

    def encode_sentences(self, texts):
        out = np.zeros((len(texts), 4096), np.float32)
        for i, t in enumerate(texts):
            out[i, [zlib.crc32(w.encode()) % 4096 for w in t.lower().split()]] = 1.0
        return out / np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-12)


# ---- the store


def test_the_store_keeps_its_byte_budget_dropping_the_least_recently_used():
    one = nbytes(("responses", "a")) + nbytes(torch.zeros(100)) + 128
    store = ResponseStore(3 * one)
    for t in "abc":
        store.put(("responses", t), torch.zeros(100))
    assert len(store) == 3 and store.nbytes == 3 * one
    assert store.get(("responses", "a")) is not None  # now the most recent: "b" leaves first
    store.put(("responses", "d"), torch.zeros(100))
    assert ("responses", "b") not in store and ("responses", "a") in store and store.nbytes <= store.max_bytes
    store.put(("responses", "big"), torch.zeros(10_000))  # larger than the whole budget: not kept
    assert ("responses", "big") not in store and len(store) == 3 and store.evictions == 1
    store.put(("responses", "a"), torch.zeros(50))  # replacing an entry re-counts it
    assert store.nbytes == 2 * one + nbytes(("responses", "a")) + nbytes(torch.zeros(50)) + 128
    assert nbytes(torch.zeros(10, dtype=torch.float64)) == 80 + 80 and nbytes(np.zeros(4, np.int32)) == 16 + 112
    with pytest.raises(ValueError, match="max_bytes"):
        ResponseStore(-1)


# ---- text resolution on plain data


class _Lexicon:
    """A lexicon that knows one relation: a vessel is a mug (what LexicalBackoff asks of a Lexicon)."""

    class db:
        @staticmethod
        def synsets(term):
            return [term] if term in ("mug", "ball") else []

    def physical_senses(self, term):
        return [term] if term in ("mug", "ball") else []

    def closest_trained(self, word, terms):
        return ["mug"] if word == "vessel" and "mug" in terms else []


def test_text_resolution_records_how_each_query_is_answered():
    texts = ["the red mug", "the green ball", "mug", "ball"]
    bag = _BagOfWords()
    resolver = TextResolver.of(
        texts,
        lexicon=_Lexicon,  # a function giving the lexicon: called on the first lexical query
        embeddings=bag.encode_sentences(texts),
        embed=bag.encode_sentences,
    )
    assert resolver.lexicon and resolver.nearest_text and resolver.loaded_backoff is None
    got = {r.query: r for r in resolver.resolve(["The red  MUG", "a red vessel", "a red mug", "a blue cube"])}
    assert resolver.loaded_backoff is not None
    trained, vessel, near, other = got.values()
    assert trained.how == "trained" and trained.answers == ("The red  MUG",) and trained.similarity is None
    # "a red vessel": its variant "a red mug" is 2/3 of "the red mug" (the nearest text wins over the variants)
    assert vessel.how == "nearest" and vessel.variants == ("a red vessel", "a red mug") and vessel.answers == ("the red mug",)
    assert vessel.similarity == pytest.approx(2 / 3, abs=1e-6)
    assert near.how == "nearest" and near.nearest == "the red mug"
    assert other.how == "as-is" and other.answers == ("a blue cube",) and other.similarity is not None
    assert other.similarity < 0.6
    # each back-off per query
    (lexical,) = resolver.resolve(["a red vessel"], nearest_text=False)
    assert lexical.how == "lexical" and lexical.answers == ("a red vessel", "a red mug") and lexical.similarity is None
    (plain,) = resolver.resolve(["a red vessel"], lexicon=False, nearest_text=False)
    assert plain.how == "as-is" and plain.answers == ("a red vessel",)
    (unlike,) = resolver.resolve(["a red vessel"], lexicon=False)  # 1/3 of "the red mug": too far
    assert unlike.how == "as-is" and unlike.similarity == pytest.approx(1 / 3, abs=1e-6)
    # asking for a back-off the resolver lacks is an error; a field without texts runs queries as they are
    with pytest.raises(ConfigError, match="no lexicon"):
        TextResolver(texts).resolve(["a red vessel"], lexicon=True)
    (bare,) = TextResolver([]).resolve(["a red vessel"], lexicon=True, nearest_text=True)
    assert bare.how == "as-is" and bare.answers == ("a red vessel",)


def test_only_trained_texts_resolve_without_an_encoder():
    texts = ["the red mug", "mug"]
    resolver = TextResolver.of(texts, embeddings=np.eye(2, 3, dtype=np.float32))
    assert [r.how for r in resolver.resolve(["mug"])] == ["trained"]
    with pytest.raises(ConfigError, match="no text encoder"):
        resolver.resolve(["a mug"])
    with pytest.raises(ValueError, match="one row per training text"):
        NearestTexts(None, texts, embeddings=np.zeros((3, 4)))


def test_text_resolution_imports_no_torch():
    code = "import sys, trackref3d.field.resolve, trackref3d.field.store; print('torch' in sys.modules)"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=ROOT, check=True)
    assert out.stdout.strip() == "False", out.stderr


# ---- the predictor matches the one before the split


def _old(new: FieldPredictor, tiny, backoff, nearest, neighbours: int = 9) -> OldFieldPredictor:
    return OldFieldPredictor(
        new.model,
        tiny["encoder"],
        new.scene,
        state=new.state,
        backoff=backoff,
        nearest=nearest,
        neighbours=neighbours,
        logit_offset=new.logit_offset,  # the field's own calibration (the reference knew only the constant)
    )


@pytest.mark.parametrize("encoder", ["bert", "bag-of-words"])
def test_the_predictor_answers_as_the_one_before_the_split(tiny, lexicon, encoder):
    base = load_predictor(tiny["field"], encoder=tiny["encoder"])
    texts = base.state["texts"]
    sentences = tiny["encoder"] if encoder == "bert" else _BagOfWords()
    new = FieldPredictor(
        base.model,
        tiny["encoder"],
        base.scene,
        state=base.state,
        backoff=LexicalBackoff(lexicon, texts),
        nearest=NearestTexts(sentences, texts),
    )
    cameras = [new.scene.view(v).camera for v in ("0007", "0003")]
    index = torch.tensor([0, 5, 700, 1000, 1020])
    kinds = set()
    for use_lexicon in (True, False):
        for use_nearest in (True, False):
            old = _old(
                new,
                tiny,
                LexicalBackoff(lexicon, texts) if use_lexicon else None,
                OldNearestTexts(sentences, texts) if use_nearest else None,
            )
            args = dict(lexicon=use_lexicon, nearest_text=use_nearest)
            kinds |= {r.how for r in new.resolve(QUERIES, **args)}
            assert [new.answers(q, **args) for q in QUERIES] == [old.answers(q) for q in QUERIES]
            for cam in cameras:
                torch.testing.assert_close(new.predict_logits(cam, QUERIES, **args), old.predict_logits(cam, QUERIES))
                np.testing.assert_allclose(new.predict(cam, QUERIES, **args), old.predict(cam, QUERIES), atol=1e-6)
            np.testing.assert_allclose(
                new.predict_many(cameras, QUERIES[:3], min_alpha=0, **args),
                old.predict_many(cameras, QUERIES[:3], min_alpha=0),
                atol=1e-6,
            )
            torch.testing.assert_close(new.responses(QUERIES, **args), old.responses(QUERIES))
            torch.testing.assert_close(new.responses(QUERIES, index, **args), old.responses(QUERIES, index))
            assert torch.equal(new.select("the red vessel", 0.4, **args), old.select("the red vessel", 0.4))
    assert {"trained", "lexical", "as-is"} <= kinds and (encoder == "bert" or "nearest" in kinds)
    # every Gaussian's responses kept for many views: the same logits; a budget for two texts keeps two
    before = [new.predict_logits(cam, QUERIES) for cam in cameras]
    assert new.keep_responses(QUERIES, max_bytes=2 * 4 * new.model.num_gaussians) == 2
    assert new.keep_responses(QUERIES, max_bytes=2**30) == len({a for r in new.resolve(QUERIES) for a in r.answers}) - 2
    for cam, want in zip(cameras, before):
        torch.testing.assert_close(new.predict_logits(cam, QUERIES), want)
    new.release_responses()
    # without the spatial median, and a predictor's defaults when a query does not say
    raw = FieldPredictor(base.model, tiny["encoder"], base.scene, state=base.state, neighbours=1)
    assert [type(s).__name__ for s in raw.steps] == ["Calibration"]
    assert [type(s).__name__ for s in new.steps] == ["NeighbourMedian", "Calibration"]
    cam = cameras[0]
    torch.testing.assert_close(raw.predict_logits(cam, QUERIES), _old(raw, tiny, None, None, 1).predict_logits(cam, QUERIES))
    torch.testing.assert_close(
        base.predict_logits(cam, QUERIES), base.predict_logits(cam, QUERIES, lexicon=True, nearest_text=True)
    )


# ---- back-off per query: the service loads a field once


def test_a_class_query_is_answered_by_every_track_of_the_dataset_the_field_trained_on(tiny, lexicon):
    predictor = load_predictor(tiny["field"], encoder=tiny["encoder"], lexicon=lexicon)
    assert predictor.resolver.loaded_rules is None  # the dataset is read when a query first needs it
    (mugs,) = predictor.resolve(["the mugs"])
    assert mugs.how == "class" and mugs.tracks == (1, 2) and mugs.answers == ("mug",) and "mugs" in mugs.rule
    camera = predictor.scene.view("0007").camera
    np.testing.assert_allclose(predictor.predict(camera, ["the mugs"]), predictor.predict(camera, ["mug"]))
    # the tiny dataset's tracks have no geometry: a relational phrase goes on to the back-offs
    assert predictor.resolve(["the object furthest to the left"])[0].how not in ("class", "relation")
    # without the rules, or without the lexical back-off, the query is resolved as before them
    assert predictor.resolve(["the mugs"], lexicon=False)[0].how != "class"
    off = load_predictor(tiny["field"], encoder=tiny["encoder"], lexicon=lexicon, track_rules=False)
    assert off.resolve(["the mugs"])[0].how != "class" and off.resolver.loaded_rules is None


def test_the_service_loads_a_field_once_for_every_backoff(tiny, lexicon, monkeypatch):
    import trackref3d.field
    from services.fields import FieldQueries

    loads = []
    real = trackref3d.field.load_predictor

    def counting(uri, **kwargs):
        loads.append(kwargs)
        return real(uri, **kwargs)

    monkeypatch.setattr(trackref3d.field, "load_predictor", counting)
    queries = FieldQueries()
    fid = f"default:{tiny['scene_id']}"
    got = {}
    for lex in (None, "wordnet", "none"):
        for near in (True, False):
            got[lex, near] = queries.query(fid, tiny["datasets"], tiny["scene_id"], "the red vessel", "0007", 0.5, lex, near)
    assert len(loads) == 1 and "lexicon" not in loads[0] and "nearest_text" not in loads[0]
    predictor = next(iter(queries._loaded.values()))
    camera = predictor.scene.view("0007").camera
    for (lex, near), result in got.items():
        prob = predictor.predict(camera, ["the red vessel"], lexicon=None if lex is None else lex != "none", nearest_text=near)[0]
        assert result["stats"]["max"] == pytest.approx(float(prob.max())) and result["stats"]["pixels"] == int(
            (prob >= 0.5).sum()
        )
    assert got[None, True] == got["wordnet", True]  # the default is wordnet
    assert got["none", False]["resolved"] == {"how": "as-is", "answers": ["the red vessel"], "tracks": [], "rule": None}
    assert got["wordnet", False]["resolved"]["how"] == "lexical"
    plain = predictor.predict_logits(camera, ["the red vessel"], lexicon=False, nearest_text=False)
    backed = predictor.predict_logits(camera, ["the red vessel"], lexicon=True, nearest_text=False)
    assert not torch.allclose(plain, backed)  # the lexicon changed the answer: a vessel is a mug


# ---- memory stays flat


def _word(i: int) -> str:
    """A distinct made-up word per ``i`` (letters only: WordNet knows none of them)."""
    out = ""
    while True:
        i, r = divmod(i, 26)
        out += chr(ord("a") + r)
        if i == 0:
            return "zq" + out


BUDGET = 2**20  # a 1 MiB store: a few hundred texts' word features and responses on the tiny field
#: Python objects may grow this much while the predictor answers (tracemalloc): the store's entries
#: (their tuples, keys, tensor objects), allocator pools, interned strings.
SLACK = 2**21


def retained_bytes(obj, skip: tuple[str, ...] = ("encoder", "model", "scene", "lexicon")) -> int:
    """Bytes reachable from ``obj`` through attributes and containers (attributes named in ``skip``
    left out: the frozen encoder, field, scene and WordNet): each tensor's whole storage once, each array's data once, other objects' own size."""
    seen: set[int] = set()
    storages: set[int] = set()
    total = 0
    todo = [obj]
    while todo:
        o = todo.pop()
        if id(o) in seen:
            continue
        seen.add(id(o))
        if isinstance(o, torch.Tensor):
            storage = o.untyped_storage()
            if storage.data_ptr() not in storages:
                storages.add(storage.data_ptr())
                total += storage.nbytes()
            continue
        if isinstance(o, np.ndarray):
            base = o if o.base is None else o.base
            if id(base) not in storages:
                storages.add(id(base))
                total += getattr(base, "nbytes", o.nbytes)
            continue
        total += sys.getsizeof(o)
        if isinstance(o, dict):
            todo += list(o.keys()) + list(o.values())
        elif isinstance(o, (list, tuple, set, frozenset)):
            todo += list(o)
        elif hasattr(o, "__dict__") and not isinstance(o, type) and not callable(o):
            todo += [v for k, v in vars(o).items() if k not in skip]
    return total


def test_memory_stays_flat_over_ten_thousand_distinct_queries(tiny, lexicon):
    base = load_predictor(tiny["field"], encoder=tiny["encoder"])
    texts = base.state["texts"]
    store = ResponseStore(BUDGET)
    predictor = FieldPredictor(
        base.model,
        tiny["encoder"],
        base.scene,
        state=base.state,
        backoff=LexicalBackoff(lexicon, texts, store),
        nearest=NearestTexts(tiny["encoder"], texts, memo=store),
        store=store,
    )
    camera = predictor.scene.view("0007").camera
    queries = [f"the {_word(i)} mug" for i in range(10_000)]

    def measure() -> tuple[int, int]:
        gc.collect()
        return retained_bytes(predictor), tracemalloc.get_traced_memory()[0]

    tracemalloc.start()
    try:
        predictor.predict(camera, queries[:100])
        predictor.responses(queries[:100])
        held_100, traced_100 = measure()
        for start in range(100, len(queries), 500):
            chunk = queries[start : start + 500]
            probs = predictor.predict(camera, chunk)
            assert probs.shape == (len(chunk), camera.height, camera.width)
            predictor.responses(chunk[:50])  # all-Gaussian responses too, kept in the store
            assert store.nbytes <= BUDGET
        del probs  # the caller's, not the predictor's
        held, traced = measure()
    finally:
        tracemalloc.stop()
    assert store.evictions > 0 and len(store) < 10_000
    # what the predictor holds grows by at most the store's budget (the store itself is below it) ...
    assert held - held_100 <= BUDGET, (held_100, held, store.nbytes)
    # ... and nothing else in the process keeps per-query objects
    assert traced - traced_100 <= BUDGET + SLACK, (traced_100, traced)
    # still right after all that: a training text answers as a fresh predictor answers it
    fresh = FieldPredictor(base.model, tiny["encoder"], base.scene, state=base.state, lexicon=False, nearest_text=False)
    torch.testing.assert_close(predictor.predict_logits(camera, ["the red mug"]), fresh.predict_logits(camera, ["the red mug"]))


# ---- the calibration of the logits: the field's own, the constant for checkpoints without one


def test_training_records_the_fields_calibration_and_queries_use_it(tiny):
    from trackref3d import storage
    from trackref3d.field import calibrate_published, load_checkpoint
    from trackref3d.field.calibrate import OFFSETS

    own = load_checkpoint(tiny["field"])["calibration"]
    assert own["method"] == "train-iou" and own["views"] == 7 and own["pairs"] > 0
    assert own["offset"] in (*OFFSETS, own["fallback"])
    assert own["miou"] >= own["fallback_miou"] and own["fallback"] == pytest.approx(-0.5 * np.log(4.0))
    assert storage.read_json(tiny["field"] + ".manifest.json")["calibration"] == own
    # what the bench computes for a field trained before training calibrated: the same
    assert calibrate_published(tiny["field"], encoder=tiny["encoder"]) == own
    field = load_predictor(tiny["field"], encoder=tiny["encoder"])
    constant = FieldPredictor(field.model, tiny["encoder"], field.scene, state=field.state, calibration="constant")
    given = FieldPredictor(field.model, tiny["encoder"], field.scene, state=field.state, logit_offset=0.25)
    assert (field.calibration, field.logit_offset) == ("field", own["offset"])
    assert (constant.calibration, constant.logit_offset) == ("constant", pytest.approx(-0.5 * np.log(4.0)))
    assert (given.calibration, given.logit_offset) == ("given", 0.25)
    camera, texts = field.scene.view("0007").camera, ["the green ball", "mug"]
    torch.testing.assert_close(
        field.predict_logits(camera, texts) - own["offset"], constant.predict_logits(camera, texts) - constant.logit_offset
    )
    with pytest.raises(ConfigError, match="unknown calibration 'nope'"):
        load_predictor(tiny["field"], encoder=tiny["encoder"], calibration="nope")


def test_a_checkpoint_without_a_calibration_gets_the_constant(tiny, tmp_path):
    from trackref3d.field import load_checkpoint, save_checkpoint

    state = load_checkpoint(tiny["field"])
    state.pop("calibration")
    old = str(tmp_path / "old.pt")  # as written before fields were calibrated (and published): finished, no marker
    save_checkpoint(old, state)
    for calibration in ("field", "constant"):
        predictor = load_predictor(old, encoder=tiny["encoder"], calibration=calibration)
        assert (predictor.calibration, predictor.logit_offset) == ("constant", pytest.approx(-0.5 * np.log(4.0)))
    state["calibration"] = {"method": "train-iou", "offset": -1.25}
    mine = str(tmp_path / "mine.pt")
    save_checkpoint(mine, state)
    assert load_predictor(mine, encoder=tiny["encoder"]).logit_offset == -1.25
    assert load_checkpoint(mine)["calibration"] == {"method": "train-iou", "offset": -1.25}


def test_a_loosely_fitted_field_keeps_its_masks_with_its_own_calibration(tiny):
    """The tiny field (4 short epochs of a 32-wide field on 48x36 views) fits its scene loosely: it asks
    for less correction than the constant, and its masks of the test view stay non-empty."""
    field = load_predictor(tiny["field"], encoder=tiny["encoder"], lexicon="none", nearest_text=False)
    own = field.state["calibration"]
    assert field.calibration == "field" and own["offset"] > own["fallback"] and own["miou"] >= own["fallback_miou"]
    camera, truth = field.scene.view("0007").camera, tiny["maps"]["0007"]
    texts = ["the green ball", "the red mug", "the blue mug", "ball", "mug"]
    masks = field.predict(camera, texts) >= 0.5
    assert all(m.any() for m in masks)
    mugs = (truth == 1) | (truth == 2)
    assert (masks[4] & mugs).sum() / (masks[4] | mugs).sum() > 0.5
