"""SynthRef generator: determinism, ground-truth consistency with rendering, round trips, errors."""

from __future__ import annotations

import hashlib
import json
import math
import os
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from cli_runner import run_in_process
from scipy.spatial import cKDTree

from trackref3d import storage
from trackref3d.errors import ConfigError, FormatError, SceneFormatError, StorageError
from trackref3d.render import contributions, rasterize, render_cached
from trackref3d.scene import load_scene
from trackref3d.synth import load_synthref
from trackref3d.synth.categories import CATEGORIES
from trackref3d.synth.generate import SceneParams, _extended, build_scene, make_scene, render_view

TINY = SceneParams(seed=5, objects=3, views=4, width=64, height=48)


def _tree_digest(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(root.rglob("*")) if p.is_file()}


def test_grammar_has_at_least_12_categories_and_every_one_builds():
    assert len(CATEGORIES) >= 12
    rng = np.random.default_rng(0)
    for cat in CATEGORIES.values():
        for size in (0.0, 1.0):
            for color in cat.colors:
                model = cat.make(rng, size, 0.006, color)
                p = model.surfels.points
                assert len(p) > 50, cat.name
                assert p[:, 2].min() >= -1e-3, f"a {cat.name} must rest on z = 0"
                assert np.isfinite(p).all() and np.allclose(np.linalg.norm(model.surfels.normals, axis=1), 1.0)
    with pytest.raises(ValueError, match="cannot be"):
        CATEGORIES["banana"].make(rng, 0.5, 0.006, "blue")


def test_same_seed_same_bytes_and_other_seed_other_scene(tmp_path):
    """Equal parameters give equal bytes, also when the views render in worker processes."""
    make_scene(str(tmp_path / "a"), TINY)
    make_scene(str(tmp_path / "b"), TINY, jobs=2)
    a, b = _tree_digest(tmp_path / "a"), _tree_digest(tmp_path / "b")
    assert a == b and len(a) == 1 + 4 + 4 + 2 + 1 + 1  # transforms, images, instances, scene + visibility, ply, _SUCCESS
    other = build_scene(SceneParams(seed=6, objects=3, views=4, width=64, height=48))
    same = build_scene(TINY)
    assert not other.gaussians.equal(same.gaussians)
    assert [o.category for o in other.objects] != [o.category for o in same.objects] or not np.allclose(
        [o.centroid for o in other.objects], [o.centroid for o in same.objects]
    )


def test_objects_do_not_intersect_and_rest_on_the_table():
    for seed in range(8):
        built = build_scene(SceneParams(seed=seed, objects=8, views=1))
        w, d = built.table_size
        objs = built.objects
        for o in objs:
            assert abs(o.bbox_min[2]) < 2e-3, "objects stand on the table top"
            assert -w / 2 < o.bbox_min[0] and o.bbox_max[0] < w / 2 and -d / 2 < o.bbox_min[1] and o.bbox_max[1] < d / 2
        # Footprints are disjoint: seen from above, every Gaussian of one object is more than
        # a centimetre from every Gaussian of another.
        means = built.gaussians.means.numpy()
        trees = {o.id: cKDTree(means[o.gaussians[0] : o.gaussians[1], :2]) for o in objs}
        for a in objs:
            for b in objs:
                if b.id > a.id:
                    dist, _ = trees[a.id].query(means[b.gaussians[0] : b.gaussians[1], :2])
                    assert dist.min() > 0.01, f"seed {seed}: {a.category} and {b.category} touch"


def test_most_scenes_repeat_a_category_with_another_colour_or_size():
    repeats = 0
    for seed in range(20):
        objs = build_scene(SceneParams(seed=seed, objects=6, views=1)).objects
        by_cat: dict[str, list] = {}
        for o in objs:
            by_cat.setdefault(o.category, []).append(o)
        twins = [v for v in by_cat.values() if len(v) > 1]
        repeats += bool(twins)
        for group in twins:
            a, b = group[:2]
            vol = [np.prod(o.size) for o in (a, b)]
            assert a.color != b.color or max(vol) / min(vol) > 1.2, f"seed {seed}: two {a.category}s look alike"
    assert repeats >= 12


def test_cameras_orbit_in_capture_order_and_split_every_8th(synthref_scene):
    s = load_synthref(synthref_scene)
    centres = np.array([v.camera.center for v in s.scene.views])
    az = np.unwrap(np.arctan2(centres[:, 1], centres[:, 0]))
    steps = np.diff(az)
    assert (steps > 0).all() and abs(az[-1] - az[0]) > 1.8 * math.pi, "one loop, azimuth increasing"
    assert steps.max() < 3 * (2 * math.pi / 48), "consecutive views are close (video-like)"
    elev = np.degrees(np.arcsin(centres[:, 2] / np.linalg.norm(centres, axis=1)))
    assert elev.min() > 20 and elev.max() < 60 and elev.max() - elev.min() > 10
    for v in s.scene.views:  # every camera looks at the table
        assert np.linalg.norm(np.cross(v.camera.forward, -v.camera.center / np.linalg.norm(v.camera.center))) < 0.3
    assert s.split["test"] == [f"{i:04d}" for i in range(7, 48, 8)]
    assert len(s.split["train"]) == 42 and not set(s.split["train"]) & set(s.split["test"])
    assert [v.metadata["synthref_split"] for v in s.scene.views].count("test") == 6


def test_scene_round_trip_through_the_scene_readers(synthref_scene):
    scene = load_scene(synthref_scene)
    s = load_synthref(synthref_scene)
    assert scene.source_format == "transforms" and len(scene.views) == 48 and not scene.warnings
    assert len(scene.gaussians) == s.params["num_gaussians"] and scene.gaussians.sh_degree == 0
    assert [o.id for o in s.objects] == list(range(1, 7))
    ids = s.gaussian_object_ids()
    assert set(np.unique(ids)) == set(range(7)) and (np.diff(ids) >= 0).all()
    for o in s.objects:
        assert o.category in CATEGORIES and o.color in CATEGORIES[o.category].colors
        means = scene.gaussians.means[o.gaussians[0] : o.gaussians[1]].numpy()
        assert np.allclose(means.min(0), o.bbox_min, atol=1e-5) and np.allclose(means.max(0), o.bbox_max, atol=1e-5)
        assert np.allclose(o.centroid, (np.array(o.bbox_min) + o.bbox_max) / 2, atol=1e-6)
    # Several descriptions per object, none shared by two objects; the held-out paraphrases share none.
    texts = [t for o in s.objects for t in o.descriptions]
    assert all(len(o.descriptions) >= 3 and len(o.paraphrases) >= 3 for o in s.objects)
    assert len(texts) == len(set(texts)) and not set(texts) & {t for o in s.objects for t in o.paraphrases}
    # Re-rendering from what the readers loaded gives the stored images and instance maps.
    built = build_scene(SceneParams(seed=0))
    assert built.gaussians.equal(scene.gaussians)
    for view in (scene.views[0], scene.views[29]):
        again = render_view(built, view.camera)
        diff = np.abs(again.rgb.astype(int) - scene.load_image(view).astype(int))
        assert diff.max() <= 1 and (diff == 0).mean() > 0.999
        assert (again.instances == s.instance_map(view.view_id)).mean() > 0.999


def test_instance_maps_agree_with_the_rendered_weights(synthref_scene):
    s = load_synthref(synthref_scene)
    g = s.scene.gaussians
    owner = torch.from_numpy(s.gaussian_object_ids()).long()
    onehot = torch.nn.functional.one_hot(owner, len(s.objects) + 1).float()
    seen = 0
    for view in s.scene.views[::6]:
        c = contributions(g, view.camera)
        w = render_cached(c, onehot).numpy().reshape(view.camera.height, view.camera.width, -1)
        inst = s.instance_map(view.view_id)
        objects_w = w[..., 1:]
        alpha = w.sum(-1)
        expect = np.where(objects_w.max(-1) >= s.instance_threshold, objects_w.argmax(-1) + 1, 0)
        assert (expect == inst).mean() > 0.999
        fg = inst > 0
        assert (alpha[fg] >= s.instance_threshold).all(), "an object pixel is opaque"
        # Objects own their pixels by a margin: at least half the pixel's weight, more than any other object.
        assert (objects_w.max(-1)[fg] >= 0.5 * alpha[fg]).all()
        seen += fg.sum()
    assert seen > 1000


def test_object_pixels_are_where_its_gaussians_project(synthref_scene):
    s = load_synthref(synthref_scene)
    g = s.scene.gaussians
    for view in s.scene.views[3::9]:
        cam = view.camera
        inst = s.instance_map(view.view_id)
        c = contributions(g, cam)
        ids, wts = c.ids.numpy(), c.weights.numpy()
        strong = ids[wts > 0.3]  # Gaussians that carry some pixel of this view
        uv, z = cam.project(g.means.numpy()[strong])
        for o in s.objects:
            mask = inst == o.id
            vis = s.visibility[view.view_id][o.id]
            assert vis.visible_pixels == int(mask.sum())
            if vis.visible_pixels < 20:
                continue
            mine = (strong >= o.gaussians[0]) & (strong < o.gaussians[1])
            inside = cam.in_image(uv[mine], z[mine])
            px = np.floor(uv[mine][inside]).astype(int)
            # Distance from each projected centre to the object's mask, in pixels.
            dist = cv2.distanceTransform((~mask).astype(np.uint8), cv2.DIST_L2, 3)
            assert np.percentile(dist[px[:, 1], px[:, 0]], 95) <= 1.5, f"view {view.view_id}, {o.name}"
            x1, y1, x2, y2 = vis.bbox
            assert mask[int(y1) : int(y2), int(x1) : int(x2)].sum() == vis.visible_pixels


def test_visible_fraction_counts_occlusion_and_truncation(synthref_scene):
    s = load_synthref(synthref_scene)
    built = build_scene(SceneParams(seed=0))
    fractions = [v.visible_fraction for per in s.visibility.values() for v in per.values()]
    assert min(fractions) >= 0 and max(fractions) <= 1
    assert np.mean(np.array(fractions) > 0.9) > 0.3, "most objects are mostly visible"
    assert np.mean((np.array(fractions) > 0) & (np.array(fractions) < 0.7)) > 0.03, "some are partly hidden"
    view = s.scene.views[11]
    for o in s.objects:
        vis = s.visibility[view.view_id][o.id]
        ext = _extended(view.camera, 0.5)
        alone = rasterize(built.gaussians.subset(torch.arange(*o.gaussians)), ext).alpha.numpy() >= 0.5
        assert int(alone.sum()) == vis.amodal_pixels or vis.amodal_pixels == vis.visible_pixels
        my, mx = (ext.height - view.camera.height) // 2, (ext.width - view.camera.width) // 2
        in_frame = alone[my : my + view.camera.height, mx : mx + view.camera.width]
        shown = s.instance_map(view.view_id) == o.id
        if shown.sum():
            assert (in_frame[shown]).mean() > 0.97, "what the object shows is part of its amodal silhouette"


def test_publish_is_atomic(tmp_path, monkeypatch):
    import trackref3d.synth.generate as gen

    calls = {"n": 0}
    real = gen.render_view

    def failing(*a, **k):
        calls["n"] += 1
        if calls["n"] == 3:
            raise RuntimeError("disk on fire")
        return real(*a, **k)

    monkeypatch.setattr(gen, "render_view", failing)
    with pytest.raises(RuntimeError):
        make_scene(str(tmp_path / "scene"), TINY)
    assert os.listdir(tmp_path) == [], "no scene and no staging leftovers"


def test_bad_parameters_and_existing_output(tmp_path):
    with pytest.raises(ConfigError, match="--objects"):
        make_scene(str(tmp_path / "x"), SceneParams(objects=0))
    with pytest.raises(ConfigError, match="--size"):
        make_scene(str(tmp_path / "x"), SceneParams(width=4))
    with pytest.raises(ConfigError, match="--jobs"):
        make_scene(str(tmp_path / "x"), TINY, jobs=0)
    make_scene(str(tmp_path / "x"), TINY)
    with pytest.raises(StorageError, match="already holds"):
        make_scene(str(tmp_path / "x"), TINY)
    make_scene(str(tmp_path / "x"), SceneParams(seed=9, objects=2, views=2, width=32, height=24), overwrite=True)
    assert len(load_synthref(str(tmp_path / "x")).objects) == 2


def test_large_profile_is_a_room_scale_capture():
    """``--profile large``: at least 1M Gaussians, 200 views at 960x720; explicit options override it."""
    params = SceneParams.profile("large")
    assert (params.objects, params.views, params.width, params.height) == (12, 200, 960, 720)
    built = build_scene(replace(params, views=2))
    assert len(built.gaussians) >= 1_000_000 and len(built.objects) == 12
    small = SceneParams.profile("large", views=3, width=48, height=32, spacing=0.005, background_spacing_scale=None)
    assert (small.views, small.width, small.spacing, small.background_spacing_scale) == (3, 48, 0.005, 0.25)
    # A finer background multiplies the table's and room's surfels; the objects are unchanged.
    coarse, fine = (build_scene(SceneParams(seed=1, views=2, background_spacing_scale=s)) for s in (1.0, 0.5))
    n_objects = [o.gaussians[1] - o.gaussians[0] for o in coarse.objects]
    assert n_objects == [o.gaussians[1] - o.gaussians[0] for o in fine.objects]
    bg = coarse.objects[0].gaussians[0], fine.objects[0].gaussians[0]
    assert 3.5 < bg[1] / bg[0] < 4.5
    with pytest.raises(ConfigError, match="background spacing scale"):
        SceneParams(background_spacing_scale=0.01).check()


def test_reader_names_the_broken_file(tmp_path):
    with pytest.raises(SceneFormatError, match="not a SynthRef scene"):
        load_synthref(str(tmp_path))
    root = tmp_path / "s"
    make_scene(str(root), TINY)
    meta = root / "synthref" / "scene.json"
    doc = json.loads(meta.read_text())
    doc["objects"][0].pop("category")
    meta.write_text(json.dumps(doc))
    with pytest.raises(SceneFormatError, match=r"scene\.json.*category"):
        load_synthref(str(root))
    doc["objects"][0]["category"] = "mug"
    meta.write_text(json.dumps(doc))
    storage.write_image(str(root / "synthref" / "instances" / "0001.png"), np.zeros((5, 5), np.uint16))
    s = load_synthref(str(root))
    with pytest.raises(SceneFormatError, match=r"instances/0001\.png.*16-bit PNG of 64x48"):
        s.instance_map("0001")
    (root / "synthref" / "visibility.json").write_text("{not json")
    with pytest.raises(FormatError, match=r"visibility\.json"):
        load_synthref(str(root))


def test_cli_synth_make(tmp_path, capsys):
    """As a user runs it: a subprocess, one line on success; one line and exit code 2 on bad input
    through the same entry point in this process (each subprocess costs an interpreter and torch)."""
    from trackref3d.cli import main

    cli = Path(sys.executable).with_name("trackref3d")
    out = tmp_path / "cli"
    args = ["synth", "make", "--seed", "2", "--objects", "2", "--views", "3", "--size", "48x32", "--out", str(out)]
    done = subprocess.run([str(cli), *args], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert "wrote 2 objects, 3 views" in done.stderr
    assert len(load_synthref(str(out)).scene.views) == 3
    bad = run_in_process(*args)
    assert bad.returncode == 2 and "already holds a published scene" in bad.stderr, bad.stderr
    assert "Traceback" not in bad.stderr
    for extra, message in (
        (["--size", "48by32"], "expected WIDTHxHEIGHT"),
        (["--objects", "99"], "--objects must be 1-40"),
        (["--profile", "huge"], "unknown profile 'huge'; choose one of small, tiny, large"),
    ):
        capsys.readouterr()
        with pytest.raises(SystemExit) as exited:
            main([*args, *extra])
        err = capsys.readouterr().err
        assert exited.value.code == 2 and message in err, err
        assert "Traceback" not in err


@pytest.mark.s3
def test_scene_on_s3_round_trips(s3_bucket):
    uri = f"{s3_bucket}/synthref/tiny"
    make_scene(uri, TINY)
    s = load_synthref(uri)
    assert len(s.scene.views) == 4 and s.instance_map("0002").dtype == np.uint16
    assert storage.is_published(uri)


def test_cli_synth_sheet(synthref_scene, tmp_path):
    """Ground truth over detections, one column per view; a copy lands in build/test-output/synth."""
    cli = Path(sys.executable).with_name("trackref3d")
    out = tmp_path / "sheet.png"
    done = subprocess.run(
        [str(cli), "synth", "sheet", "--scene", synthref_scene, "--out", str(out), "--views", "0000,0024", "--scale", "2"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr
    sheet = storage.read_image(str(out))
    assert sheet.shape == (2 * (2 * 120 + 4), 2 * (2 * 160 + 4), 3)
    keep = Path(os.environ.get("TRACKREF3D_TEST_OUTPUT", Path(__file__).resolve().parents[1] / "build" / "test-output")) / "synth"
    keep.mkdir(parents=True, exist_ok=True)
    (keep / "sheet.png").write_bytes(out.read_bytes())
    # The ground-truth row tints exactly the objects' pixels of view 0000.
    s = load_synthref(synthref_scene)
    gt_row = sheet[2 : 2 + 240, 2 : 2 + 320]
    image = np.repeat(np.repeat(s.scene.load_image("0000"), 2, 0), 2, 1)
    changed = (gt_row != image).any(-1)
    objects = np.repeat(np.repeat(s.instance_map("0000") > 0, 2, 0), 2, 1)
    assert changed[objects].mean() > 0.95 and changed[~objects].mean() < 0.05
    # The rest through the same entry point in this process (a subprocess costs an interpreter and torch).
    only_gt = run_in_process("synth", "sheet", "--scene", synthref_scene, "--out", str(out), "--count", "3", "--detector", "none")
    assert only_gt.returncode == 0 and storage.read_image(str(out)).shape == (3 * 120 + 4, 3 * (3 * 160 + 4), 3)
    for args, message in ((["--views", "0000,9999"], "no view(s) 9999"), (["--out", str(tmp_path / "x.jpg")], ".png")):
        bad = run_in_process("synth", "sheet", "--scene", synthref_scene, "--out", str(out), *args)
        assert bad.returncode == 2 and message in bad.stderr, bad.stderr


def test_instance_maps_are_cached_for_the_most_recent_views_only(synthref_scene, monkeypatch):
    import trackref3d.synth.groundtruth as groundtruth

    monkeypatch.setattr(groundtruth, "INSTANCE_CACHE", 2)
    reads = []
    real = groundtruth.storage.read_image
    monkeypatch.setattr(groundtruth.storage, "read_image", lambda uri: reads.append(uri) or real(uri))
    s = load_synthref(synthref_scene, load_gaussians=False)
    a, b, c = s.view_ids[:3]
    first = s.instance_map(a).copy()
    s.instance_map(b)
    s.instance_map(a)  # cached; a is now the most recent
    s.instance_map(c)  # evicts b, the least recent
    assert len(reads) == 3 and list(s._instances) == [a, c]
    s.instance_map(b)
    assert len(reads) == 4 and list(s._instances) == [c, b]
    assert np.array_equal(s.instance_map(a), first) and len(reads) == 5
