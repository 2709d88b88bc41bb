"""Scenes read straight from S3 (a real HTTP endpoint: moto_server on 127.0.0.1)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from cli_runner import run_in_process

from trackref3d import StorageError, storage
from trackref3d.scene import load_scene
from trackref3d.scene.summary import summarize

from sample_data import DATA

pytestmark = pytest.mark.s3


def upload(local: Path, uri: str) -> None:
    for path in sorted(local.rglob("*")):
        if path.is_file():
            storage.write_bytes(storage.join(uri, *path.relative_to(local).parts), path.read_bytes())


def test_fox_and_dog_load_from_s3_like_from_disk(s3_bucket):
    for name in ("fox", "plush_dog"):
        upload(DATA / name, f"{s3_bucket}/captures/{name}")
    fox = load_scene(f"{s3_bucket}/captures/fox")
    local = load_scene(DATA / "fox")
    assert fox.source_format == "transforms" and len(fox.views) == 50
    assert fox.views[0].image_uri == f"{s3_bucket}/captures/fox/images/0001.jpg"
    for a, b in zip(fox.cameras, local.cameras):
        assert np.array_equal(a.world_to_camera, b.world_to_camera)
    assert np.array_equal(fox.load_image(7), local.load_image(7))
    assert fox.content_hash() == local.content_hash()
    assert summarize(fox)["views_with_images"] == 50

    dog = load_scene(f"{s3_bucket}/captures/plush_dog")
    assert dog.gaussians.equal(load_scene(DATA / "plush_dog").gaussians)


def test_cli_scene_info_on_s3(s3_bucket):
    upload(DATA / "ethiopian_head", f"{s3_bucket}/eh")
    cli = Path(sys.executable).with_name("trackref3d")
    r = subprocess.run([str(cli), "scene", "info", f"{s3_bucket}/eh", "--json"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    assert s["views"] == 66 and s["views_with_masks"] == 66 and s["format"] == "llff"


def test_missing_bucket_is_a_storage_error(s3_server):
    with pytest.raises(StorageError, match="s3://no-such-bucket-trackref3d/scene"):
        load_scene("s3://no-such-bucket-trackref3d/scene")
    r = run_in_process("scene", "info", "s3://no-such-bucket-trackref3d/scene")
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "no-such-bucket-trackref3d" in r.stderr
    assert "Traceback" not in r.stderr
