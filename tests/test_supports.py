"""Gaussian supports at a working resolution (camera resize, area resample of masks), the render-gradient
path against the CSR one, and the ``support_size`` option on its way to the tracker."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from trackref3d.errors import ConfigError
from trackref3d.perception.records import ViewDetections
from trackref3d.pipeline.options import LabelJobConfig
from trackref3d.render import contributions
from trackref3d.scene import Camera, GaussianCloud
from trackref3d.scene.camera import fit_size
from trackref3d.scene.resample import area_resample, overlap_matrix
from trackref3d.synth import load_synthref
from trackref3d.synth.generate import SceneParams, make_scene
from trackref3d.tracking import scene_supports, track_scene, view_supports
from trackref3d.tracking.supports import render_backproject, support_method

# --------------------------------------------------------------------------- camera


def test_a_resized_camera_projects_points_to_scaled_pixels():
    cam = Camera.look_at([0.2, -1.0, 0.5], [0.0, 0.0, 0.0], width=160, height=120)
    cam = Camera(fx=150.0, fy=140.0, cx=81.0, cy=58.5, width=160, height=120, world_to_camera=cam.world_to_camera)
    pts = np.random.default_rng(0).normal(scale=0.2, size=(20, 3))
    uv, z = cam.project(pts)
    small = cam.resized(53, 47)
    uv2, z2 = small.project(pts)
    assert (small.width, small.height) == (53, 47) and np.allclose(z, z2)
    assert np.allclose(uv2, uv * [53 / 160, 47 / 120])
    # a pixel centre of the small image is the centre of the area it covers in the large one
    assert np.isclose((0 + 0.5) * 160 / 53 * 53 / 160, 0.5)
    assert cam.fit(80).width == 80 and cam.fit(80).height == 60
    assert cam.fit(160) is cam and cam.fit(1000) is cam  # never upscaled
    assert fit_size(1000, 730, 512) == (512, 374) and fit_size(730, 1000, 512) == (374, 512)
    with pytest.raises(ValueError, match="at least 1x1"):
        cam.resized(0, 10)


# --------------------------------------------------------------------------- area resample


def test_overlap_matrix_shares_every_input_cell_out():
    for n_in, n_out in ((160, 80), (160, 120), (120, 90), (97, 13), (5, 5)):
        r = overlap_matrix(n_in, n_out)
        assert r.shape == (n_out, n_in) and (r >= 0).all()
        assert np.allclose(r.sum(1), 1.0) and np.allclose(r.sum(0), n_out / n_in)


def test_area_resample_integer_factor_is_the_block_mean():
    m = np.random.default_rng(1).random((3, 120, 160)) > 0.6
    out = area_resample(m, (40, 40))  # 3 x 4 blocks
    assert out.dtype == np.float32 and out.shape == (3, 40, 40)
    assert np.allclose(out, m.reshape(3, 40, 3, 40, 4).mean(axis=(2, 4)), atol=1e-6)


@pytest.mark.parametrize("size", [(90, 120), (37, 53), (1, 1), (119, 7)])
def test_area_resample_keeps_the_mean_coverage_for_any_ratio(size):
    m = np.random.default_rng(2).random((2, 120, 160)) > 0.5
    out = area_resample(m, size)
    assert out.shape == (2, *size) and out.min() >= 0.0 and out.max() <= 1.0
    assert np.allclose(out.mean(axis=(1, 2)), m.mean(axis=(1, 2)), atol=1e-6)
    # an all-in / all-out mask stays 1 / 0 everywhere
    assert np.allclose(area_resample(np.ones((1, 120, 160), bool), size), 1.0)
    assert not area_resample(np.zeros((1, 120, 160), bool), size).any()


def test_fractional_masks_are_coverages():
    c = _two_pixel_contributions()
    full = view_supports(c, np.array([[[True, False]]]))
    half = view_supports(c, np.array([[[0.5, 0.0]]], np.float32), min_weight=0.0)
    # g0 is only in pixel 0: its share halves with the coverage
    assert np.isclose(half.supports[0].weights[0], 0.5 * full.supports[0].weights[0])
    with pytest.raises(ValueError, match=r"coverages in \[0, 1\]"):
        view_supports(c, np.array([[[1.5, 0.0]]], np.float32))


def _two_pixel_contributions():
    from trackref3d.render import Contributions

    return Contributions(
        width=2,
        height=1,
        num_gaussians=3,
        offsets=torch.tensor([0, 2, 4]),
        ids=torch.tensor([0, 1, 1, 2]),
        weights=torch.tensor([0.6, 0.3, 0.5, 0.01]),
        transmittance=torch.tensor([0.1, 0.49]),
        dropped=torch.zeros(2),
    )


# --------------------------------------------------------------------------- render gradient vs CSR


def _random_cloud(n: int = 1500, seed: int = 0) -> GaussianCloud:
    g = torch.Generator().manual_seed(seed)
    means = torch.randn(n, 3, generator=g) * 0.4 + torch.tensor([0.0, 0.0, 3.0])
    quats = torch.nn.functional.normalize(torch.randn(n, 4, generator=g), dim=1)
    log_scales = torch.log(torch.rand(n, 3, generator=g) * 0.05 + 0.01)
    return GaussianCloud(means, quats, log_scales, torch.randn(n, generator=g) * 2, torch.rand(n, 1, 3, generator=g))


def test_render_gradient_equals_the_csr_backprojection():
    cloud = _random_cloud()
    cam = Camera.look_at([0, 0, 0], [0, 0, 3], [0, -1, 0], width=64, height=48)
    values = torch.from_numpy(np.random.default_rng(3).random((48, 64, 5)).astype(np.float32))
    csr = contributions(cloud, cam).backproject(values)
    grad = render_backproject(cloud, cam, values, backend="torch")
    assert grad.shape == (len(cloud), 5)
    assert torch.allclose(grad, csr, atol=1e-5 * float(csr.abs().max()))
    with pytest.raises(ValueError, match="expected \\(48, 64, C\\)"):
        render_backproject(cloud, cam, values[:10], backend="torch")


def test_support_methods():
    assert support_method("csr") == "csr" and support_method("render") == "render"
    assert support_method("auto") in ("csr", "render")
    with pytest.raises(ValueError, match="unknown supports method"):
        support_method("dense")


# --------------------------------------------------------------------------- on a small SynthRef scene


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """A generated SynthRef scene (4 objects, 16 views, 96x72; ~10 s)."""
    uri = str(tmp_path_factory.mktemp("synthref") / "small")
    make_scene(uri, SceneParams(seed=0, objects=4, views=16, width=96, height=72))
    return load_synthref(uri)


def _gt_masks(sr, vid: str) -> tuple[list[int], ViewDetections]:
    inst = sr.instance_map(vid)
    ids = [int(k) for k in np.unique(inst) if k]
    det = ViewDetections(vid, inst.shape, np.zeros((len(ids), 4)), ("x",) * len(ids), np.ones(len(ids)))
    return ids, det.with_masks(np.stack([inst == k for k in ids]))


def _jaccard(a, b) -> float:
    n = int(max(a.ids.max(initial=0), b.ids.max(initial=0))) + 1
    x, y = np.zeros(n), np.zeros(n)
    x[a.ids], y[b.ids] = a.weights, b.weights
    return float(np.minimum(x, y).sum() / max(np.maximum(x, y).sum(), 1e-12))


def test_render_path_equals_csr_path_on_a_scene(scene):
    vid = scene.view_ids[3]
    _, det = _gt_masks(scene, vid)
    for size in (None, 64):
        csr = scene_supports(scene.scene, {vid: det}, view_ids=[vid], support_size=size, method="csr")[vid]
        ren = scene_supports(scene.scene, {vid: det}, view_ids=[vid], support_size=size, method="render", backend="torch")[vid]
        assert np.array_equal(csr.visible.ids, ren.visible.ids)
        for a, b in zip(csr.supports, ren.supports):
            assert np.array_equal(a.ids, b.ids) and np.allclose(a.weights, b.weights, atol=1e-5)


def test_supports_at_a_working_resolution_stay_close_to_full_resolution(scene):
    owner = scene.gaussian_object_ids()
    vid = scene.view_ids[3]
    ids, det = _gt_masks(scene, vid)
    full = scene_supports(scene.scene, {vid: det}, view_ids=[vid])[vid]
    assert (
        scene_supports(scene.scene, {vid: det}, view_ids=[vid], support_size=96)[vid].visible.weights.tolist()
        == full.visible.weights.tolist()
    )  # a view already that small is unchanged
    for size, least in ((72, 0.7), (48, 0.45)):
        work = scene_supports(scene.scene, {vid: det}, view_ids=[vid], support_size=size)[vid]
        sim = np.array([[_jaccard(a, b) for b in full.supports] for a in work.supports])
        # each mask's support is closest to its own full-resolution support, and overlaps it substantially
        assert (sim.argmax(1) == np.arange(len(ids))).all() and sim.diagonal().min() >= least, (size, sim.round(2))
        for k, s in zip(ids, work.supports):
            mass = np.bincount(owner[s.ids], weights=s.weights, minlength=len(scene.objects) + 1)
            assert mass[k] >= 0.75 * mass.sum() and np.delete(mass, [0, k]).sum() <= 0.02 * mass.sum()
    with pytest.raises(ValueError, match="support_size must be a positive"):
        scene_supports(scene.scene, {vid: det}, view_ids=[vid], support_size=0)


def test_track_scene_streams_the_supports_and_tracks_as_from_all_of_them(scene, monkeypatch):
    """track_scene computes each view's supports when the tracker reaches it and drops them after,
    and gives the tracks that GaussianIdTracker.track gives from every view's supports at once."""
    import gc
    import weakref

    import trackref3d.tracking.gaussian as gaussian
    from trackref3d.tracking import GaussianIdTracker, iter_scene_supports

    seen, refs, alive = [], [], []

    def spy(*args, **kwargs):
        seen.append((kwargs["support_size"], kwargs["method"]))
        for sup in iter_scene_supports(*args, **kwargs):
            gc.collect()
            alive.append(sum(r() is not None for r in refs))  # earlier views' supports still held
            refs.append(weakref.ref(sup))
            yield sup

    monkeypatch.setattr(gaussian, "iter_scene_supports", spy)
    vids = scene.view_ids[:4]
    dets = {v: _gt_masks(scene, v)[1] for v in vids}
    ts = track_scene(scene.scene, dets, tracker="gaussian", support_size=48, support_method="csr")
    assert seen == [(48, "csr")] and ts.stats["supports_s"] > 0
    assert alive == [0, 0, 0, 0]
    assert sum(len(t.members) for t in ts.tracks.values()) == sum(len(d) for d in dets.values())  # every mask is tracked
    whole = scene_supports(scene.scene, dets, view_ids=vids, support_size=48, method="csr")
    ref = GaussianIdTracker().track(
        [v.view_id for v in scene.scene.views], dets, whole, means=scene.scene.gaussians.means.numpy()
    )
    assert ts.assignment.keys() == ref.assignment.keys()
    assert all(np.array_equal(ts.assignment[v], ref.assignment[v]) for v in ts.assignment)
    assert ts.tracks.keys() == ref.tracks.keys()
    for k, t in ts.tracks.items():
        r = ref.tracks[k]
        assert np.array_equal(t.support.ids, r.support.ids) and np.array_equal(t.support.weights, r.support.weights)
        assert t.centroid == r.centroid and t.extent == r.extent
    with pytest.raises(ConfigError, match="unknown option"):
        track_scene(scene.scene, dets, tracker="flow", support_size=48)


# --------------------------------------------------------------------------- the option


def test_the_support_size_option():
    base = {"out": "/tmp/out", "detector": "simulated"}
    assert LabelJobConfig(**base).support_size is None and LabelJobConfig(**base).tracker_options() == {}
    assert LabelJobConfig(**base, support_size=512).tracker_options() == {"support_size": 512}
    assert LabelJobConfig(**base, support_size=512, tracker="flow").tracker_options() == {}  # the flow tracker has no supports
    with pytest.raises(ConfigError) as exc:
        LabelJobConfig(**base, support_size=8)
    assert exc.value.where == "--support-size" and "at least 16" in str(exc.value)
    from typer.main import get_command

    from trackref3d.cli import app

    for command in ("label", "label-bulk"):
        params = {p.name: p for p in get_command(app).commands[command].params}
        assert "--support-size" in params["support_size"].opts and params["support_size"].default is None
    from services import models

    assert models.LabelOptions(out="/o", detector="simulated", support_size=256).support_size == 256
