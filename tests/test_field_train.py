"""Training the referring field on the tiny scene: training texts and their targets, exact
resume from a checkpoint, and a trained field that segments the object a query names."""

from __future__ import annotations

import zlib

import numpy as np
import pytest
import torch
from field_fixtures import TEST_VIEWS, tiny_inputs

from trackref3d.dataset import read_dataset
from trackref3d.dataset.records import MaskRecord, TrackRecord
from trackref3d.errors import ConfigError, FormatError
from trackref3d.field import FieldPredictor, TrainConfig, Trainer, load_checkpoint, load_predictor, train_field, training_texts
from trackref3d.field.losses import positive_pairs
from trackref3d.field.texts import mask_texts, names_only
from trackref3d.perception import load_text_encoder
from trackref3d.scene import load_scene

FAST = dict(texts_per_step=6, width=32, hidden=32, attn_dim=16, mlp_lr=3e-3, feature_lr=1e-2, word_dropout=0.0)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    inputs = tiny_inputs(tmp_path_factory, "field")
    return {**inputs, "encoder": load_text_encoder(inputs["bert"])}


@pytest.fixture(scope="module")
def trained(tiny):
    cfg = TrainConfig(epochs=30, text_encoder=tiny["bert"], **FAST)
    out = str(tiny["root"] / "field.pt")
    trainer = train_field(tiny["dataset"], out, cfg, encoder=tiny["encoder"])
    return trainer, out


def _targets(data, view_id: str) -> dict[str, np.ndarray]:
    v = next(v for v in data.views if v.view_id == view_id)
    tg = v.targets(torch.arange(len(v.text_ids))).bool().numpy()
    return {data.texts[int(t)]: tg[i] for i, t in enumerate(v.text_ids)}


def test_training_texts_targets_and_positives(tiny):
    ds = read_dataset(tiny["dataset"])
    views = [v.view_id for v in ds.views if v.view_id not in TEST_VIEWS]
    hts = training_texts(ds, views, "hts")
    assert {"mug", "cup", "ball", "sphere", "the red mug", "the green ball"} <= set(hts.texts)
    inst = tiny["maps"]["0000"].reshape(-1)
    tg = _targets(hts, "0000")
    # A text two tracks share targets the union of their masks; a track's own text only its mask.
    assert np.array_equal(tg["mug"], (inst == 1) | (inst == 2))
    assert np.array_equal(tg["cup"], (inst == 1) | (inst == 2))
    assert np.array_equal(tg["the red mug"], inst == 1)
    assert np.array_equal(tg["the ball on the right"], inst == 3)

    def pos(data, a: str, b: str) -> bool:
        i, j = data.texts.index(a), data.texts.index(b)
        return bool(positive_pairs(data.incidence[[i, j]])[0, 1])

    # hts: positives are the track's label, aliases and descriptions; other identities are negatives.
    assert pos(hts, "the red mug", "mug") and pos(hts, "the red mug", "cup") and pos(hts, "the red mug", "the left mug")
    assert pos(hts, "mug", "the blue mug")  # "mug" belongs to both mug tracks
    assert not pos(hts, "the red mug", "the blue mug") and not pos(hts, "the red mug", "ball")
    assert not pos(hts, "sphere", "cup")
    # descriptions-only: descriptions only, positives are texts of the same category.
    desc = training_texts(ds, views, "descriptions-only")
    assert set(desc.texts) == {d for t in ds.tracks for d in t.descriptions}
    assert pos(desc, "the red mug", "the blue mug") and pos(desc, "the left mug", "the mug in the middle")
    assert not pos(desc, "the red mug", "the green ball")
    with pytest.raises(ConfigError, match="objective"):
        training_texts(ds, views, "clip")


def test_descriptions_only_leaves_out_bare_names():
    # The baseline trains on referring descriptions: "the bowl" (article + label or alias) is HTS's short query.
    track = TrackRecord(
        4,
        "bowl",
        1.0,
        {"bowl": 3},
        "0000",
        ("the bowl", "A  Dish", "bowl", "the blue bowl", "the bowl on the table"),
        ("dish",),
        3,
    )
    mask = MaskRecord("0000", 0, 4, "dish", "bowl", "bowl", 0.9, (0.0, 0.0, 1.0, 1.0), None, None)
    assert mask_texts(mask, track, "descriptions-only") == ["the blue bowl", "the bowl on the table"]
    assert mask_texts(mask, track, "hts") == ["bowl", "dish", "the bowl", "A  Dish", "the blue bowl", "the bowl on the table"]
    assert names_only("The  bowl", ["bowl"]) and names_only("an apple", ["apple"]) and not names_only("the bowls", ["bowl"])
    assert not names_only("the", ["bowl"])


def test_the_words_of_a_sense_are_training_texts_shared_by_the_tracks_under_them():
    import dataclasses

    from trackref3d.dataset.records import ConsensusDataset, ViewRecord
    from trackref3d.language.lexicon import Sense
    from trackref3d.rle import encode

    def sense(label: str, hypernyms: tuple[str, ...]) -> Sense:
        return Sense(label, f"{label}.n.01", 1, "noun.artifact", "", (), hypernyms, ("object",), (f"{label}s",))

    bowl = TrackRecord(
        1,
        "bowl",
        1.0,
        {"bowl": 3},
        "0000",
        ("the bowl", "the vessel on the left"),
        (),
        3,
        sense=sense("bowl", ("dish", "container")),
    )
    bottle = TrackRecord(2, "bottle", 1.0, {"bottle": 3}, "0000", ("the bottle",), (), 3, sense=sense("bottle", ("container",)))
    masks = []
    for tid, col in ((1, 0), (2, 2)):
        m = np.zeros((2, 4), bool)
        m[:, col : col + 2] = True
        masks.append(MaskRecord("0000", tid - 1, tid, "x", None, None, 0.9, (0.0, 0.0, 1.0, 1.0), None, encode(m)))
    view = ViewRecord("0000", None, 4, 2, ((1, 0, 0), (0, 1, 0), (0, 0, 1)), np.eye(4))
    ds = ConsensusDataset("d", "s", "h", (view,), tuple(masks), (bowl, bottle))
    assert mask_texts(masks[0], bowl, "hts") == ["bowl", "dish", "container", "bowls", "the bowl", "the vessel on the left"]
    assert mask_texts(masks[0], dataclasses.replace(bowl, sense=None), "hts") == ["bowl", "the bowl", "the vessel on the left"]
    assert mask_texts(masks[0], bowl, "descriptions-only") == ["the vessel on the left"]
    tg = _targets(training_texts(ds, ["0000"]), "0000")
    assert tg["container"].tolist() == [True] * 8  # the hypernym of both: the union of their masks
    assert tg["dish"].reshape(2, 4)[:, :2].all() and not tg["dish"].reshape(2, 4)[:, 2:].any()
    assert "object" not in tg  # generic nouns are description heads, not texts of their own


def _one_view_and_confirmed(tracker: str):
    """A one-view dataset: a "mug" seen in 5 views, a "ghost" seen once and a "mug" seen in 2 views
    (n_views as the consensus counted them over the whole capture)."""
    from trackref3d.dataset.records import ConsensusDataset, ViewRecord
    from trackref3d.rle import encode

    def mask(mask_id: int, track_id: int, col: int) -> MaskRecord:
        m = np.zeros((2, 6), bool)
        m[:, col : col + 2] = True
        return MaskRecord("0000", mask_id, track_id, "x", None, None, 0.9, (0.0, 0.0, 1.0, 1.0), None, encode(m))

    tracks = (
        TrackRecord(1, "mug", 0.6, {"mug": 3, "cup": 2}, "0000", ("the red mug",), ("cup",), 5),
        TrackRecord(2, "ghost", 1.0, {"ghost": 1}, "0000", (), (), 1),
        TrackRecord(3, "mug", 1.0, {"mug": 2}, "0000", ("the small mug",), (), 2),
    )
    view = ViewRecord(
        "0000", None, 6, 2, ((1, 0, 0), (0, 1, 0), (0, 0, 1)), tuple(tuple(float(i == j) for j in range(4)) for i in range(4))
    )
    masks = (mask(0, 1, 0), mask(1, 2, 2), mask(2, 3, 4))
    return ConsensusDataset("d", "s", "h", (view,), masks, tracks, tracking={"tracker": tracker})


def test_tracks_seen_in_fewer_than_min_views_are_left_out_of_training():
    ds = _one_view_and_confirmed("gaussian")
    every = training_texts(ds, ["0000"], min_views=1)
    assert "ghost" in every.texts and "track:2" in every.identities
    two = training_texts(ds, ["0000"], min_views=2)
    assert "ghost" not in two.texts and "track:2" not in two.identities
    assert two.identities == ["track:1", "track:3"]
    tg = _targets(two, "0000")
    # The ghost's pixels are targets of no text: the "mug" of both confirmed mugs covers columns 0-1 and 4-5 only.
    assert tg["mug"].reshape(2, 6).tolist() == [[True, True, False, False, True, True]] * 2
    three = training_texts(ds, ["0000"], min_views=3)
    assert three.identities == ["track:1"] and "the small mug" not in three.texts
    assert _targets(three, "0000")["mug"].reshape(2, 6)[:, 4:].sum() == 0
    with pytest.raises(ConfigError, match="at least 6 views"):
        training_texts(ds, ["0000"], min_views=6)
    # Without tracking every track is one mask: the minimum does not apply.
    raw = training_texts(_one_view_and_confirmed("none"), ["0000"], min_views=3)
    assert raw.identities == ["track:1", "track:2", "track:3"]


def test_min_track_views_reaches_the_trainer(tiny):
    ds = read_dataset(tiny["dataset"])
    scene = load_scene(tiny["scene"])
    most = max(t.n_views for t in ds.tracks)
    assert most > 1
    kept = Trainer(ds, scene, TrainConfig(text_encoder=tiny["bert"], min_track_views=most, **FAST), encoder=tiny["encoder"])
    assert kept.data.identities == [f"track:{t.track_id}" for t in ds.tracks if t.n_views >= most]
    with pytest.raises(ConfigError, match=f"at least {most + 1} views"):
        Trainer(ds, scene, TrainConfig(text_encoder=tiny["bert"], min_track_views=most + 1, **FAST), encoder=tiny["encoder"])
    for bad in (0, True, 1.5):
        with pytest.raises(ConfigError, match="--min-track-views"):
            TrainConfig(min_track_views=bad)
    # A checkpoint's configuration from before the option trained on every track.
    saved = {k: v for k, v in TrainConfig().to_dict().items() if k != "min_track_views"}
    assert TrainConfig().min_track_views == 2 and TrainConfig.from_dict(saved).min_track_views == 1


def test_train_views_skip_test_views(tiny):
    ds = read_dataset(tiny["dataset"])
    trainer = Trainer(ds, load_scene(tiny["scene"]), TrainConfig(text_encoder=tiny["bert"], **FAST), encoder=tiny["encoder"])
    assert "0007" not in trainer.view_ids and len(trainer.view_ids) == 7
    assert trainer.steps_per_epoch == sum(-(-len(v.text_ids) // 6) for v in trainer.data.views)
    with pytest.raises(ConfigError, match="0099"):
        Trainer(ds, load_scene(tiny["scene"]), TrainConfig(**FAST), views=["0099"], encoder=tiny["encoder"])
    with pytest.raises(ConfigError, match="--mlp-lr"):
        TrainConfig(mlp_lr=0)


@pytest.mark.parametrize(
    ("options", "flag"),
    [
        ({"epochs": "6"}, "--epochs"),
        ({"seed": True}, "--seed"),
        ({"aliases": 1}, "--aliases"),
        ({"feature_dim": 0}, "--feature-dim"),
        ({"tau": 0.0}, "--tau"),
        ({"word_dropout": 1.0}, "--word-dropout"),
        ({"weight_share": 0.0}, "--weight-share"),
        ({"ratio_start": 0.01, "ratio_floor": 0.02}, "--ratio-floor"),
        ({"objective": "clip"}, "--objective"),
        ({"max_views": -1}, "--max-views"),
    ],
)
def test_train_config_refuses_what_its_options_do_not_take(options, flag):
    with pytest.raises(ConfigError) as exc:
        TrainConfig(**options)
    assert exc.value.where == flag


def test_train_config_reads_back_what_a_checkpoint_records():
    config = TrainConfig(epochs=2, max_views=0, train_size=48, weight_share=1.0, aliases=False)
    assert config.max_views is None and TrainConfig.from_dict(config.to_dict()) == config
    with pytest.raises(ConfigError, match="field.pt: unknown training option"):
        TrainConfig.from_dict({**config.to_dict(), "lr": 1.0}, where="field.pt")


def test_resume_gives_identical_weights(tiny, tmp_path):
    ds, scene = read_dataset(tiny["dataset"]), load_scene(tiny["scene"])
    cfg = TrainConfig(epochs=2, pixels_per_step=500, text_encoder=tiny["bert"], **{**FAST, "word_dropout": 0.2})
    straight = Trainer(ds, scene, cfg, encoder=tiny["encoder"])
    n = straight.steps_per_epoch + 3  # crosses an epoch boundary after the restart
    straight.run(n)
    first = Trainer(ds, scene, cfg, encoder=tiny["encoder"])
    first.run(n // 2)
    first.save(str(tmp_path / "half.pt"))
    second = Trainer(ds, scene, cfg, encoder=tiny["encoder"])
    second.load_state_dict(load_checkpoint(str(tmp_path / "half.pt")))
    assert second.step == n // 2
    second.run(n - n // 2)
    a, b = straight.model.state_dict(), second.model.state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    sa, sb = straight.optimizer.state_dict()["state"], second.optimizer.state_dict()["state"]
    assert all(torch.equal(sa[i]["exp_avg_sq"], sb[i]["exp_avg_sq"]) for i in sa)
    assert [r["loss"] for r in straight.history] == [r["loss"] for r in second.history]
    other = Trainer(
        ds, scene, TrainConfig(epochs=2, text_encoder=tiny["bert"], **{**FAST, "mlp_lr": 1e-4}), encoder=tiny["encoder"]
    )
    with pytest.raises(ConfigError, match="mlp_lr"):
        other.load_state_dict(load_checkpoint(str(tmp_path / "half.pt")))


def test_checkpoint_records_provenance(tiny, trained):
    trainer, out = trained
    state = load_checkpoint(out)
    ds = read_dataset(tiny["dataset"])
    assert state["scene"]["content_hash"] == ds.scene_hash and state["scene"]["num_gaussians"] == trainer.model.num_gaussians
    assert state["dataset"]["uri"] == tiny["dataset"] and len(state["dataset"]["content_hash"]) == 64
    assert state["text_encoder"]["spec"].startswith(tiny["bert"]) and state["step"] == trainer.total_steps
    assert state["config"]["objective"] == "hts" and set(state["views"]) == set(trainer.view_ids)
    (tiny["root"] / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(FormatError, match="junk.pt"):
        load_checkpoint(str(tiny["root"] / "junk.pt"))


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max(1, (a | b).sum()))


def test_trained_field_segments_the_named_object(tiny, trained):
    _, out = trained
    predictor = load_predictor(out, encoder=tiny["encoder"])
    assert isinstance(predictor, FieldPredictor)
    camera = predictor.scene.view("0007").camera  # held out
    inst = tiny["maps"]["0007"]
    texts = ["the green ball", "the red mug", "the blue mug", "mug"]
    probs = predictor.predict(camera, texts)
    assert probs.shape == (4, camera.height, camera.width) and probs.dtype == np.float32
    assert 0.0 <= probs.min() and probs.max() <= 1.0
    masks = probs >= 0.5
    truth = {"the green ball": inst == 3, "the red mug": inst == 1, "the blue mug": inst == 2, "mug": np.isin(inst, [1, 2])}
    for text, mask in zip(texts, masks):
        own = _iou(mask, truth[text])
        assert own >= 0.5, (text, own)
        for other, t in truth.items():
            if not (t & truth[text]).any():
                assert _iou(mask, t) < own, (text, other)
    # Many views in one call; the per-Gaussian selection of the ball holds most of the ball's Gaussians.
    both = predictor.predict_many([camera, predictor.scene.view("0003").camera], ["the green ball"])
    assert both.shape == (2, 1, camera.height, camera.width)
    chosen = predictor.select("the green ball").cpu().numpy()
    ball = np.zeros(len(chosen), bool)
    ball[-150:] = True  # the ball's Gaussians come last in the tiny cloud
    precision, recall = (chosen & ball).sum() / max(1, chosen.sum()), (chosen & ball).sum() / ball.sum()
    assert precision > 0.6 and recall > 0.7, (precision, recall)  # chance precision: 150 / 1026; some are never seen
    for call in (predictor.responses, lambda t: predictor.predict(camera, t)):
        with pytest.raises(TypeError, match="not one string"):
            call("mug")  # not ["m", "u", "g"]


def test_backoff_answers_an_untrained_word_through_the_trained_ones(tiny, trained):
    from wordnet_db import require_wordnet

    from trackref3d.language.lexicon import Lexicon

    _, out = trained
    plain = load_predictor(out, encoder=tiny["encoder"], lexicon="none", nearest_text=False)  # queries as they are
    backed = load_predictor(out, encoder=tiny["encoder"], lexicon=Lexicon(db=require_wordnet()), nearest_text=False)
    default = load_predictor(out, encoder=tiny["encoder"])
    assert default.lexicon and default.nearest_text  # both on by default
    assert not plain.lexicon and not plain.nearest_text and backed.lexicon and not backed.nearest_text
    assert backed.backoff is not None and backed.backoff.lexicon is not None
    assert backed.backoff.variants("the red vessel") == ["the red vessel", "the red mug"]  # a mug is a vessel
    assert backed.backoff.variants("the red mug") == ["the red mug"]
    camera = plain.scene.view("0007").camera
    got = backed.predict_logits(camera, ["the red vessel", "the red mug"])
    each = plain.predict_logits(camera, ["the red vessel", "the red mug"])
    assert torch.allclose(got[0], each.max(dim=0).values) and torch.allclose(got[1], each[1])
    r = backed.responses(["the red vessel"])[:, 0]
    assert torch.allclose(r, plain.responses(["the red vessel", "the red mug"]).max(dim=1).values)


class _BagOfWords:
    """A sentence encoder whose cosine is word overlap: ``cos("a red mug", "the red mug") = 2/3``."""

    def __init__(self):
        self.calls = 0

    def encode_sentences(self, texts):
        self.calls += 1
        rows = [[zlib.crc32(w.encode()) % 4096 for w in t.lower().split()] for t in texts]
        out = torch.zeros(len(texts), 4096)
        for i, ids in enumerate(rows):
            out[i, ids] = 1.0
        return torch.nn.functional.normalize(out, dim=-1)


def test_nearest_texts_picks_the_closest_training_text_above_the_threshold():
    from trackref3d.field.backoff import NearestTexts

    encoder = _BagOfWords()
    near = NearestTexts(encoder, ["the red mug", "the green ball", "the mug left of the ball"], min_similarity=0.6)
    assert near.nearest(["a red mug"]) == "the red mug"  # 2/3 of its words
    assert near.nearest(["The  Red mug"]) is None  # a training text is answered as it is
    assert near.nearest(["a blue cube"]) is None  # nothing trained is close enough
    # the lexical variants count as well: the closest of any candidate wins
    assert near.nearest(["a sphere", "a green ball"]) == "the green ball"
    calls = encoder.calls
    assert near.nearest(["a red mug"]) == "the red mug" and encoder.calls == calls  # remembered
    with pytest.raises(ValueError, match="min_similarity"):
        NearestTexts(encoder, ["mug"], min_similarity=1.5)


def test_nearest_text_backoff_answers_a_rephrasing_with_the_training_text(tiny, trained):
    from trackref3d.field.backoff import NearestTexts

    _, out = trained
    plain = load_predictor(out, encoder=tiny["encoder"], lexicon="none", nearest_text=False)
    texts = plain.state["texts"]
    assert "the red mug" in texts and "a red mug" not in texts
    near = FieldPredictor(
        plain.model, tiny["encoder"], plain.scene, state=plain.state, nearest=NearestTexts(_BagOfWords(), texts)
    )
    assert near.answers("a red mug") == ["the red mug"]
    camera = plain.scene.view("0007").camera
    got = near.predict_logits(camera, ["a red mug", "a blue cube"])
    want = plain.predict_logits(camera, ["the red mug", "a blue cube"])
    assert torch.allclose(got, want)
    assert torch.allclose(near.responses(["a red mug"]), plain.responses(["the red mug"]))


def test_max_steps_bounds_training_and_a_resume_may_extend_it(tiny, tmp_path):
    out = str(tmp_path / "capped.pt")
    cfg = TrainConfig(epochs=30, max_steps=4, text_encoder=tiny["bert"], **FAST)
    trainer = train_field(tiny["dataset"], out, cfg, encoder=tiny["encoder"])
    assert trainer.steps_per_epoch * 30 > 4 and trainer.total_steps == 4 and trainer.step == 4
    assert load_checkpoint(out)["step"] == 4
    longer = train_field(
        tiny["dataset"], out, TrainConfig(**{**cfg.to_dict(), "max_steps": 6}), encoder=tiny["encoder"], resume=True
    )
    assert longer.step == 6
    assert TrainConfig(max_steps=0).max_steps is None  # 0 lifts the bound
    with pytest.raises(ConfigError, match="--max-steps"):
        TrainConfig(max_steps=-1)


def test_responses_are_the_median_over_each_gaussians_neighbours(tiny, trained):
    from trackref3d.field.smoothing import nearest_neighbours

    _, out = trained
    raw = load_predictor(out, encoder=tiny["encoder"], lexicon="none", nearest_text=False)
    smooth = FieldPredictor(raw.model, tiny["encoder"], raw.scene, state=raw.state, neighbours=9)
    plain = FieldPredictor(raw.model, tiny["encoder"], raw.scene, state=raw.state, neighbours=1)
    texts = ["the green ball", "mug"]
    nn = nearest_neighbours(raw.model.means, 9)
    want = plain.responses(texts)[nn].median(dim=1).values
    assert torch.allclose(smooth.responses(texts), want) and torch.allclose(raw.responses(texts), want)
    assert not torch.allclose(plain.responses(texts), want)  # the median changed something
    # a view renders the median of its visible Gaussians (computed from them and their neighbours only)
    camera = raw.scene.view("0007").camera
    view = smooth.views.get(camera)
    logits = smooth.predict_logits(camera, texts)
    rendered = view.render(want[view.visible]).reshape(logits.shape) + smooth.logit_offset
    torch.testing.assert_close(logits, rendered, rtol=1e-5, atol=1e-5)
