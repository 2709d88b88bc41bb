"""Per-view contribution lists at scale: the memory-mapped per-view store (round trip, damaged
views recomputed, sampled rows equal to the full render's), the bounded in-memory LRU, sampled
training steps restricted to the Gaussians reaching the sampled pixels, and streamed queries."""

from __future__ import annotations

import copy
import os

import numpy as np
import pytest
import torch
from field_fixtures import tiny_cameras, tiny_cloud, tiny_inputs

from trackref3d import storage
from trackref3d.dataset import read_dataset
from trackref3d.field import TrainConfig, Trainer, load_predictor, train_field
from trackref3d.field.views import ViewCache, VisibleView, camera_key
from trackref3d.perception import load_text_encoder
from trackref3d.render import contributions
from trackref3d.scene import load_scene

FAST = dict(texts_per_step=6, width=32, hidden=32, attn_dim=16, mlp_lr=3e-3, feature_lr=1e-2, word_dropout=0.0)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    inputs = tiny_inputs(tmp_path_factory, "field_views")
    return {**inputs, "encoder": load_text_encoder(inputs["bert"])}


@pytest.fixture
def memo(monkeypatch):
    """Rendering the lists dominates these tests: each camera's are rendered once per module."""
    import trackref3d.field.views as views

    def cached(cloud, camera, k=None):
        key = (id(cloud), camera_key(camera), k)
        if key not in _LISTS:
            _LISTS[key] = contributions(cloud, camera, k=k)
        return _LISTS[key]

    monkeypatch.setattr(views, "contributions", cached)
    return cached


_LISTS: dict = {}
CLOUD, _ = tiny_cloud()


def _same_view(a: VisibleView, b: VisibleView) -> None:
    assert torch.equal(a.visible, b.visible)
    for name in ("offsets", "ids", "weights", "transmittance", "dropped"):
        x, y = getattr(a.local, name), getattr(b.local, name)
        assert x.dtype == y.dtype and torch.equal(x, y), name


def test_stored_views_round_trip_and_damage(tmp_path, memo):
    cloud = CLOUD
    cam = tiny_cameras()[1][1]
    expected = VisibleView.from_contributions(memo(cloud, cam), 0.999)
    cache = ViewCache(cloud, str(tmp_path), 0.999)
    _same_view(cache.get(cam), expected)
    assert cache.computed == 1
    fresh = ViewCache(cloud, str(tmp_path), 0.999)  # read back from the store, not recomputed
    _same_view(fresh.get(cam), expected)
    assert torch.equal(fresh.prepare(cam), expected.visible) and fresh.computed == 0
    # The sampled rows are the rows of the full render, over the Gaussians that reach them.
    pixels = torch.tensor([0, 5, 300, 301, 900, cam.width * cam.height - 1])
    sampled = fresh.sample(cam, pixels)
    values = torch.randn(len(expected.visible), 3, dtype=torch.float64)
    pos = torch.searchsorted(expected.visible, sampled.reach)
    assert torch.equal(expected.visible[pos], sampled.reach)
    torch.testing.assert_close(sampled.render(values[pos]), expected.render(values, pixels), rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(sampled.transmittance, expected.local.transmittance[pixels], rtol=0, atol=0)
    # A damaged view (truncated array, ids out of range) is recomputed and rewritten.
    folder = fresh._local(camera_key(cam))
    with open(os.path.join(folder, "weights.npy"), "r+b") as f:
        f.truncate(64)
    damaged = ViewCache(cloud, str(tmp_path), 0.999)
    _same_view(damaged.get(cam), expected)
    assert damaged.computed == 1
    ids = np.load(os.path.join(folder, "ids.npy"))
    ids[:] = 10**6  # beyond every visible Gaussian
    np.save(os.path.join(folder, "ids.npy"), ids)
    broken = ViewCache(cloud, str(tmp_path), 0.999)
    torch.testing.assert_close(broken.sample(cam, pixels).render(values[pos]), expected.render(values, pixels))
    assert broken.computed == 1
    # Every weight share reads the one stored view (queries use the complete lists training stored).
    for share in (1.0, 0.99):
        other = ViewCache(cloud, str(tmp_path), share)
        _same_view(other.get(cam), VisibleView.from_contributions(memo(cloud, cam), share))
        assert other.computed == 0


def test_remote_cache_is_mirrored_locally(s3_bucket, tmp_path, memo):
    cam = tiny_cameras()[2][1]
    uri = f"{s3_bucket}/views"
    first = ViewCache(CLOUD, uri, 0.999, local_dir=str(tmp_path / "a"))
    expected = first.get(cam)
    assert first.computed == 1 and storage.exists(storage.join(first._remote(camera_key(cam)), "meta.json"))
    other = ViewCache(CLOUD, uri, 0.999, local_dir=str(tmp_path / "b"))  # another machine: fetched, not computed
    _same_view(other.get(cam), expected)
    assert other.computed == 0 and os.path.isfile(os.path.join(other._local(camera_key(cam)), "ids.npy"))
    torch.testing.assert_close(other.sample(cam, torch.arange(40)).transmittance, expected.local.transmittance[:40])


def test_view_cache_is_bounded(memo):
    cloud = CLOUD
    cams = [c for _, c in tiny_cameras()][:5]
    one = ViewCache(cloud, None).get(cams[0]).nbytes
    cache = ViewCache(cloud, None, max_bytes=int(2.5 * one), max_open=2)
    for cam in cams:
        cache.get(cam)
        cache.sample(cam, torch.arange(10))
    assert 1 <= len(cache) <= 3 and len(cache._open) == 2
    assert cache.computed == len(cams)
    again = [cache.get(c) for c in cams[:2]]  # evicted views come back from the store, not recomputed
    assert cache.computed == len(cams)
    _same_view(again[0], VisibleView.from_contributions(memo(cloud, cams[0])))
    root = cache.local_root
    assert os.path.isdir(root)
    del cache, again
    assert not os.path.exists(root)  # the temporary store goes with the cache


def _trainer(tiny, **cfg) -> Trainer:
    ds = read_dataset(tiny["dataset"])
    config = TrainConfig(text_encoder=tiny["bert"], **{**FAST, **cfg})
    return Trainer(ds, load_scene(tiny["scene"]), config, encoder=tiny["encoder"])


def test_sampled_step_restricted_to_reaching_gaussians_is_exact(tiny):
    trainer = _trainer(tiny, pixels_per_step=200, lambda_con=0.0)
    trainer.prepare()
    for _ in range(3):  # a few steps in, so that features and MLPs are not at their initial values
        trainer.train_step()
    reference = copy.deepcopy(trainer.model)
    view_index, rows = trainer.chunks(trainer.step // trainer.steps_per_epoch)[trainer.step % trainer.steps_per_epoch]
    targets_of = trainer.data.views[view_index]
    camera = trainer.cameras[targets_of.view_id]
    pixels = trainer._pixels(targets_of, rows)
    # The unrestricted sampled step: every visible Gaussian embedded, the sampled rows rendered.
    view = trainer.cache.get(camera)
    ids = targets_of.text_ids[rows]
    texts = reference.encode_texts(*trainer.words.batch(ids))
    resp = reference.responses(texts, view.visible)
    from trackref3d.field.losses import segmentation_loss

    loss = segmentation_loss(view.render(resp.r, pixels), targets_of.targets(rows)[:, pixels], trainer.config.pos_weight)
    loss.backward()
    record = trainer.train_step()  # restricted: only the Gaussians reaching the pixels
    assert record["gaussians"] < len(view.visible) and record["pixels"] == 200
    assert record["seg"] == pytest.approx(loss.item(), rel=1e-6, abs=1e-7)
    # Gradients of the restricted step (recomputed on the model before its update) match.
    restricted = copy.deepcopy(reference)
    restricted.zero_grad(set_to_none=True)
    sampled = trainer.cache.sample(camera, pixels)
    texts2 = restricted.encode_texts(*trainer.words.batch(ids))
    target = targets_of.targets(rows)[:, pixels]
    segmentation_loss(sampled.render(restricted.responses(texts2, sampled.reach).r), target, trainer.config.pos_weight).backward()
    for (name, a), (_, b) in zip(reference.named_parameters(), restricted.named_parameters()):
        torch.testing.assert_close(a.grad, b.grad, rtol=1e-5, atol=1e-7, msg=name)
    assert torch.equal(trainer.seen(), trainer.seen()) and int(trainer.seen().sum()) > 0


def test_large_views_sample_pixels_by_default(tiny):
    trainer = _trainer(tiny, max_pixels_per_step=300)
    trainer.prepare()
    assert trainer.train_step()["pixels"] == 300
    capped = _trainer(tiny, pixels_per_step=300, max_contributors=4)  # capped lists report the weight they drop
    record = capped.train_step()
    assert 0 < record["dropped"] < 1 and "dropped" not in trainer.history[-1]
    small = _trainer(tiny)  # 48x36 views are far below the default budgets: whole images
    view_index, rows = small.chunks(0)[0]
    assert small._pixels(small.data.views[view_index], rows) is None and small.train_step()["pixels"] == 48 * 36


def test_patch_steps_keep_the_gaussians_they_embed_within_the_budget(tiny):
    whole = _trainer(tiny)
    whole.prepare()
    kept = min(whole._seen_views.values())
    budget = kept // 3
    trainer = _trainer(tiny, max_gaussians_per_step=budget, patch_size=6)
    trainer.prepare()
    for _ in range(4):
        view_index, rows = trainer.chunks(trainer.step // trainer.steps_per_epoch)[trainer.step % trainer.steps_per_epoch]
        targets_of = trainer.data.views[view_index]
        camera = trainer.cameras[targets_of.view_id]
        pixels = trainer._pixels(targets_of, rows)
        assert pixels is not None and torch.equal(pixels, torch.unique(pixels)) and len(pixels) >= 36
        reach = trainer.cache.sample(camera, pixels).reach
        record = trainer.train_step()
        assert record["pixels"] == len(pixels) and record["gaussians"] == len(reach)
        # within the budget, or a single patch (the first is always taken)
        assert len(reach) <= budget or len(pixels) == 36, (len(reach), budget, len(pixels))
        assert len(reach) < kept
    # patch_pixels: a larger budget takes a superset of patches; none past the first with no budget.
    from trackref3d.field.views import patch_pixels

    stored = trainer.cache.stored(camera)
    centres = np.array([0, 5 * 48 + 40, 35 * 48 + 47, 20 * 48 + 20])
    corner = torch.tensor([y * 48 + x for y in range(6) for x in range(6)])
    first = patch_pixels(stored, centres, 6, 0)  # the first patch, and only patches that reach no other Gaussian
    assert set(corner.tolist()) <= set(first.tolist())
    assert torch.equal(trainer.cache.sample(camera, torch.from_numpy(first)).reach, trainer.cache.sample(camera, corner).reach)
    everything = patch_pixels(stored, centres, 6, 10**9)
    assert len(everything) == 4 * 36 and set(first.tolist()) <= set(everything.tolist())
    assert everything.max() == 35 * 48 + 47  # the corner patch is moved inside the image


def test_training_views_at_a_working_resolution(tiny):
    trainer = _trainer(tiny, train_size=24)
    full = _trainer(tiny)  # 320 leaves 48x36 views as they are
    assert all(full.cameras[v] is full.scene.view(v).camera for v in full.view_ids)
    for v, f in zip(trainer.data.views, full.data.views):
        cam = trainer.cameras[v.view_id]
        assert (cam.width, cam.height) == (24, 18) and v.masks.dtype == torch.float32 and f.masks.dtype == torch.bool
        assert v.masks.shape == (f.masks.shape[0], 24 * 18) and float(v.masks.min()) >= 0 and float(v.masks.max()) <= 1
        # area-resampled coverages keep each mask's area (in pixels of the smaller view)
        torch.testing.assert_close(v.masks.sum(dim=1) * 4, f.masks.sum(dim=1).float(), rtol=1e-5, atol=1e-3)
    trainer.prepare()
    record = trainer.train_step()
    assert record["pixels"] == 24 * 18 and np.isfinite(record["loss"])


def test_max_views_are_evenly_spaced(tiny):
    every = _trainer(tiny).view_ids
    three = _trainer(tiny, max_views=3).view_ids
    positions = [every.index(v) for v in three]
    assert len(every) > 3 and positions[0] == 0 and positions[-1] == len(every) - 1
    gaps = np.diff(positions)
    assert gaps.min() >= 1 and gaps.max() - gaps.min() <= 1  # evenly spaced along the views' order
    ds = read_dataset(tiny["dataset"])
    explicit = Trainer(
        ds,
        load_scene(tiny["scene"]),
        TrainConfig(text_encoder=tiny["bert"], max_views=3, **FAST),
        views=every,
        encoder=tiny["encoder"],
    )
    assert explicit.view_ids == every  # views given explicitly are all trained on


def test_iter_predict_equals_predict(tiny, tmp_path):
    out = str(tmp_path / "field.pt")
    train_field(tiny["dataset"], out, TrainConfig(epochs=1, text_encoder=tiny["bert"], **FAST), encoder=tiny["encoder"])
    predictor = load_predictor(out, encoder=tiny["encoder"])
    cams = [predictor.scene.view(v).camera for v in ("0007", "0003", "0001")]
    texts = ["the green ball", "mug"]
    streamed = list(predictor.iter_predict(cams, texts))
    assert len(streamed) == 3
    for cam, got in zip(cams, streamed):
        np.testing.assert_array_equal(got, predictor.predict(cam, texts))
    np.testing.assert_array_equal(predictor.predict_many(cams, texts), np.stack(streamed))
    # Only the view's visible Gaussians are run, and they answer as in the all-Gaussian pass.
    view = predictor.views.get(cams[0])
    logits = predictor.predict_logits(cams[0], texts)
    full = view.render(predictor.responses(texts, view.visible)).reshape(logits.shape)
    torch.testing.assert_close(logits, full + predictor.logit_offset, rtol=1e-5, atol=1e-5)
    assert predictor.calibration == "field" and predictor.logit_offset == predictor.state["calibration"]["offset"]
