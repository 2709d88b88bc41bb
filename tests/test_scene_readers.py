"""Scene readers on the real captures in ../shared/data, and round trips through the writers.

These check geometry, not only parsing: a wrong axis convention still parses.
"""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from trackref3d import storage
from trackref3d.scene import (
    Camera,
    GaussianCloud,
    load_scene,
    parse_ply,
    ply_bytes,
    read_colmap_model,
    read_colmap_points3d,
    read_ply,
    write_colmap_model,
    write_ply,
    write_transforms,
)
from trackref3d.scene.camera import quat_to_rotmat, rotmat_to_quat
from trackref3d.scene.summary import look_at_point

from sample_data import DATA, copy_sample, sample

for _name in ("fox", "ethiopian_head", "plush_dog"):
    sample(_name)  # fail at collection, loudly, if the shared captures are missing


def _rng(seed=0):
    return np.random.default_rng(seed)


def _random_rotation(rng) -> np.ndarray:
    q = rng.normal(size=4)
    return quat_to_rotmat(q / np.linalg.norm(q))


def _random_cloud(n: int, degree: int, seed: int = 0) -> GaussianCloud:
    g = torch.Generator().manual_seed(seed)
    q = torch.randn(n, 4, generator=g)
    return GaussianCloud(
        means=torch.randn(n, 3, generator=g),
        quats=q / q.norm(dim=1, keepdim=True),
        log_scales=torch.randn(n, 3, generator=g) - 3,
        opacity_logits=torch.randn(n, generator=g) * 3,
        sh=torch.randn(n, (degree + 1) ** 2, 3, generator=g),
    )


# --------------------------------------------------------------------------- fox (transforms.json)


def test_fox_intrinsics_and_distortion():
    scene = load_scene(DATA / "fox")
    assert scene.source_format == "transforms"
    assert len(scene.views) == 50 and all(v.image_uri for v in scene.views)
    cam = scene.views[0].camera
    assert (cam.width, cam.height) == (270, 480)
    assert cam.fx == pytest.approx(343.88) and cam.fy == pytest.approx(343.6225)
    assert cam.cx == pytest.approx(138.6395) and cam.cy == pytest.approx(241.317)
    assert cam.model == "OPENCV"
    assert cam.distortion_dict == pytest.approx({"k1": 0.0578421, "k2": -0.0805099, "p1": -0.000980296, "p2": 0.00015575})
    assert scene.views[0].view_id == "0001" and scene.views[0].metadata["sharpness"] == pytest.approx(31.752987436300323)
    assert scene.warnings == []


def test_fox_cameras_look_at_common_centre():
    scene = load_scene(DATA / "fox")
    centers = np.stack([c.center for c in scene.cameras])
    forwards = np.stack([c.forward for c in scene.cameras])
    # The shared data README: the origin is the point of interest; the least-squares point
    # nearest all optical axes is about (0.08, -0.05, -0.09).
    target = look_at_point(centers, forwards)
    assert np.allclose(target, [0.08, -0.05, -0.09], atol=0.02)
    to_origin = -centers / np.linalg.norm(centers, axis=1, keepdims=True)
    cos = np.einsum("ij,ij->i", forwards, to_origin)
    assert cos.min() > 0.96 and np.median(cos) > 0.99
    # image up (-y in OpenCV = +y in OpenGL) is close to world +Z
    ups = np.stack([c.up for c in scene.cameras])
    assert ups[:, 2].mean() > 0.94
    # the origin projects into every image, in front of the camera
    for cam in scene.cameras:
        uv, z = cam.project(np.zeros((1, 3)))
        assert cam.in_image(uv, z)[0]


def test_fox_matches_raw_transform_matrix():
    """OpenCV w2c = inverse(c2w_gl @ diag(1, -1, -1, 1)), checked against the raw file."""
    meta = json.loads((DATA / "fox" / "transforms.json").read_text())
    scene = load_scene(DATA / "fox")
    for frame, cam in zip(meta["frames"], scene.cameras):
        c2w = np.asarray(frame["transform_matrix"])
        assert np.allclose(cam.center, c2w[:3, 3])
        assert np.allclose(cam.forward, -c2w[:3, 2])  # OpenGL looks down -z
        assert np.allclose(cam.world_to_camera[0, :3], c2w[:3, 0])  # x right is shared


def test_fox_images_load_lazily():
    scene = load_scene(DATA / "fox")
    img = scene.load_image(3)
    assert img.shape == (480, 270, 3) and img.dtype == np.uint8
    assert img.std() > 10  # a real photo, not a blank


# --------------------------------------------------------------------------- ethiopian_head (LLFF)


def test_ethiopian_head_llff_poses_and_masks():
    scene = load_scene(DATA / "ethiopian_head")
    assert scene.source_format == "llff"
    assert len(scene.views) == 66 and scene.has_masks
    assert all(v.mask_uri and Path(v.mask_uri).stem == v.view_id for v in scene.views)
    cam = scene.views[0].camera
    assert (cam.width, cam.height, cam.cx, cam.cy) == (500, 500, 250.0, 250.0)
    assert cam.fx == cam.fy == pytest.approx(942.9468300816939)
    assert 3.3 < scene.views[0].metadata["near"] < scene.views[0].metadata["far"] < 5.1

    centers = np.stack([c.center for c in scene.cameras])
    forwards = np.stack([c.forward for c in scene.cameras])
    target = look_at_point(centers, forwards)
    assert np.allclose(target, [-0.52, 1.30, 1.72], atol=0.05)
    dist = np.linalg.norm(centers - target, axis=1)
    assert 4.0 < dist.min() and dist.max() < 4.5
    # mean camera up (the negated first LLFF column) is about (-0.06, -0.94, -0.35)
    up = np.stack([c.up for c in scene.cameras]).mean(axis=0)
    assert np.allclose(up / np.linalg.norm(up), [-0.06, -0.94, -0.35], atol=0.05)


def _carve(scene, cams, masks, n=40, half=1.0) -> np.ndarray:
    target = look_at_point(np.stack([c.center for c in cams]), np.stack([c.forward for c in cams]))
    axis = np.linspace(-half, half, n)
    grid = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), -1).reshape(-1, 3) + target
    keep = np.ones(len(grid), bool)
    for cam, mask in zip(cams, masks):
        uv, z = cam.project(grid)
        inside = cam.in_image(uv, z)
        hit = np.zeros(len(grid), bool)
        u = np.clip(uv[:, 0].astype(int), 0, cam.width - 1)
        v = np.clip(uv[:, 1].astype(int), 0, cam.height - 1)
        hit[inside] = mask[v[inside], u[inside]]
        keep &= hit
    return grid[keep]


def _silhouette_ious(cams, masks, hull, voxel_px=13) -> np.ndarray:
    """IoU of each mask with the hull's projection (voxel centres dilated to voxel size)."""
    import cv2

    out = []
    for cam, mask in zip(cams, masks):
        uv, z = cam.project(hull)
        ok = cam.in_image(uv, z)
        cover = np.zeros(mask.shape, np.uint8)
        cover[uv[ok, 1].astype(int), uv[ok, 0].astype(int)] = 1
        cover = cv2.dilate(cover, np.ones((voxel_px, voxel_px), np.uint8)).astype(bool)
        out.append((cover & mask).sum() / (cover | mask).sum())
    return np.array(out)


def test_ethiopian_head_visual_hull_is_consistent_with_masks():
    """Carving every third mask with the loaded poses (a 40^3 grid) gives a hull whose silhouette
    matches each of those masks with IoU > 0.9; poses with the LLFF columns misread (down taken as
    right, right as up) give a median IoU below 0.75."""
    scene = load_scene(DATA / "ethiopian_head")
    idx = list(range(0, 66, 3))
    cams = [scene.cameras[i] for i in idx]
    masks = [scene.load_mask(i) for i in idx]
    assert all(m.dtype == bool and 0.2 < m.mean() < 0.35 for m in masks)
    hull = _carve(scene, cams, masks)
    assert len(hull) > 2000
    ious = _silhouette_ious(cams, masks, hull)
    assert ious.min() > 0.9
    # Control: the true 'down' column taken as right and 'right' as up (a classic LLFF slip).
    wrong = []
    for cam in cams:
        c2w = cam.camera_to_world
        m = np.eye(4)
        m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = c2w[:3, 1], -c2w[:3, 0], c2w[:3, 2], c2w[:3, 3]
        wrong.append(Camera(cam.fx, cam.fy, cam.cx, cam.cy, cam.width, cam.height, np.linalg.inv(m)))
    assert np.median(_silhouette_ious(wrong, masks, _carve(scene, wrong, masks))) < 0.75


# --------------------------------------------------------------------------- plush_dog (3DGS ply + COLMAP)


def test_plush_dog_gaussians():
    g = read_ply(DATA / "plush_dog" / "gaussians.ply")
    assert len(g) == 15105 and g.sh_degree == 3 and g.sh.shape == (15105, 16, 3)
    assert torch.allclose(g.quats.norm(dim=1), torch.ones(15105), atol=1e-6)
    op = g.opacities
    assert torch.isfinite(op).all() and int((g.opacity_logits == 400.0).sum()) == 11928
    assert int((op == 1.0).sum()) >= 11928
    lo, hi = g.bounds()
    assert np.allclose(lo.numpy(), [-0.136, -0.094, -0.117], atol=2e-3)
    assert np.allclose(hi.numpy(), [0.068, 0.213, 0.079], atol=2e-3)
    scales = g.scales
    assert float(scales.min()) > 0 and float(scales.max()) < 0.05


def test_plush_dog_f_rest_is_channel_major():
    raw = (DATA / "plush_dog" / "gaussians.ply").read_bytes()
    body = raw[raw.index(b"end_header\n") + len(b"end_header\n") :]
    table = np.frombuffer(body, dtype="<f4").reshape(15105, 62)
    g = parse_ply(raw)
    # columns: x y z nx ny nz f_dc_0..2 (6..8) f_rest_0..44 (9..53) opacity scale rot
    rest = table[:, 9:54]
    assert np.array_equal(g.sh[:, 1, 0].numpy(), rest[:, 0])  # R, first higher coefficient
    assert np.array_equal(g.sh[:, 1, 1].numpy(), rest[:, 15])  # G starts after R's 15
    assert np.array_equal(g.sh[:, 15, 2].numpy(), rest[:, 44])
    assert np.array_equal(g.sh[:, 0].numpy(), table[:, 6:9])
    q = table[:, 58:62]
    assert np.allclose(g.quats.numpy(), q / np.linalg.norm(q, axis=1, keepdims=True), atol=1e-7)


@pytest.mark.parametrize("k", range(8))
def test_plush_dog_projects_inside_orbit_camera(k):
    g = read_ply(DATA / "plush_dog" / "gaussians.ply")
    centre = g.center().double().numpy()
    lo, hi = (t.double().numpy() for t in g.bounds())
    radius = 3.0 * np.linalg.norm(hi - lo)
    az = 2 * math.pi * k / 8
    eye = centre + radius * np.array([math.cos(az), math.sin(az), 0.4])
    cam = Camera.look_at(eye, centre, up=(0, 0, 1), width=160, height=120, fov_x_deg=50)
    uv, z = cam.project(g.means.double().numpy())
    assert (z > 0).all()
    assert cam.in_image(uv, z).mean() > 0.99
    # the model fills a good part of the frame rather than a dot at its centre
    spread = uv.max(axis=0) - uv.min(axis=0)
    assert spread[0] > 20 and spread[1] > 20


def test_plush_dog_colmap_cameras_and_points():
    model = read_colmap_model(DATA / "plush_dog" / "sparse" / "0")
    assert list(model.cameras) == [1] and model.images == {}
    cam = model.cameras[1]
    assert (cam.model, cam.width, cam.height) == ("PINHOLE", 3000, 2000)
    assert cam.params == pytest.approx((5515.068058727937, 5512.266033852541, 1500.0, 1000.0))
    pts = read_colmap_points3d(DATA / "plush_dog" / "sparse" / "0")
    assert len(pts.ids) == 5830 and pts.ids.min() == 1 and pts.ids.max() == 7309
    assert pts.track_lengths.min() == 2 and pts.track_lengths.max() == 20
    assert pts.track_lengths.mean() == pytest.approx(3.44, abs=0.01)
    assert pts.errors.min() >= 0 and pts.errors.mean() == pytest.approx(1.06, abs=0.01)
    assert pts.xyz[:, 2].min() == pytest.approx(-0.63, abs=0.01)


def test_plush_dog_scene_has_gaussians_and_unposed_camera():
    scene = load_scene(DATA / "plush_dog")
    assert scene.views == [] and len(scene.unposed_cameras) == 1
    assert scene.gaussians is not None and len(scene.gaussians) == 15105
    assert any("no images" in w for w in scene.warnings)


# --------------------------------------------------------------------------- round trips


def test_ply_round_trip_is_lossless_on_real_model(tmp_path):
    g = read_ply(DATA / "plush_dog" / "gaussians.ply")
    out = tmp_path / "a.ply"
    write_ply(out, g)
    g2 = read_ply(out)
    assert g2.equal(g)
    assert ply_bytes(g2) == out.read_bytes()  # and the written file is a fixed point


@pytest.mark.parametrize("degree", [0, 1, 2, 3])
def test_ply_round_trip_random(tmp_path, degree):
    g = _random_cloud(257, degree, seed=degree)
    write_ply(tmp_path / "g.ply", g)
    g2 = read_ply(tmp_path / "g.ply")
    assert g2.sh_degree == degree and g2.equal(g)
    assert g.content_hash() == g2.content_hash()


def test_ascii_and_big_endian_ply(tmp_path):
    g = _random_cloud(5, 1, seed=3)
    binary = ply_bytes(g)
    header, body = binary.split(b"end_header\n", 1)
    table = np.frombuffer(body, dtype="<f4").reshape(5, -1)
    big = header.replace(b"binary_little_endian", b"binary_big_endian") + b"end_header\n" + table.astype(">f4").tobytes()
    assert parse_ply(big).equal(g)
    ascii_body = "\n".join(" ".join(repr(float(v)) for v in row) for row in table).encode()
    text = header.replace(b"binary_little_endian", b"ascii") + b"end_header\n" + ascii_body + b"\n"
    assert parse_ply(text).equal(g)


def _random_cameras(n: int, models=("PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV", "FULL_OPENCV", "OPENCV_FISHEYE")):
    rng = _rng(7)
    cams = []
    for i in range(n):
        model = models[i % len(models)]
        w2c = np.eye(4)
        w2c[:3, :3] = _random_rotation(rng)
        w2c[:3, 3] = rng.normal(size=3)
        f = float(rng.uniform(200, 900))
        fy = f if model in ("SIMPLE_RADIAL", "RADIAL") else float(rng.uniform(200, 900))
        n_dist = {"PINHOLE": 0, "SIMPLE_RADIAL": 1, "RADIAL": 2, "OPENCV": 4, "FULL_OPENCV": 8, "OPENCV_FISHEYE": 4}[model]
        cams.append(
            Camera(
                f,
                fy,
                rng.uniform(100, 300),
                rng.uniform(100, 300),
                640,
                480,
                w2c,
                model,
                tuple(rng.normal(scale=0.01, size=n_dist)),
            )
        )
    return cams


def _assert_same_camera(a: Camera, b: Camera, atol=1e-9):
    assert (a.model, a.width, a.height) == (b.model, b.width, b.height)
    assert np.allclose([a.fx, a.fy, a.cx, a.cy], [b.fx, b.fy, b.cx, b.cy], atol=atol)
    assert np.allclose(a.distortion, b.distortion, atol=atol)
    assert np.allclose(a.world_to_camera, b.world_to_camera, atol=atol)


@pytest.mark.parametrize("binary", [True, False])
def test_colmap_round_trip(tmp_path, binary):
    cams = _random_cameras(12)
    names = [f"img_{i:03d}.png" for i in range(12)]
    sparse = tmp_path / "sparse" / "0"
    write_colmap_model(sparse, list(zip(names, cams)), binary=binary)
    (tmp_path / "images").mkdir()
    for name in names:
        storage.write_image(str(tmp_path / "images" / name), np.zeros((480, 640, 3), np.uint8))
    scene = load_scene(tmp_path)
    assert scene.source_format == "colmap"
    assert [v.view_id for v in scene.views] == [n[:-4] for n in names]
    for cam, view in zip(cams, scene.views):
        _assert_same_camera(cam, view.camera)


def test_colmap_scene_picks_up_masks_where_present(tmp_path):
    cams = _random_cameras(3, models=("PINHOLE",))
    names = ["a.jpg", "sub/b.jpg", "c.jpg"]
    write_colmap_model(tmp_path / "sparse" / "0", list(zip(names, cams)))
    for name in names:
        storage.write_image(str(tmp_path / "images" / name), np.zeros((480, 640, 3), np.uint8))
    mask = np.zeros((480, 640), bool)
    mask[10:20, 30:50] = True
    storage.write_image(str(tmp_path / "masks" / "sub" / "b.png"), mask)
    storage.write_image(str(tmp_path / "masks" / "c.png"), mask)
    scene = load_scene(tmp_path)
    assert [v.mask_uri is not None for v in scene.views] == [False, True, True]
    assert np.array_equal(scene.load_mask(1), mask) and scene.load_mask(0) is None
    assert not any("mask" in w for w in scene.warnings)


def test_colmap_text_and_binary_agree(tmp_path):
    cams = _random_cameras(6)
    views = [(f"v{i}.jpg", c) for i, c in enumerate(cams)]
    write_colmap_model(tmp_path / "bin", views, binary=True)
    write_colmap_model(tmp_path / "txt", views, binary=False)
    a, b = read_colmap_model(tmp_path / "bin"), read_colmap_model(tmp_path / "txt")
    for (_, ca), (_, cb) in zip(a.views(), b.views()):
        _assert_same_camera(ca, cb, atol=1e-12)


def test_colmap_simple_pinhole_becomes_pinhole(tmp_path):
    sparse = tmp_path / "sparse"
    sparse.mkdir()
    (sparse / "cameras.txt").write_text("# c\n1 SIMPLE_PINHOLE 100 80 90.5 50 40\n")
    (sparse / "images.txt").write_text("# i\n1 1 0 0 0 0.5 0 2 1 a.png\n\n")
    (tmp_path / "images").mkdir()
    storage.write_image(str(tmp_path / "images" / "a.png"), np.zeros((80, 100, 3), np.uint8))
    scene = load_scene(tmp_path)
    cam = scene.views[0].camera
    assert cam.model == "PINHOLE" and cam.fx == cam.fy == 90.5 and (cam.cx, cam.cy) == (50, 40)
    assert np.allclose(cam.center, [-0.5, 0, -2])


def test_transforms_round_trip_and_per_frame_intrinsics(tmp_path):
    cams = _random_cameras(5, models=("PINHOLE", "OPENCV", "OPENCV_FISHEYE"))
    for i in range(len(cams)):
        storage.write_image(str(tmp_path / "images" / f"f{i}.png"), np.zeros((480, 640, 3), np.uint8))
    write_transforms(str(tmp_path / "transforms.json"), [(f"images/f{i}.png", c) for i, c in enumerate(cams)])
    scene = load_scene(tmp_path)
    assert len(scene.views) == 5
    for cam, view in zip(cams, scene.views):
        _assert_same_camera(cam, view.camera)


def test_transforms_nerf_synthetic_variant(tmp_path):
    """Blender-style: only camera_angle_x, no w/h (taken from the image), no extensions."""
    c2w = np.eye(4)
    c2w[:3, 3] = [0, 0, 4]  # OpenGL camera at +z looking down -z: at the origin
    frames = [{"file_path": "./train/r_0", "transform_matrix": c2w.tolist()}]
    (tmp_path / "train").mkdir()
    storage.write_image(str(tmp_path / "train" / "r_0.png"), np.zeros((60, 80, 3), np.uint8))
    (tmp_path / "transforms.json").write_text(json.dumps({"camera_angle_x": 0.6911112070083618, "frames": frames}))
    scene = load_scene(tmp_path)
    cam = scene.views[0].camera
    assert (cam.width, cam.height, cam.cx, cam.cy) == (80, 60, 40, 30)
    assert cam.fx == pytest.approx(40 / math.tan(0.6911112070083618 / 2))
    assert scene.views[0].image_uri.endswith("r_0.png")
    uv, z = cam.project(np.zeros((1, 3)))
    assert z[0] == pytest.approx(4.0) and np.allclose(uv[0], [40, 30])
    # +y world (up in OpenGL) is up in the image: projects above the centre
    uv_up, _ = cam.project(np.array([[0.0, 1.0, 0.0]]))
    assert uv_up[0, 1] < 30


def test_llff_with_downscaled_images(tmp_path):
    src = DATA / "ethiopian_head"
    shutil.copyfile(src / "poses_bounds.npy", tmp_path / "poses_bounds.npy")
    (tmp_path / "images").mkdir()
    for p in sorted((src / "images").iterdir()):
        storage.write_image(str(tmp_path / "images" / (p.stem + ".png")), np.zeros((125, 125, 3), np.uint8))
    full = load_scene(src)
    small = load_scene(tmp_path)
    assert small.views[0].camera.width == 125
    for a, b in zip(full.cameras, small.cameras):
        _assert_same_camera(a.scaled(0.25), b)
    assert not small.has_masks


def test_llff_picks_images_factor_folder(tmp_path):
    """No images/: the images_<factor>/ folder with one image per pose is used."""
    src = DATA / "ethiopian_head"
    shutil.copyfile(src / "poses_bounds.npy", tmp_path / "poses_bounds.npy")
    names = sorted(p.stem for p in (src / "images").iterdir())
    for folder, size, count in (("images_2", 250, 66), ("images_4", 125, 66), ("images_1", 500, 3)):
        (tmp_path / folder).mkdir()
        for stem in names[:count]:
            storage.write_image(str(tmp_path / folder / f"{stem}.png"), np.zeros((size, size, 3), np.uint8))
    scene = load_scene(tmp_path)
    assert Path(scene.views[0].image_uri).parent.name == "images_2"
    assert scene.views[0].camera.width == 250
    assert scene.views[0].camera.fx == pytest.approx(942.9468300816939 / 2)


def test_rotation_quaternion_round_trip():
    rng = _rng(1)
    for _ in range(100):
        r = _random_rotation(rng)
        assert np.allclose(quat_to_rotmat(rotmat_to_quat(r)), r, atol=1e-12)


def test_camera_dict_round_trip():
    for cam in _random_cameras(6):
        _assert_same_camera(Camera.from_dict(json.loads(json.dumps(cam.to_dict()))), cam)


# --------------------------------------------------------------------------- detection and hashing


def test_inria_output_layout_picks_latest_iteration(tmp_path):
    for it, seed in ((7000, 1), (30000, 2)):
        write_ply(tmp_path / "point_cloud" / f"iteration_{it}" / "point_cloud.ply", _random_cloud(10, 0, seed))
    scene = load_scene(tmp_path)
    assert scene.gaussians_uri.endswith("iteration_30000/point_cloud.ply")
    assert scene.gaussians.equal(_random_cloud(10, 0, 2))


def test_point_cloud_ply_beside_transforms_is_not_taken_for_gaussians(tmp_path):
    """nerfstudio captures carry sparse_pc.ply (x y z + colours): not a 3DGS model."""
    copy_sample("fox", tmp_path / "fox")
    header = "ply\nformat binary_little_endian 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\n"
    header += "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    (tmp_path / "fox" / "sparse_pc.ply").write_bytes(header.encode() + bytes(2 * 15))
    scene = load_scene(tmp_path / "fox")
    assert scene.gaussians is None and scene.gaussians_uri is None and len(scene.views) == 50
    # a 3DGS model under any single .ply name is found
    write_ply(tmp_path / "fox" / "sparse_pc.ply", _random_cloud(4, 1))
    assert load_scene(tmp_path / "fox").gaussians.equal(_random_cloud(4, 1))


def test_single_ply_file_is_a_scene():
    scene = load_scene(DATA / "plush_dog" / "gaussians.ply")
    assert scene.source_format == "ply" and len(scene.gaussians) == 15105 and scene.views == []


def test_several_camera_sources_warn_and_format_chooses(tmp_path):
    copy_sample("fox", tmp_path / "s")
    fox = load_scene(tmp_path / "s")
    write_colmap_model(tmp_path / "s" / "sparse" / "0", [(Path(v.image_uri).name, v.camera) for v in fox.views])
    scene = load_scene(tmp_path / "s")
    assert scene.source_format == "transforms"
    assert any("also holds colmap" in w for w in scene.warnings)
    colmap = load_scene(tmp_path / "s", format="colmap", missing_images="error")
    assert colmap.source_format == "colmap" and len(colmap.views) == 50
    for a, b in zip(fox.views, colmap.views):
        # fox's rotations are orthonormal to ~1e-6 only; COLMAP's quaternions project them
        assert a.image_uri == b.image_uri and np.allclose(a.camera.world_to_camera, b.camera.world_to_camera, atol=1e-5)
    assert not any("also holds" in w for w in colmap.warnings)


def test_format_override(tmp_path):
    copy_sample("plush_dog", tmp_path / "dog")
    scene = load_scene(tmp_path / "dog", format="ply")
    assert scene.source_format == "ply" and scene.unposed_cameras == []


def test_content_hash_depends_on_content_not_location(tmp_path):
    a = tmp_path / "a"
    b = tmp_path / "b"
    copy_sample("fox", a)
    copy_sample("fox", b)
    ha, hb = load_scene(a).content_hash(), load_scene(b).content_hash()
    assert ha == hb
    img = b / "images" / "0001.jpg"
    data = bytearray(img.read_bytes())
    data[-3] ^= 0xFF
    img.write_bytes(bytes(data))
    assert load_scene(b).content_hash() != ha
