"""trackref3d.storage against local paths, ``file://`` URIs and a real S3 HTTP endpoint (moto)."""

from __future__ import annotations

import contextlib
import io
import os
import socket
import time
import uuid

import numpy as np
import pyarrow as pa
import pytest
from PIL import Image

from trackref3d import storage
from trackref3d.errors import FormatError, StorageError

ROOT_KINDS = ["path", "file_uri", pytest.param("s3", marks=pytest.mark.s3)]


@pytest.fixture(params=ROOT_KINDS)
def root(request, tmp_path) -> str:
    """An empty, existing directory-like root: a plain path, a ``file://`` URI, or a bucket."""
    if request.param == "path":
        return str(tmp_path)
    if request.param == "file_uri":
        return "file://" + str(tmp_path)
    return request.getfixturevalue("s3_bucket")


@pytest.fixture(autouse=True)
def _reset_storage_config():
    yield
    storage.configure()


def free_port() -> int:
    """A 127.0.0.1 port nothing listens on (bound once, then released)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def _staging_entries(uri: str) -> list[str]:
    return [n for n in storage.list_dir(uri) if n.startswith(storage.STAGING_PREFIX)]


def _published_anywhere(uri: str) -> list[str]:
    """Every entry directly under ``uri`` (staging leftovers included) that reads as published."""
    if not storage.exists(uri):
        return []
    return [n for n in storage.list_dir(uri) if storage.is_published(storage.join(uri, n))]


# --------------------------------------------------------------------------- round trips


def test_bytes_round_trip_and_overwrite(root):
    uri = storage.join(root, "a", "b.bin")
    data = bytes(range(256)) * 3 + b"\x00\xff"
    storage.write_bytes(uri, data)
    assert storage.read_bytes(uri) == data
    assert storage.size(uri) == len(data)
    storage.write_bytes(uri, b"new")
    assert storage.read_bytes(uri) == b"new"
    assert storage.size(uri) == 3
    # the local write-to-temp-and-rename leaves no temporary file behind
    assert storage.list_dir(storage.join(root, "a")) == ["b.bin"]


def test_empty_bytes_round_trip(root):
    uri = storage.join(root, "empty.bin")
    storage.write_bytes(uri, b"")
    assert storage.is_file(uri)
    assert storage.read_bytes(uri) == b""
    assert storage.size(uri) == 0


def test_text_round_trip(root):
    uri = storage.join(root, "t.txt")
    text = "héllo wörld\n— 三维 ✓\n"
    storage.write_bytes(uri, text.encode("utf-8"))
    assert storage.read_text(uri) == text


def test_json_round_trip(root):
    uri = storage.join(root, "d", "obj.json")
    obj = {"name": "scène", "n": 3, "x": 0.25, "list": [1, [2, 3], None, True], "nested": {"k": "v"}}
    storage.write_json(uri, obj)
    assert storage.read_json(uri) == obj
    storage.write_json(uri, [1, 2], indent=None)
    assert storage.read_bytes(uri) == b"[1, 2]\n"
    assert storage.read_json(uri) == [1, 2]


def test_parquet_round_trip(root):
    uri = storage.join(root, "tracks.parquet")
    table = pa.table(
        {
            "track_id": pa.array([1, 2, 3], pa.int64()),
            "score": pa.array([0.5, 0.25, None], pa.float64()),
            "label": pa.array(["chair", "lamp", "τable"]),
            "frames": pa.array([[0, 1], [], [5, 6, 7]], pa.list_(pa.int32())),
        }
    )
    storage.write_parquet(uri, table)
    back = storage.read_parquet(uri)
    assert isinstance(back, pa.Table)
    assert back.equals(table)
    # anything pyarrow.table accepts
    storage.write_parquet(uri, {"a": [1, 2], "b": ["x", "y"]})
    assert storage.read_parquet(uri).to_pydict() == {"a": [1, 2], "b": ["x", "y"]}


def _rgb(h=24, w=32) -> np.ndarray:
    yy, xx = np.mgrid[0:h, 0:w]
    return np.stack([xx * 255 // (w - 1), yy * 255 // (h - 1), (xx + yy) % 256], axis=-1).astype(np.uint8)


def test_png_rgb_round_trip_exact(root):
    uri = storage.join(root, "img", "rgb.png")
    arr = _rgb()
    storage.write_image(uri, arr)
    back = storage.read_image(uri)
    assert back.dtype == np.uint8 and back.shape == (24, 32, 3)
    np.testing.assert_array_equal(back, arr)
    assert storage.read_image_size(uri) == (32, 24)


def test_png_rgba_round_trip_exact(root):
    uri = storage.join(root, "rgba.png")
    arr = np.concatenate([_rgb(), np.full((24, 32, 1), 128, np.uint8)], axis=-1)
    storage.write_image(uri, arr)
    back = storage.read_image(uri)
    assert back.shape == (24, 32, 4)
    np.testing.assert_array_equal(back, arr)


@pytest.mark.parametrize("ext", [".jpg", ".jpeg"])
def test_jpeg_rgb_round_trip(root, ext):
    uri = storage.join(root, "rgb" + ext)
    arr = _rgb()
    storage.write_image(uri, arr, quality=95)
    assert storage.read_bytes(uri)[:2] == b"\xff\xd8"  # really a JPEG
    back = storage.read_image(uri)
    assert back.dtype == np.uint8 and back.shape == arr.shape
    assert np.abs(back.astype(int) - arr.astype(int)).mean() < 4.0
    assert storage.read_image_size(uri) == (32, 24)


def test_png_uint16_round_trip_exact(root):
    uri = storage.join(root, "depth.png")
    arr = np.array([[0, 1, 255, 256], [1000, 40000, 65534, 65535], [12345, 2, 3, 4]], dtype=np.uint16)
    storage.write_image(uri, arr)
    back = storage.read_image(uri)
    assert back.dtype == np.uint16
    np.testing.assert_array_equal(back, arr)


def test_png_greyscale_uint8_round_trip(root):
    uri = storage.join(root, "grey.png")
    arr = (np.arange(60, dtype=np.uint8) * 4).reshape(6, 10)
    storage.write_image(uri, arr)
    back = storage.read_image(uri)
    assert back.dtype == np.uint8 and back.shape == (6, 10)
    np.testing.assert_array_equal(back, arr)


def test_bool_mask_png_round_trip(root):
    uri = storage.join(root, "mask.png")
    mask = np.zeros((10, 12), dtype=bool)
    mask[2:7, 3:9] = True
    mask[0, 0] = True
    storage.write_image(uri, mask)
    back = storage.read_image(uri)
    assert back.dtype == np.uint8 and back.shape == mask.shape
    assert set(np.unique(back).tolist()) == {0, 255}
    np.testing.assert_array_equal(back > 127, mask)


def test_write_image_rejects_bad_input(root):
    with pytest.raises(StorageError, match="unsupported image extension"):
        storage.write_image(storage.join(root, "x.bmp"), _rgb())
    with pytest.raises(StorageError, match="16-bit"):
        storage.write_image(storage.join(root, "x.jpg"), np.zeros((4, 4), np.uint16))
    with pytest.raises(StorageError, match="dtype float32"):
        storage.write_image(storage.join(root, "x.png"), np.zeros((4, 4), np.float32))
    assert storage.list_dir(root) == []  # nothing half-written


# --------------------------------------------------------------------------- queries


def test_exists_is_dir_is_file(root):
    d = storage.join(root, "d")
    f = storage.join(d, "f.txt")
    missing = storage.join(root, "missing")
    assert not storage.exists(d) and not storage.exists(f)
    storage.write_bytes(f, b"x")
    assert storage.exists(d) and storage.exists(f)
    assert storage.is_dir(d) and not storage.is_file(d)
    assert storage.is_file(f) and not storage.is_dir(f)
    assert not storage.exists(missing)
    assert not storage.is_dir(missing) and not storage.is_file(missing)
    assert storage.is_dir(root)


def test_list_dir(root):
    d = storage.join(root, "d")
    storage.write_bytes(storage.join(d, "x.txt"), b"1")
    storage.write_bytes(storage.join(d, "sub", "y.txt"), b"2")
    storage.write_bytes(storage.join(d, "sub", "deeper", "z.txt"), b"3")
    storage.write_bytes(storage.join(root, "other.txt"), b"4")
    assert storage.list_dir(d) == ["sub", "x.txt"]
    assert storage.list_dir(storage.join(d, "sub")) == ["deeper", "y.txt"]
    assert storage.list_dir(root) == ["d", "other.txt"]
    assert storage.list_dir(d + "/") == ["sub", "x.txt"]
    with pytest.raises(StorageError, match="is a file, expected a directory"):
        storage.list_dir(storage.join(d, "x.txt"))
    with pytest.raises(StorageError, match="does not exist"):
        storage.list_dir(storage.join(root, "nope"))


def test_size(root):
    uri = storage.join(root, "s.bin")
    storage.write_bytes(uri, b"x" * 1234)
    assert storage.size(uri) == 1234


def test_remove(root):
    f = storage.join(root, "keep", "f.txt")
    g = storage.join(root, "keep", "g.txt")
    tree = storage.join(root, "tree")
    storage.write_bytes(f, b"f")
    storage.write_bytes(g, b"g")
    storage.write_bytes(storage.join(tree, "a.txt"), b"a")
    storage.write_bytes(storage.join(tree, "b", "c.txt"), b"c")

    storage.remove(f)
    assert not storage.exists(f)
    assert storage.read_bytes(g) == b"g"  # sibling untouched

    storage.remove(tree, recursive=True)
    assert not storage.exists(tree)
    assert not storage.exists(storage.join(tree, "b", "c.txt"))
    assert storage.list_dir(root) == ["keep"]

    storage.remove(storage.join(root, "never-existed"))  # no error
    storage.remove(storage.join(root, "never-existed"), recursive=True)
    assert storage.list_dir(root) == ["keep"]


def test_read_bytes_of_directory_is_storage_error(root):
    storage.write_bytes(storage.join(root, "d", "f"), b"1")
    with pytest.raises(StorageError, match="is a directory"):
        storage.read_bytes(storage.join(root, "d"))


# --------------------------------------------------------------------------- path helpers


def test_join_parent_basename_normalize(root):
    a = storage.join(root, "a")
    uri = storage.join(root, "a", "b.txt")
    assert uri == storage.join(a, "b.txt")
    assert storage.basename(uri) == "b.txt"
    assert storage.basename(a) == "a"
    assert storage.basename(a + "/") == "a"
    assert storage.parent(uri) == a
    assert storage.normalize(storage.parent(a)) == storage.normalize(root)
    assert storage.normalize(a + "/") == storage.normalize(a)
    # join output is usable: what is written under it is found by listing its parent
    storage.write_bytes(uri, b"1")
    assert storage.list_dir(storage.parent(uri)) == ["b.txt"]


def test_join_parent_uri_forms():
    assert storage.join("s3://b", "x", "y.json") == "s3://b/x/y.json"
    assert storage.join("s3://b/", "x") == "s3://b/x"
    assert storage.join("file:///data/s", "m.json") == "file:///data/s/m.json"
    assert storage.join("/data/s", "m.json") == os.path.join("/data/s", "m.json")
    assert storage.parent("s3://b/x/y.json") == "s3://b/x"
    assert storage.parent("s3://b/x/") == "s3://b"
    assert storage.parent("file:///data/s/m.json") == "file:///data/s"
    assert storage.parent("/data/s/m.json") == "/data/s"
    assert storage.basename("s3://b/x/y.json") == "y.json"
    assert storage.basename("/data/s/") == "s"


def test_normalize_forms(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert storage.normalize("rel/x") == str(tmp_path / "rel" / "x")
    assert storage.normalize("file:///data/s/") == "/data/s"
    assert storage.normalize("file:///data/a/../s") == "/data/s"
    assert storage.normalize("/data/s/") == "/data/s"
    assert storage.normalize("s3://b/k/") == "s3://b/k"
    assert storage.normalize("s3://b/k") == "s3://b/k"
    monkeypatch.setenv("HOME", str(tmp_path))
    assert storage.normalize("~/x") == str(tmp_path / "x")


def test_scheme():
    assert storage.scheme("/a/b") == "file"
    assert storage.scheme("rel") == "file"
    assert storage.scheme("file:///a") == "file"
    assert storage.scheme("s3://b/k") == "s3"
    assert storage.scheme("S3://b/k") == "s3"
    assert storage.scheme("gs://b/k") == "gs"


def test_file_uri_and_plain_path_are_the_same_file(tmp_path):
    storage.write_bytes("file://" + str(tmp_path / "x.bin"), b"via uri")
    assert storage.read_bytes(str(tmp_path / "x.bin")) == b"via uri"
    assert (tmp_path / "x.bin").read_bytes() == b"via uri"
    storage.write_json(str(tmp_path / "y.json"), {"a": 1})
    assert storage.read_json("file://" + str(tmp_path / "y.json")) == {"a": 1}


# --------------------------------------------------------------------------- atomic publish


def test_publish_success_marker_last(root, monkeypatch):
    dest = storage.join(root, "out")
    table = pa.table({"a": [1, 2, 3]})
    marker = {"run": "r1", "n": 3, "ok": True}
    seen_at_marker: dict[str, bool] = {}
    real_write_json = storage.write_json

    def spy_write_json(uri, obj, **kw):
        if storage.basename(uri) == storage.SUCCESS_MARKER:
            # when the marker is written, everything else must already be in place
            seen_at_marker["manifest"] = storage.exists(storage.join(dest, "manifest.json"))
            seen_at_marker["table"] = storage.exists(storage.join(dest, "sub", "t.parquet"))
            seen_at_marker["published_before"] = storage.is_published(dest)
        return real_write_json(uri, obj, **kw)

    monkeypatch.setattr(storage, "write_json", spy_write_json)

    with storage.publish(dest, marker=marker) as stage:
        assert stage.destination.rstrip("/").endswith("out")
        assert storage.basename(stage.uri).startswith(storage.STAGING_PREFIX)
        assert storage.normalize(storage.parent(stage.uri)) == storage.normalize(root)
        real_write_json(stage.path("manifest.json"), {"files": 2})
        storage.write_parquet(stage.path("sub", "t.parquet"), table)
        # nothing visible at the destination while the output is being written
        assert not storage.exists(dest)
        assert not storage.is_published(dest)

    assert seen_at_marker == {"manifest": True, "table": True, "published_before": False}
    assert storage.is_published(dest)
    assert storage.list_dir(dest) == ["_SUCCESS", "manifest.json", "sub"]
    assert storage.read_json(storage.join(dest, "manifest.json")) == {"files": 2}
    assert storage.read_parquet(storage.join(dest, "sub", "t.parquet")).equals(table)
    assert storage.read_json(storage.join(dest, storage.SUCCESS_MARKER)) == marker
    assert _staging_entries(root) == []
    assert storage.list_dir(root) == ["out"]


def test_publish_default_marker_and_empty_output(root):
    dest = storage.join(root, "empty")
    with storage.publish(dest):
        pass
    assert storage.is_published(dest)
    assert storage.read_json(storage.join(dest, storage.SUCCESS_MARKER)) == {}
    assert storage.list_dir(dest) == ["_SUCCESS"]
    assert _staging_entries(root) == []


def test_publish_into_missing_parent(root):
    dest = storage.join(root, "ds", "scenes", "s1")
    with storage.publish(dest) as stage:
        storage.write_bytes(stage.path("a.txt"), b"a")
    assert storage.is_published(dest)
    assert storage.read_bytes(storage.join(dest, "a.txt")) == b"a"
    assert _staging_entries(storage.join(root, "ds", "scenes")) == []


@pytest.mark.parametrize("overwrite", [False, True])
def test_publish_file_uri_writes_nothing_in_cwd(tmp_path, monkeypatch, overwrite):
    """A file:// destination is a local path: no ./file:/... tree may appear in the cwd."""
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    monkeypatch.chdir(cwd)
    dest = "file://" + str(tmp_path / "out")
    with storage.publish(dest) as stage:
        storage.write_bytes(stage.path("a.txt"), b"1")
    with storage.publish(dest, overwrite=overwrite) if overwrite else contextlib.nullcontext() as stage:
        if overwrite:
            storage.write_bytes(stage.path("a.txt"), b"2")
    assert list(cwd.iterdir()) == []
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cwd", "out"]
    assert (tmp_path / "out" / "a.txt").read_bytes() == (b"2" if overwrite else b"1")
    assert (tmp_path / "out" / storage.SUCCESS_MARKER).is_file()


def test_publish_exception_leaves_destination_absent(root):
    dest = storage.join(root, "out")
    with pytest.raises(RuntimeError, match="boom"):
        with storage.publish(dest) as stage:
            storage.write_bytes(stage.path("a.txt"), b"a")
            storage.write_bytes(stage.path("sub", "b.txt"), b"b")
            raise RuntimeError("boom")
    assert not storage.exists(dest)
    assert not storage.is_published(dest)
    assert _staging_entries(root) == []
    assert storage.list_dir(root) == []


def test_publish_exception_leaves_existing_output_unchanged(root):
    dest = storage.join(root, "out")
    with storage.publish(dest, marker={"v": 1}) as stage:
        storage.write_bytes(stage.path("a.txt"), b"v1")
    before = storage.list_dir(dest)

    with pytest.raises(ValueError, match="half way"):
        with storage.publish(dest, overwrite=True, marker={"v": 2}) as stage:
            storage.write_bytes(stage.path("a.txt"), b"v2")
            storage.write_bytes(stage.path("new.txt"), b"v2")
            raise ValueError("half way")

    assert storage.is_published(dest)
    assert storage.list_dir(dest) == before == ["_SUCCESS", "a.txt"]
    assert storage.read_bytes(storage.join(dest, "a.txt")) == b"v1"
    assert storage.read_json(storage.join(dest, storage.SUCCESS_MARKER)) == {"v": 1}
    assert _staging_entries(root) == []


def test_publish_over_published_without_overwrite_raises(root):
    dest = storage.join(root, "out")
    with storage.publish(dest, marker={"v": 1}) as stage:
        storage.write_bytes(stage.path("a.txt"), b"v1")

    body_ran = False
    with pytest.raises(StorageError, match="already published") as excinfo:
        with storage.publish(dest, marker={"v": 2}) as stage:
            body_ran = True
            storage.write_bytes(stage.path("a.txt"), b"v2")
    assert not body_ran
    assert "out" in excinfo.value.where
    assert storage.is_published(dest)
    assert storage.list_dir(dest) == ["_SUCCESS", "a.txt"]
    assert storage.read_bytes(storage.join(dest, "a.txt")) == b"v1"
    assert storage.read_json(storage.join(dest, storage.SUCCESS_MARKER)) == {"v": 1}
    assert _staging_entries(root) == []


def test_publish_detects_concurrent_publisher(root):
    """Another writer publishes the destination while ours is staging: ours must not clobber it."""
    dest = storage.join(root, "out")
    with pytest.raises(StorageError, match="another writer"):
        with storage.publish(dest) as stage:
            storage.write_bytes(stage.path("mine.txt"), b"mine")
            storage.write_bytes(storage.join(dest, "theirs.txt"), b"theirs")
            storage.write_json(storage.join(dest, storage.SUCCESS_MARKER), {"who": "them"})
    assert storage.is_published(dest)
    assert storage.list_dir(dest) == ["_SUCCESS", "theirs.txt"]
    assert storage.read_json(storage.join(dest, storage.SUCCESS_MARKER)) == {"who": "them"}
    assert _staging_entries(root) == []


def test_publish_overwrite_replaces_everything(root):
    dest = storage.join(root, "out")
    with storage.publish(dest, marker={"v": 1}) as stage:
        storage.write_bytes(stage.path("old.txt"), b"old")
        storage.write_bytes(stage.path("common.txt"), b"v1")
        storage.write_bytes(stage.path("olddir", "x.txt"), b"old")

    with storage.publish(dest, overwrite=True, marker={"v": 2}) as stage:
        storage.write_bytes(stage.path("common.txt"), b"v2")
        storage.write_bytes(stage.path("new.txt"), b"new")

    assert storage.is_published(dest)
    assert storage.list_dir(dest) == ["_SUCCESS", "common.txt", "new.txt"]
    assert not storage.exists(storage.join(dest, "old.txt"))
    assert not storage.exists(storage.join(dest, "olddir", "x.txt"))
    assert storage.read_bytes(storage.join(dest, "common.txt")) == b"v2"
    assert storage.read_bytes(storage.join(dest, "new.txt")) == b"new"
    assert storage.read_json(storage.join(dest, storage.SUCCESS_MARKER)) == {"v": 2}
    assert _staging_entries(root) == []
    assert storage.list_dir(root) == ["out"]


def test_publish_replaces_unpublished_leftover(root):
    """An unmarked destination (e.g. left by a crash) is not 'published' and is replaced."""
    dest = storage.join(root, "out")
    storage.write_bytes(storage.join(dest, "stale.txt"), b"stale")
    assert not storage.is_published(dest)
    with storage.publish(dest) as stage:
        storage.write_bytes(stage.path("fresh.txt"), b"fresh")
    assert storage.is_published(dest)
    assert storage.list_dir(dest) == ["_SUCCESS", "fresh.txt"]


class SimulatedCrash(RuntimeError):
    pass


def _caused_by(exc: BaseException | None, kind: type) -> bool:
    while exc is not None:
        if isinstance(exc, kind):
            return True
        exc = exc.__cause__
    return False


def _crash_on_marker(monkeypatch):
    real = storage.write_bytes

    def write_bytes(uri, data):
        if storage.basename(uri) == storage.SUCCESS_MARKER:
            raise SimulatedCrash(f"crash before writing {uri}")
        return real(uri, data)

    monkeypatch.setattr(storage, "write_bytes", write_bytes)


def _crash_mid_move(monkeypatch, root):
    """Fail part-way through moving the staged tree into place."""
    if storage.scheme(root) == "s3":
        fs, _ = storage._filesystem(root)  # the cached instance _commit will use
        real_copy = fs.copy
        calls = []

        def copy(src, dst, *a, **kw):
            calls.append(src)
            if len(calls) == 2:
                raise SimulatedCrash("crash after the first copied object")
            return real_copy(src, dst, *a, **kw)

        monkeypatch.setattr(fs, "copy", copy)
    else:
        real_replace = os.replace

        def replace(src, dst, *a, **kw):
            if os.path.basename(str(src)).startswith(storage.STAGING_PREFIX) and not os.path.basename(str(src)).startswith(
                storage.STAGING_PREFIX + "old-"
            ):
                raise SimulatedCrash(f"crash moving {src}")
            return real_replace(src, dst, *a, **kw)

        monkeypatch.setattr(storage.os, "replace", replace)


@pytest.mark.parametrize("overwrite", [False, True], ids=["fresh", "overwrite"])
@pytest.mark.parametrize("crash_at", ["marker", "move"])
def test_publish_crash_during_commit_leaves_nothing_published(root, monkeypatch, crash_at, overwrite):
    dest = storage.join(root, "out")
    if overwrite:
        with storage.publish(dest, marker={"v": 1}) as stage:
            storage.write_bytes(stage.path("a.txt"), b"v1")
        assert storage.is_published(dest)

    with monkeypatch.context() as mp:
        with pytest.raises(Exception) as excinfo:
            with storage.publish(dest, overwrite=overwrite, marker={"v": 2}) as stage:
                storage.write_bytes(stage.path("a.txt"), b"v2")
                storage.write_bytes(stage.path("b.txt"), b"v2")
                storage.write_bytes(stage.path("c.txt"), b"v2")
                # the crash is armed only for the commit, not for the staged writes
                if crash_at == "marker":
                    _crash_on_marker(mp)
                else:
                    _crash_mid_move(mp, root)
    # the crash surfaces, raw or as the StorageError of the failed backend call
    assert _caused_by(excinfo.value, SimulatedCrash), repr(excinfo.value)

    assert not storage.is_published(dest)
    assert _published_anywhere(root) == []

    # a later publish (no overwrite needed: nothing is published) recovers cleanly
    with storage.publish(dest, marker={"v": 3}) as stage:
        storage.write_bytes(stage.path("a.txt"), b"v3")
    assert storage.is_published(dest)
    assert storage.list_dir(dest) == ["_SUCCESS", "a.txt"]
    assert storage.read_bytes(storage.join(dest, "a.txt")) == b"v3"
    assert storage.read_json(storage.join(dest, storage.SUCCESS_MARKER)) == {"v": 3}


def test_publish_crash_via_commit_monkeypatch(root, monkeypatch):
    """_commit dies after putting part of the output in place but before the marker."""

    def partial_commit(stage, *, overwrite, marker):
        storage.write_bytes(storage.join(stage.destination, "part.txt"), storage.read_bytes(stage.path("part.txt")))
        raise SimulatedCrash("commit died")

    monkeypatch.setattr(storage, "_commit", partial_commit)
    dest = storage.join(root, "out")
    with pytest.raises(SimulatedCrash):
        with storage.publish(dest) as stage:
            storage.write_bytes(stage.path("part.txt"), b"p")
            storage.write_bytes(stage.path("rest.txt"), b"r")
    assert storage.exists(storage.join(dest, "part.txt"))  # the crash really happened midway
    assert not storage.is_published(dest)
    assert _published_anywhere(root) == []
    assert _staging_entries(root) == []  # the failed commit cleaned its staging up


# --------------------------------------------------------------------------- errors


@pytest.mark.parametrize(
    "reader",
    [
        storage.read_bytes,
        storage.read_text,
        storage.read_json,
        storage.read_parquet,
        storage.read_image,
        storage.read_image_size,
        storage.size,
    ],
    ids=lambda f: f.__name__,
)
def test_read_missing_raises_storage_error(root, reader):
    uri = storage.join(root, "no", "such-file.json")
    with pytest.raises(StorageError) as excinfo:
        reader(uri)
    err = excinfo.value
    assert err.where == uri
    assert uri in str(err)
    assert "does not exist" in err.problem
    # the bucket exists (and its name contains "bucket"): only the key is missing
    assert "bucket" not in err.problem


@pytest.mark.parametrize("uri", ["ftp://x/y", "gs://some-bucket/key.json", "http://127.0.0.1/x"])
def test_unknown_scheme_raises_storage_error(uri):
    for call in (
        lambda: storage.read_bytes(uri),
        lambda: storage.exists(uri),
        lambda: storage.list_dir(uri),
        lambda: storage.write_bytes(uri, b"x"),
        lambda: storage.is_published(uri),
    ):
        with pytest.raises(StorageError, match="unknown storage scheme") as excinfo:
            call()
        assert excinfo.value.where.startswith(uri)  # is_published names the marker under uri
    with pytest.raises(StorageError, match="unknown storage scheme"):
        with storage.publish(uri):
            pass


@pytest.mark.s3
def test_missing_bucket_raises_storage_error(s3_server):
    bucket = f"s3://no-such-bucket-{uuid.uuid4().hex[:12]}"
    uri = f"{bucket}/k.json"
    with pytest.raises(StorageError, match="bucket does not exist") as excinfo:
        storage.read_bytes(uri)
    assert excinfo.value.where == uri
    with pytest.raises(StorageError, match="does not exist"):
        storage.read_json(uri)
    with pytest.raises(StorageError, match="does not exist"):
        storage.list_dir(bucket)
    with pytest.raises(StorageError) as excinfo:
        storage.write_bytes(uri, b"x")
    assert excinfo.value.where == uri
    assert not storage.exists(uri)


def _assert_unreachable(call, uri):
    start = time.monotonic()
    with pytest.raises(StorageError) as excinfo:
        call()
    elapsed = time.monotonic() - start
    assert elapsed < 30, f"took {elapsed:.1f} s to give up"
    assert excinfo.value.where == uri
    assert "cannot reach the S3 endpoint" in excinfo.value.problem
    return excinfo.value


def test_unreachable_endpoint_fails_fast(monkeypatch):
    monkeypatch.setenv("AWS_ACCESS_KEY_ID", "testing")
    monkeypatch.setenv("AWS_SECRET_ACCESS_KEY", "testing")
    monkeypatch.setenv("AWS_DEFAULT_REGION", "us-east-1")
    dead = f"http://127.0.0.1:{free_port()}"
    storage.configure(s3_endpoint_url=dead)
    try:
        assert storage.s3_endpoint_url() == dead
        err = _assert_unreachable(lambda: storage.list_dir("s3://somebucket"), "s3://somebucket")
        assert dead in err.problem
        _assert_unreachable(lambda: storage.read_bytes("s3://somebucket/k"), "s3://somebucket/k")
    finally:
        storage.configure()
    assert storage._config == {}


@pytest.mark.s3
def test_endpoint_switch_gets_new_filesystem(s3_bucket, s3_server):
    """s3fs caches instances: a changed endpoint must not reuse the old one (and back again)."""
    uri = storage.join(s3_bucket, "k.txt")
    storage.write_bytes(uri, b"here")
    fs_good, _ = storage._filesystem(uri)
    assert storage.s3_endpoint_url() == s3_server

    dead = f"http://127.0.0.1:{free_port()}"
    storage.configure(s3_endpoint_url=dead)
    try:
        fs_dead, _ = storage._filesystem(uri)
        assert fs_dead is not fs_good
        _assert_unreachable(lambda: storage.read_bytes(uri), uri)
    finally:
        storage.configure()

    assert storage.s3_endpoint_url() == s3_server
    assert storage._filesystem(uri)[0] is fs_good
    assert storage.read_bytes(uri) == b"here"


def test_invalid_json_raises_format_error_with_position(root):
    uri = storage.join(root, "bad.json")
    storage.write_bytes(uri, b'{"a": 1,\n  "b": }\n')
    with pytest.raises(FormatError) as excinfo:
        storage.read_json(uri)
    err = excinfo.value
    assert not isinstance(err, StorageError)
    assert err.where == uri
    assert "line 2, column 8" in err.problem


def test_non_utf8_text_raises_format_error(root):
    uri = storage.join(root, "latin1.txt")
    storage.write_bytes(uri, "café".encode("latin-1"))
    with pytest.raises(FormatError, match="not UTF-8") as excinfo:
        storage.read_text(uri)
    assert excinfo.value.where == uri


def _jpeg_bytes() -> bytes:
    rng = np.random.default_rng(0)
    sink = io.BytesIO()
    Image.fromarray(rng.integers(0, 256, (64, 64, 3), dtype=np.uint8)).save(sink, format="JPEG", quality=90)
    return sink.getvalue()


def test_truncated_jpeg_raises_format_error(root):
    data = _jpeg_bytes()
    uri = storage.join(root, "cut.jpg")
    storage.write_bytes(uri, data[: len(data) // 2])
    # the header is intact, so only the full decode notices
    assert storage.read_image_size(uri) == (64, 64)
    with pytest.raises(FormatError, match="corrupt or unreadable image") as excinfo:
        storage.read_image(uri)
    assert excinfo.value.where == uri


def test_garbage_image_raises_format_error(root):
    uri = storage.join(root, "garbage.jpg")
    storage.write_bytes(uri, b"\xff\xd8\xff" + b"not really a jpeg" * 10)
    with pytest.raises(FormatError):
        storage.read_image(uri)
    text_uri = storage.join(root, "text.png")
    storage.write_bytes(text_uri, b"hello, I am text")
    with pytest.raises(FormatError, match="not a readable image"):
        storage.read_image_size(text_uri)
    with pytest.raises(FormatError, match="corrupt or unreadable image"):
        storage.read_image(text_uri)


def test_bad_parquet_raises_format_error(root):
    garbage = storage.join(root, "garbage.parquet")
    storage.write_bytes(garbage, b"PAR1 this is not parquet at all" * 4)
    with pytest.raises(FormatError, match="not a readable Parquet file") as excinfo:
        storage.read_parquet(garbage)
    assert excinfo.value.where == garbage

    good = storage.join(root, "good.parquet")
    storage.write_parquet(good, pa.table({"a": list(range(100))}))
    data = storage.read_bytes(good)
    cut = storage.join(root, "cut.parquet")
    storage.write_bytes(cut, data[: len(data) // 2])
    with pytest.raises(FormatError, match="not a readable Parquet file"):
        storage.read_parquet(cut)
