"""Malformed inputs: every one must fail with a typed error that names the file and the problem.

Each test builds its bad input in ``tmp_path`` (a corrupted copy of a real capture from
``shared/data`` or a small hand-built file), calls the public API and checks three things:
the exception class (``SceneFormatError`` for bad content, ``StorageError`` for missing or
unreadable locations, both ``TrackRef3DError``), that ``str(exc)`` contains the offending
file's path, and that it contains a word saying what is wrong. The CLI tests run the real
``trackref3d`` executable and check the one-line ``error:`` contract and exit code 2.
"""

from __future__ import annotations

import json
import os
import shutil
import struct
import subprocess
import sys
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import torch
from cli_runner import run_in_process

from trackref3d.errors import ConfigError, SceneFormatError, StorageError, TrackRef3DError
from trackref3d.scene import (
    GaussianCloud,
    load_scene,
    parse_ply,
    read_colmap_model,
    read_llff,
    read_ply,
    read_transforms,
    write_ply,
)
from trackref3d.scene.summary import summarize

from sample_data import copy_sample, sample

TRACKREF3D = Path(sys.executable).with_name("trackref3d")


# --------------------------------------------------------------------------- helpers


@pytest.fixture
def fox(tmp_path: Path) -> Path:
    return copy_sample("fox", tmp_path / "fox")


@pytest.fixture
def head(tmp_path: Path) -> Path:
    return copy_sample("ethiopian_head", tmp_path / "head")


@pytest.fixture
def dog(tmp_path: Path) -> Path:
    return copy_sample("plush_dog", tmp_path / "dog")


def check_error(excinfo: pytest.ExceptionInfo, cls: type[TrackRef3DError], path: os.PathLike | str, *words: str) -> str:
    """The raised error is exactly ``cls`` (not a mere base class), names ``path`` and says ``words``."""
    exc = excinfo.value
    assert type(exc) is cls, f"expected {cls.__name__}, got {type(exc).__name__}: {exc}"
    assert isinstance(exc, TrackRef3DError)
    msg = str(exc)
    assert str(path) in msg, f"message does not name {path}: {msg!r}"
    for w in words:
        assert w.lower() in msg.lower(), f"message lacks {w!r}: {msg!r}"
    return msg


def fails(cls: type[TrackRef3DError], path: os.PathLike | str, *words: str, call: Callable[[], object]) -> str:
    """Run ``call``; it must raise ``cls`` naming ``path`` and saying ``words``. Returns the message."""
    with pytest.raises(TrackRef3DError) as excinfo:
        call()
    return check_error(excinfo, cls, path, *words)


def listing(root: Path) -> dict[str, tuple[int, int]]:
    """Every file and directory under ``root`` with its size and mtime."""
    out = {}
    for p in sorted(root.rglob("*")):
        st = p.stat()
        out[str(p.relative_to(root))] = (st.st_size if p.is_file() else -1, st.st_mtime_ns)
    return out


# ---- PLY

DOG_PLY = "gaussians.ply"


def ply_layout(data: bytes) -> tuple[int, list[str]]:
    """(offset of the body, vertex property names) of a binary 3DGS ply."""
    end = data.index(b"end_header\n") + len(b"end_header\n")
    names = [line.split()[-1] for line in data[:end].decode().splitlines() if line.startswith("property")]
    return end, names


def poke_float(path: Path, vertex: int, prop: str, value: float) -> None:
    """Overwrite one float32 value of a binary little-endian 3DGS ply in place."""
    data = bytearray(path.read_bytes())
    body, names = ply_layout(bytes(data))
    offset = body + 4 * (vertex * len(names) + names.index(prop))
    data[offset : offset + 4] = struct.pack("<f", value)
    path.write_bytes(bytes(data))


def small_ply(n_rest: int = 0, *, drop: tuple[str, ...] = (), rows: int = 4, fmt: str = "binary_little_endian") -> bytes:
    """A tiny valid-looking 3DGS ply with ``n_rest`` f_rest properties, minus ``drop``."""
    names = ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
    names += [f"f_rest_{i}" for i in range(n_rest)]
    names += ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    names = [n for n in names if n not in drop]
    values = np.full((rows, len(names)), 0.25, np.float32)
    if "rot_0" in names:
        values[:, names.index("rot_0")] = 1.0
    header = ["ply", f"format {fmt} 1.0", f"element vertex {rows}"] + [f"property float {n}" for n in names]
    head = ("\n".join(header + ["end_header"]) + "\n").encode()
    if fmt == "ascii":
        return head + "\n".join(" ".join(str(v) for v in row) for row in values).encode() + b"\n"
    return head + values.astype("<f4").tobytes()


# ---- COLMAP


def cameras_txt(path: Path, lines: list[str]) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("# CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]\n" + "\n".join(lines) + "\n")
    return path


def images_txt(path: Path, entries: Sequence[tuple[int, tuple[float, ...], int, str]]) -> Path:
    """``entries``: (image id, qw qx qy qz tx ty tz, camera id, name); empty POINTS2D lines."""
    text = "# IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME\n"
    for iid, pose, cid, name in entries:
        text += f"{iid} " + " ".join(str(v) for v in pose) + f" {cid} {name}\n\n"
    path.write_text(text)
    return path


def images_bin(path: Path, entries: Sequence[tuple[int, tuple[float, ...], int, str]]) -> Path:
    """COLMAP binary images file, no 2D points (layout of reconstruction_io.cc)."""
    chunks = [struct.pack("<Q", len(entries))]
    for iid, pose, cid, name in entries:
        chunks.append(struct.pack("<idddddddi", iid, *pose, cid) + name.encode() + b"\x00" + struct.pack("<Q", 0))
    path.write_bytes(b"".join(chunks))
    return path


IDENTITY = (1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


def colmap_scene(root: Path, cameras: list[str], n_images: int = 2, *, camera_id: int = 1) -> Path:
    """``root/sparse/0/cameras.txt`` + ``images.txt`` and ``root/images/*.jpg`` (tiny real JPEGs)."""
    sparse = root / "sparse" / "0"
    cameras_txt(sparse / "cameras.txt", cameras)
    images = root / "images"
    images.mkdir(parents=True, exist_ok=True)
    jpgs = sorted((sample("fox") / "images").iterdir())[:n_images]
    entries = []
    for i, jpg in enumerate(jpgs, start=1):
        shutil.copyfile(jpg, images / jpg.name)
        entries.append((i, (1.0, 0.0, 0.0, 0.0, 0.0, 0.0, float(i)), camera_id, jpg.name))
    images_txt(sparse / "images.txt", entries)
    return root


# ---- transforms.json


def edit_json(path: Path, change: Callable[[dict], None]) -> Path:
    meta = json.loads(path.read_text())
    change(meta)
    path.write_text(json.dumps(meta))
    return path


# --------------------------------------------------------------------------- .ply


def test_ply_truncated_body(dog: Path) -> None:
    ply = dog / DOG_PLY
    data = ply.read_bytes()
    ply.write_bytes(data[: len(data) - 1000])
    msg = fails(SceneFormatError, ply, "truncated", "15105 vertices", call=lambda: read_ply(str(ply)))
    assert "bytes" in msg


def test_ply_truncated_body_in_scene(dog: Path) -> None:
    """The Gaussian model beside a COLMAP model: load_scene names the ply, not the scene dir."""
    ply = dog / DOG_PLY
    ply.write_bytes(ply.read_bytes()[:5000])
    fails(SceneFormatError, ply, "truncated", call=lambda: load_scene(str(dog)))


def test_ply_truncated_ascii_body(tmp_path: Path) -> None:
    ply = tmp_path / "ascii.ply"
    ply.write_bytes(small_ply(fmt="ascii", rows=4)[:-40])
    fails(SceneFormatError, ply, "truncated", call=lambda: read_ply(str(ply)))


@pytest.mark.parametrize("prop", ["opacity", "rot_3", "scale_1", "f_dc_0"])
def test_ply_missing_required_property(tmp_path: Path, prop: str) -> None:
    ply = tmp_path / "no_prop.ply"
    ply.write_bytes(small_ply(drop=(prop,)))
    fails(SceneFormatError, ply, "missing", prop, call=lambda: read_ply(str(ply)))


def test_ply_renamed_opacity_in_real_file(dog: Path) -> None:
    """The real header with 'opacity' renamed: same byte layout, but the property is gone."""
    ply = dog / DOG_PLY
    data = ply.read_bytes()
    assert b"property float opacity\n" in data
    ply.write_bytes(data.replace(b"property float opacity\n", b"property float opacitx\n", 1))
    fails(SceneFormatError, ply, "missing vertex properties opacity", call=lambda: read_ply(str(ply)))


@pytest.mark.parametrize(
    ("prop", "value", "label"),
    [("opacity", float("nan"), "opacity"), ("x", float("inf"), "x/y/z"), ("f_rest_44", float("nan"), "f_rest")],
)
def test_ply_nan_values(dog: Path, prop: str, value: float, label: str) -> None:
    ply = dog / DOG_PLY
    poke_float(ply, 7000, prop, value)
    msg = fails(SceneFormatError, ply, "NaN", label, call=lambda: read_ply(str(ply)))
    assert "vertex 7000" in msg


def test_ply_zero_quaternion(dog: Path) -> None:
    ply = dog / DOG_PLY
    for prop in ("rot_0", "rot_1", "rot_2", "rot_3"):
        poke_float(ply, 123, prop, 0.0)
    msg = fails(SceneFormatError, ply, "zero quaternion", call=lambda: read_ply(str(ply)))
    assert "vertex 123" in msg


def test_ply_header_without_end_header(dog: Path) -> None:
    ply = dog / DOG_PLY
    data = ply.read_bytes()
    body, _ = ply_layout(data)
    ply.write_bytes(data[: body - len(b"end_header\n")])  # the header alone, cut before end_header
    fails(SceneFormatError, ply, "end_header", call=lambda: read_ply(str(ply)))


def test_ply_not_a_ply(tmp_path: Path) -> None:
    ply = tmp_path / "points.ply"
    ply.write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(100))
    fails(SceneFormatError, ply, "not a PLY", call=lambda: read_ply(str(ply)))


@pytest.mark.parametrize(("n_rest", "word"), [(12, "SH coefficients"), (10, "multiple of 3"), (30, "SH coefficients")])
def test_ply_f_rest_count_not_an_sh_degree(tmp_path: Path, n_rest: int, word: str) -> None:
    ply = tmp_path / f"rest{n_rest}.ply"
    ply.write_bytes(small_ply(n_rest))
    fails(SceneFormatError, ply, f"{n_rest} f_rest", word, call=lambda: read_ply(str(ply)))


def test_small_ply_builder_is_valid(tmp_path: Path) -> None:
    """Control for the tests above: the unmodified builder output reads back (degree 0 and 3)."""
    for n_rest, degree in ((0, 0), (45, 3)):
        cloud = parse_ply(small_ply(n_rest), where="ok.ply")
        assert cloud.sh_degree == degree and len(cloud) == 4


def test_parse_ply_names_its_where_argument() -> None:
    data = small_ply(fmt="ascii").replace(b"0.25", b"abc", 1)
    with pytest.raises(SceneFormatError) as excinfo:
        parse_ply(data, where="s3://bucket/scene/model.ply")
    check_error(excinfo, SceneFormatError, "s3://bucket/scene/model.ply", "non-numeric")


def test_ply_missing_file_is_a_storage_error(tmp_path: Path) -> None:
    missing = tmp_path / "nope" / "gaussians.ply"
    fails(StorageError, missing, "does not exist", call=lambda: read_ply(str(missing)))


# --------------------------------------------------------------------------- COLMAP


def test_colmap_truncated_cameras_bin(dog: Path) -> None:
    cams = dog / "sparse" / "0" / "cameras.bin"
    data = cams.read_bytes()
    assert len(data) == 64
    cams.write_bytes(data[:50])  # cut inside the PINHOLE parameters
    fails(SceneFormatError, cams, "truncated", call=lambda: read_colmap_model(str(cams.parent)))


def test_colmap_truncated_images_bin(dog: Path) -> None:
    sparse = dog / "sparse" / "0"
    entries = [(i, IDENTITY, 1, f"IMG_{i:04d}.jpg") for i in range(1, 4)]
    data = images_bin(sparse / "images.bin", entries).read_bytes()
    assert len(read_colmap_model(str(sparse)).images) == 3  # control: the untruncated file reads
    (sparse / "images.bin").write_bytes(data[:-30])
    fails(SceneFormatError, sparse / "images.bin", "truncated", call=lambda: read_colmap_model(str(sparse)))


def test_colmap_unknown_camera_model_id(dog: Path) -> None:
    cams = dog / "sparse" / "0" / "cameras.bin"
    data = bytearray(cams.read_bytes())
    assert struct.unpack_from("<i", data, 12)[0] == 1  # PINHOLE
    struct.pack_into("<i", data, 12, 42)
    cams.write_bytes(bytes(data))
    fails(SceneFormatError, cams, "unknown camera model id 42", call=lambda: read_colmap_model(str(cams.parent)))


@pytest.mark.parametrize("with_images", [True, False], ids=["posed", "unposed"])
def test_colmap_unsupported_model_in_scene(tmp_path: Path, with_images: bool) -> None:
    """FOV is a known COLMAP model (it parses) that the Camera type cannot represent."""
    root = colmap_scene(tmp_path / "scene", ["1 FOV 270 480 343.9 343.6 135 240 0.9"])
    if not with_images:
        (root / "sparse" / "0" / "images.txt").unlink()
    cams = root / "sparse" / "0" / "cameras.txt"
    fails(SceneFormatError, cams, "camera model FOV", "not supported", call=lambda: load_scene(str(root)))


def test_colmap_scene_control_loads(tmp_path: Path) -> None:
    """Control for the COLMAP tests: the same builder with a PINHOLE camera loads."""
    root = colmap_scene(tmp_path / "scene", ["1 PINHOLE 270 480 343.9 343.6 135 240"])
    scene = load_scene(str(root))
    assert scene.source_format == "colmap" and len(scene.views) == 2 and not scene.warnings


def test_colmap_cameras_txt_wrong_parameter_count(tmp_path: Path) -> None:
    root = colmap_scene(tmp_path / "scene", ["1 PINHOLE 270 480 343.9 343.6 135"])
    cams = root / "sparse" / "0" / "cameras.txt"
    msg = fails(SceneFormatError, cams, "takes 4 parameters, found 3", call=lambda: load_scene(str(root)))
    assert "line 2" in msg


def test_colmap_cameras_txt_unknown_model_name(tmp_path: Path) -> None:
    cams = cameras_txt(tmp_path / "sparse" / "cameras.txt", ["1 FISHEYE_PANO 270 480 1 2 3"])
    fails(SceneFormatError, cams, "unknown camera model", call=lambda: read_colmap_model(str(cams.parent)))


def test_colmap_image_refers_to_undefined_camera(tmp_path: Path) -> None:
    root = colmap_scene(tmp_path / "scene", ["1 PINHOLE 270 480 343.9 343.6 135 240"], camera_id=7)
    imgs = root / "sparse" / "0" / "images.txt"
    fails(SceneFormatError, imgs, "camera 7", call=lambda: load_scene(str(root)))


def test_colmap_images_bin_zero_quaternion(dog: Path) -> None:
    sparse = dog / "sparse" / "0"
    imgs = images_bin(sparse / "images.bin", [(1, (0.0, 0.0, 0.0, 0.0, 1.0, 2.0, 3.0), 1, "a.jpg")])
    fails(SceneFormatError, imgs, "zero quaternion", call=lambda: load_scene(str(dog), load_gaussians=False))


def test_colmap_model_directory_without_cameras(tmp_path: Path) -> None:
    sparse = tmp_path / "sparse" / "0"
    sparse.mkdir(parents=True)
    (sparse / "points3D.txt").write_text("")
    fails(SceneFormatError, sparse, "no cameras.bin", call=lambda: read_colmap_model(str(sparse)))


def test_colmap_model_directory_missing_is_a_storage_error(tmp_path: Path) -> None:
    missing = tmp_path / "no" / "sparse"
    fails(StorageError, missing, "does not exist", call=lambda: read_colmap_model(str(missing)))


# --------------------------------------------------------------------------- transforms.json


@pytest.mark.parametrize(
    "change",
    [lambda m: m.pop("frames"), lambda m: m.update(frames=[]), lambda m: m.update(frames={"0": 1})],
    ids=["missing", "empty", "not-a-list"],
)
def test_transforms_without_frames(fox: Path, change) -> None:
    tf = edit_json(fox / "transforms.json", change)
    fails(SceneFormatError, tf, "frames", call=lambda: read_transforms(str(tf)))
    fails(SceneFormatError, tf, "frames", call=lambda: load_scene(str(fox)))


def test_transforms_all_images_missing(fox: Path) -> None:
    shutil.rmtree(fox / "images")
    tf = fox / "transforms.json"
    msg = fails(SceneFormatError, tf, "none of the 50 listed images exist", call=lambda: load_scene(str(fox)))
    assert "0001.jpg" in msg
    # ... whatever the missing-image policy
    fails(SceneFormatError, tf, "none of the 50", call=lambda: load_scene(str(fox), missing_images="drop"))


@pytest.mark.parametrize("garbage", [b'{"frames": [', b"", b"\xff\xfe not utf-8"], ids=["cut", "empty", "binary"])
def test_transforms_invalid_json(fox: Path, garbage: bytes) -> None:
    tf = fox / "transforms.json"
    tf.write_bytes(garbage)
    word = "UTF-8" if garbage.startswith(b"\xff") else "invalid JSON"
    fails(SceneFormatError, tf, word, call=lambda: read_transforms(str(tf)))
    fails(SceneFormatError, tf, word, call=lambda: load_scene(str(tf)))


@pytest.mark.parametrize(
    ("deform", "word"),
    [
        (np.diag([2.0, 2.0, 2.0, 1.0]), "not rigid"),  # uniform scale
        (np.array([[1, 0.3, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]]), "not rigid"),  # shear
        (np.diag([1.0, 1.0, -1.0, 1.0]), "reflection"),  # mirror
    ],
    ids=["scaled", "sheared", "mirrored"],
)
def test_transforms_non_rigid_matrix(fox: Path, deform: np.ndarray, word: str) -> None:
    def change(meta: dict) -> None:
        c2w = np.asarray(meta["frames"][3]["transform_matrix"])
        meta["frames"][3]["transform_matrix"] = (c2w @ deform).tolist()

    tf = edit_json(fox / "transforms.json", change)
    msg = fails(SceneFormatError, tf, word, call=lambda: load_scene(str(fox)))
    assert "frame 3" in msg and "0004.jpg" in msg


def test_transforms_matrix_not_numeric(fox: Path) -> None:
    tf = edit_json(fox / "transforms.json", lambda m: m["frames"][0].update(transform_matrix=[[1, 2], "x"]))
    fails(SceneFormatError, tf, "transform_matrix", call=lambda: read_transforms(str(tf)))


def test_transforms_nan_in_matrix(fox: Path) -> None:
    tf = fox / "transforms.json"
    text = tf.read_text()
    tf.write_text(text.replace("3.168359405609479", "NaN", 1))  # Python's json reads NaN
    fails(SceneFormatError, tf, "NaN", call=lambda: read_transforms(str(tf)))


def test_corrupt_jpeg_detected_by_summarize(fox: Path) -> None:
    bad = fox / "images" / "0007.jpg"
    bad.write_bytes(os.urandom(2000))
    scene = load_scene(str(fox))  # sizes come from the JSON: loading does not open images
    with pytest.raises(TrackRef3DError) as excinfo:
        summarize(scene, check_images=True)
    check_error(excinfo, SceneFormatError, bad, "not a readable image")


def test_truncated_jpeg_detected_by_load_image(fox: Path) -> None:
    bad = fox / "images" / "0008.jpg"
    bad.write_bytes(bad.read_bytes()[:6000])  # header intact, entropy-coded data cut
    scene = load_scene(str(fox))
    summarize(scene, check_images=True)  # the header is fine
    assert scene.load_image("0009").shape == (480, 270, 3)  # control: a neighbour decodes
    with pytest.raises(TrackRef3DError) as excinfo:
        scene.load_image("0008")
    check_error(excinfo, SceneFormatError, bad, "truncated")


def test_image_of_wrong_size_detected_by_load_image(fox: Path) -> None:
    from PIL import Image

    bad = fox / "images" / "0012.jpg"
    Image.new("RGB", (100, 50)).save(bad)
    scene = load_scene(str(fox))
    fails(SceneFormatError, bad, "100x50", "270x480", call=lambda: scene.load_image("0012"))
    assert any("0012" in w and "100x50" in w for w in summarize(scene)["warnings"])


def test_missing_images_warn_drop_error(fox: Path) -> None:
    gone = ["0002.jpg", "0030.jpg", "0115.jpg"]
    for name in gone:
        (fox / "images" / name).unlink()
    tf = fox / "transforms.json"

    scene = load_scene(str(fox), missing_images="warn")
    assert len(scene.views) == 50
    assert [v.view_id for v in scene.views if v.image_uri is None] == ["0002", "0030", "0115"]
    (warning,) = [w for w in scene.warnings if "missing" in w]
    assert "3 of 50" in warning and all(name in warning for name in gone)
    fails(SceneFormatError, "0002", "does not exist", call=lambda: scene.load_image("0002"))

    dropped = load_scene(str(fox), missing_images="drop")
    assert len(dropped.views) == 47 and any("3 of 50" in w and "dropped" in w for w in dropped.warnings)

    msg = fails(SceneFormatError, tf, "does not exist", call=lambda: load_scene(str(fox), missing_images="error"))
    assert str(fox / "images" / "0002.jpg") in msg


# --------------------------------------------------------------------------- LLFF


def test_llff_more_poses_than_images(head: Path) -> None:
    npy = head / "poses_bounds.npy"
    arr = np.load(npy)
    np.save(npy, np.concatenate([arr, arr[:2]]))
    fails(SceneFormatError, npy, "68 poses but 66 images", call=lambda: load_scene(str(head)))


def test_llff_fewer_images_than_poses(head: Path) -> None:
    (head / "images" / "DSC_0040.jpg").unlink()
    npy = head / "poses_bounds.npy"
    fails(SceneFormatError, npy, "66 poses but 65 images", call=lambda: read_llff(str(head)))


@pytest.mark.parametrize("shape", [(66, 15), (66 * 17,), (66, 17, 1)])
def test_llff_wrong_shape(head: Path, shape: tuple[int, ...]) -> None:
    npy = head / "poses_bounds.npy"
    arr = np.load(npy)
    np.save(npy, arr.reshape(-1)[: int(np.prod(shape))].reshape(shape))
    fails(SceneFormatError, npy, "expected shape (N, 17)", call=lambda: load_scene(str(head)))


def test_llff_not_an_npy(head: Path) -> None:
    npy = head / "poses_bounds.npy"
    npy.write_bytes(b"this is no numpy file" * 10)
    fails(SceneFormatError, npy, "not a readable .npy", call=lambda: read_llff(str(head)))


def test_llff_nan_pose(head: Path) -> None:
    npy = head / "poses_bounds.npy"
    arr = np.load(npy)
    arr[5, 3] = np.nan
    np.save(npy, arr)
    fails(SceneFormatError, npy, "NaN", call=lambda: load_scene(str(head)))


def test_llff_non_rigid_pose(head: Path) -> None:
    npy = head / "poses_bounds.npy"
    arr = np.load(npy)
    arr[10, 0:3] *= 1.5  # first row of the 3x5 pose: the rotation is no longer orthonormal
    np.save(npy, arr)
    msg = fails(SceneFormatError, npy, "not rigid", call=lambda: load_scene(str(head)))
    assert "row 10" in msg


# --------------------------------------------------------------------------- detection / locations


def test_empty_directory(tmp_path: Path) -> None:
    empty = tmp_path / "empty"
    empty.mkdir()
    fails(SceneFormatError, empty, "no scene found", call=lambda: load_scene(str(empty)))


def test_nonexistent_path(tmp_path: Path) -> None:
    missing = tmp_path / "does" / "not" / "exist"
    fails(StorageError, missing, "does not exist", call=lambda: load_scene(str(missing)))
    fails(
        StorageError,
        missing / "transforms.json",
        "does not exist",
        call=lambda: read_transforms(str(missing / "transforms.json")),
    )
    fails(StorageError, missing / "poses_bounds.npy", "does not exist", call=lambda: read_llff(str(missing)))


def test_unknown_format(fox: Path) -> None:
    # An unsupported format name on purpose: the error is the point.
    fails(
        ConfigError,
        fox,
        "unknown format 'nerf'",
        "transforms",
        call=lambda: load_scene(str(fox), format="nerf"),  # type: ignore[arg-type]
    )


def test_format_colmap_without_model(fox: Path) -> None:
    fails(SceneFormatError, fox, "--format colmap", "cameras.bin", call=lambda: load_scene(str(fox), format="colmap"))


def test_not_a_scene_file(fox: Path) -> None:
    lic = fox / "LICENSE.txt"
    fails(SceneFormatError, lic, "not a scene file", call=lambda: load_scene(str(lic)))


# --------------------------------------------------------------------------- nothing written on failure


def _cloud(n: int = 5) -> GaussianCloud:
    return GaussianCloud(
        means=torch.zeros(n, 3),
        quats=torch.tensor([[1.0, 0.0, 0.0, 0.0]]).repeat(n, 1),
        log_scales=torch.full((n, 3), -3.0),
        opacity_logits=torch.zeros(n),
        sh=torch.zeros(n, 16, 3),
    )


def _nan_cloud() -> GaussianCloud:
    c = _cloud()
    c.means[2, 1] = float("nan")
    return c


def _zero_quat_cloud() -> GaussianCloud:
    c = _cloud()
    c.quats[4] = 0.0
    return c


def _reshaped_cloud() -> GaussianCloud:
    c = _cloud()
    c.quats = torch.zeros(5, 3)  # fields can be reassigned after construction
    return c


def _empty_cloud() -> GaussianCloud:
    return _cloud().subset(torch.zeros(5, dtype=torch.bool))


@pytest.mark.parametrize(
    "make", [_nan_cloud, _zero_quat_cloud, _reshaped_cloud, _empty_cloud], ids=["nan", "zero-quat", "bad-shape", "empty"]
)
def test_write_ply_of_invalid_cloud_writes_nothing(tmp_path: Path, make) -> None:
    out = tmp_path / "out"
    out.mkdir()
    write_ply(str(out / "good.ply"), _cloud())  # control: a valid cloud is written and reads back
    assert read_ply(str(out / "good.ply")).equal(_cloud())
    before = listing(tmp_path)
    with pytest.raises(ValueError):
        write_ply(str(out / "bad.ply"), make())
    assert listing(tmp_path) == before


def test_failed_load_leaves_the_scene_untouched(head: Path) -> None:
    npy = head / "poses_bounds.npy"
    np.save(npy, np.load(npy)[:, :15])
    before = listing(head)
    with pytest.raises(SceneFormatError):
        load_scene(str(head))
    assert listing(head) == before


# --------------------------------------------------------------------------- CLI


def _bad_ply(tmp: Path) -> tuple[list[str], Path]:
    dog = copy_sample("plush_dog", tmp / "dog")
    ply = dog / DOG_PLY
    ply.write_bytes(ply.read_bytes()[:3000])
    return [str(dog)], ply


def _bad_json(tmp: Path) -> tuple[list[str], Path]:
    d = tmp / "json scene"  # a space in the path must survive
    d.mkdir()
    (d / "transforms.json").write_text('{"frames": [}')
    return [str(d)], d / "transforms.json"


def _no_frames(tmp: Path) -> tuple[list[str], Path]:
    d = tmp / "noframes"
    d.mkdir()
    (d / "transforms.json").write_text('{"w": 10, "h": 10, "frames": []}')
    return [str(d / "transforms.json")], d / "transforms.json"


def _bad_llff(tmp: Path) -> tuple[list[str], Path]:
    d = tmp / "llff"
    (d / "images").mkdir(parents=True)
    np.save(d / "poses_bounds.npy", np.zeros((3, 17)))
    return [str(d)], d / "poses_bounds.npy"


def _fov_camera(tmp: Path) -> tuple[list[str], Path]:
    root = colmap_scene(tmp / "colmap", ["1 FOV 270 480 343.9 343.6 135 240 0.9"])
    return [str(root)], root / "sparse" / "0" / "cameras.txt"


def _corrupt_jpeg(tmp: Path) -> tuple[list[str], Path]:
    fox = copy_sample("fox", tmp / "fox")
    bad = fox / "images" / "0001.jpg"
    bad.write_bytes(b"GIF89a but not really" * 50)
    return [str(fox)], bad


def _missing(tmp: Path) -> tuple[list[str], Path]:
    return [str(tmp / "nowhere")], tmp / "nowhere"


def _empty_dir(tmp: Path) -> tuple[list[str], Path]:
    (tmp / "empty").mkdir()
    return [str(tmp / "empty")], tmp / "empty"


def _unknown_format(tmp: Path) -> tuple[list[str], Path]:
    (tmp / "s").mkdir()
    (tmp / "s" / "transforms.json").write_text("{}")
    return [str(tmp / "s"), "--format", "mesh"], tmp / "s"


CLI_CASES = {
    "ply-truncated": (_bad_ply, "truncated"),
    "json-invalid": (_bad_json, "invalid JSON"),
    "json-no-frames": (_no_frames, "frames"),
    "llff-mismatch": (_bad_llff, "poses but"),
    "colmap-fov": (_fov_camera, "camera model FOV"),
    "jpeg-corrupt": (_corrupt_jpeg, "not a readable image"),
    "missing-path": (_missing, "does not exist"),
    "empty-dir": (_empty_dir, "no scene found"),
    "unknown-format": (_unknown_format, "unknown format"),
}


DEBUG_CASES = ("json-invalid", "colmap-fov")


@dataclass
class CliRun:
    returncode: int
    stdout: str
    stderr: str
    offending: Path
    word: str
    before: dict
    after: dict


#: The cases run as ``trackref3d`` processes (the installed entry point, in a narrow terminal: the
#: error line must not be wrapped); the rest run ``trackref3d.cli.main`` in this process, the same
#: code without the ~2 s import of torch a process pays.
PROCESS_CASES = ("ply-truncated", "debug-json-invalid", "control")


def _run_cli(args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "COLUMNS": "40", "NO_COLOR": "1", "PYTHONWARNINGS": "ignore"}
    return subprocess.run([str(TRACKREF3D), *args], capture_output=True, text=True, cwd=cwd, env=env, timeout=120)


@pytest.fixture(scope="module")
def cli_runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, CliRun]:
    """Every CLI case, each in its own directory: :data:`PROCESS_CASES` as processes, side by side,
    the rest in this process meanwhile."""
    assert TRACKREF3D.exists(), f"no trackref3d executable next to {sys.executable}"
    plan = [(case, ["scene", "info"]) for case in CLI_CASES]
    plan += [(f"debug-{case}", ["--debug", "scene", "info"]) for case in DEBUG_CASES]
    jobs = {}
    for key, prefix in plan:
        build, word = CLI_CASES[key.removeprefix("debug-")]
        tmp = tmp_path_factory.mktemp(f"cli-{key}")
        args, offending = build(tmp)
        jobs[key] = (prefix + args, tmp, offending, word, listing(tmp))
    control = tmp_path_factory.mktemp("cli-control")
    jobs["control"] = (["scene", "info", "--json", str(sample("fox"))], control, Path(), "", {})
    with ThreadPoolExecutor(max_workers=len(PROCESS_CASES)) as pool:
        futures = {key: pool.submit(_run_cli, jobs[key][0], jobs[key][1]) for key in PROCESS_CASES}
        procs = {key: run_in_process(*argv, cwd=tmp) for key, (argv, tmp, *_) in jobs.items() if key not in futures}
        procs |= {key: f.result() for key, f in futures.items()}
    runs = {}
    for key, (_, tmp, offending, word, before) in jobs.items():
        proc = procs[key]
        runs[key] = CliRun(proc.returncode, proc.stdout, proc.stderr, offending, word, before, listing(tmp))
    return runs


@pytest.mark.parametrize("case", list(CLI_CASES))
def test_cli_one_line_error(cli_runs: dict[str, CliRun], case: str) -> None:
    run = cli_runs[case]
    assert run.returncode == 2, (run.returncode, run.stderr)
    assert "Traceback" not in run.stderr
    lines = run.stderr.splitlines()
    assert len(lines) == 1 and lines[0].strip(), f"stderr is not one line: {run.stderr!r}"
    assert lines[0].startswith("error: ")
    assert str(run.offending) in lines[0] and run.word.lower() in lines[0].lower(), lines[0]
    assert run.stdout == ""
    assert run.after == run.before  # a failed run writes nothing


@pytest.mark.parametrize("case", DEBUG_CASES)
def test_cli_debug_shows_traceback(cli_runs: dict[str, CliRun], case: str) -> None:
    run = cli_runs[f"debug-{case}"]
    assert run.returncode == 2, run.stderr
    assert "Traceback (most recent call last)" in run.stderr
    assert "SceneFormatError" in run.stderr
    last = run.stderr.strip().splitlines()[-1]
    assert last.startswith("error: ") and str(run.offending) in last and run.word.lower() in last.lower()


def test_cli_control_good_scene_exits_zero(cli_runs: dict[str, CliRun]) -> None:
    """Control for the CLI tests: the same invocation on a valid capture succeeds quietly."""
    run = cli_runs["control"]
    assert run.returncode == 0, run.stderr
    assert run.stderr == ""
    assert json.loads(run.stdout)["views"] == 50
