"""``trackref3d scene info`` on the shared captures: once as a user runs it (a subprocess), the rest
through ``trackref3d.cli.main`` in this process (the same code, without a process's import of torch)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from cli_runner import run_in_process

from sample_data import DATA, copy_sample

CLI = Path(sys.executable).with_name("trackref3d")


def process(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([str(CLI), *args], capture_output=True, text=True, timeout=120)


run = run_in_process


@pytest.fixture(scope="module")
def infos() -> dict[str, dict]:
    out = {}
    for name in ("fox", "ethiopian_head", "plush_dog"):
        runner = process if name == "fox" else run
        r = runner("scene", "info", str(DATA / name), "--json")
        assert r.returncode == 0, r.stderr
        out[name] = json.loads(r.stdout)
    return out


def test_fox_json(infos):
    s = infos["fox"]
    assert s["format"] == "transforms" and s["views"] == 50 and s["views_with_images"] == 50
    assert s["resolutions"] == [{"width": 270, "height": 480, "views": 50}]
    assert s["camera_models"] == {"OPENCV": 50}
    assert s["capture"]["min_cos_axis_to_look_at"] > 0.95
    assert "gaussians" not in s and s["warnings"] == []


def test_ethiopian_head_json(infos):
    s = infos["ethiopian_head"]
    assert s["format"] == "llff" and s["views"] == 66 and s["views_with_masks"] == 66
    assert s["resolutions"] == [{"width": 500, "height": 500, "views": 66}]
    assert s["camera_models"] == {"PINHOLE": 66}
    lo, hi = s["capture"]["distance_to_look_at"]
    assert 4.0 < lo < hi < 4.5


def test_plush_dog_json(infos):
    s = infos["plush_dog"]
    g = s["gaussians"]
    assert g["count"] == 15105 and g["sh_degree"] == 3
    assert g["bounds_min"][0] == pytest.approx(-0.136, abs=1e-3)
    assert g["bounds_max"][1] == pytest.approx(0.213, abs=1e-3)
    assert s["views"] == 0 and s["unposed_cameras"] == 1
    assert s["resolutions"] == [{"width": 3000, "height": 2000, "views": 1}]
    assert any("no images" in w for w in s["warnings"])


def test_text_output_is_readable():
    r = run("scene", "info", str(DATA / "plush_dog"))
    assert r.returncode == 0, r.stderr
    assert "15,105, SH degree 3" in r.stdout
    assert "PINHOLE" in r.stdout and "3000x2000" in r.stdout
    assert "warning:" in r.stdout
    r = run("scene", "info", str(DATA / "fox"))
    assert r.returncode == 0 and "50" in r.stdout and "270x480" in r.stdout and "OPENCV" in r.stdout


def test_missing_images_are_warnings(tmp_path):
    copy_sample("fox", tmp_path / "fox")
    for name in ("0001.jpg", "0002.jpg"):
        (tmp_path / "fox" / "images" / name).unlink()
    r = run("scene", "info", str(tmp_path / "fox"), "--json")
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    assert s["views"] == 50 and s["views_with_images"] == 48
    assert any("2 of 50 listed images are missing" in w for w in s["warnings"])


def test_version_and_help():
    r = run("--version")
    assert r.returncode == 0 and r.stdout.startswith("trackref3d ")
    r = run("scene", "info", "--help")
    assert r.returncode == 0 and "--json" in r.stdout


def test_comma_list_joins_option_values():
    from trackref3d.cli._ui import comma_list

    assert comma_list("0001, 0002", None, " ,0005,") == ["0001", "0002", "0005"]
    assert comma_list() == [] and comma_list("") == []
