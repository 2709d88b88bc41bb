"""``trackref3d detect`` on a three-view cut of the fox capture: as a user runs it (a subprocess) with
model backends, and through ``trackref3d.cli.main`` in this process for the rest (refusals, precomputed
detections), which pays no import of torch per run."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from cli_runner import run_main

from trackref3d.perception.records import from_table

from perception_models import build_florence2, build_sam2
from sample_data import sample

CLI = Path(sys.executable).with_name("trackref3d")


def run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([str(CLI), *args], capture_output=True, text=True, timeout=300)


@pytest.fixture(scope="module")
def small_fox(tmp_path_factory) -> Path:
    src = sample("fox")
    dst = tmp_path_factory.mktemp("fox3")
    meta = json.loads((src / "transforms.json").read_text())
    meta["frames"] = meta["frames"][:3]
    (dst / "images").mkdir()
    for f in meta["frames"]:
        shutil.copyfile(src / f["file_path"], dst / f["file_path"])
    (dst / "transforms.json").write_text(json.dumps(meta))
    return dst


def test_detect_with_florence2_and_sam2(tmp_path, tmp_path_factory, small_fox, capsys):
    base = tmp_path_factory.getbasetemp() / "models"
    florence, sam = build_florence2(base / "florence2", seed=1), build_sam2(base / "sam2")
    out = tmp_path / "out" / "detections.parquet"
    args = [
        "detect",
        "--scene",
        str(small_fox),
        "--detector",
        f"florence2:{florence}?max_new_tokens=40",
        "--segmenter",
        f"sam2:{sam}",
    ]
    r = run(*args, "--out", str(out), "--batch-size", "2", "--device", "cpu")
    assert r.returncode == 0, r.stderr
    assert "wrote" in r.stderr and "in 3 views" in r.stderr and "\x1b[" not in r.stderr  # no progress bar off a terminal
    table = pq.read_table(out)
    assert table.column_names == ["view_id", "det_id", "label", "score", "x1", "y1", "x2", "y2", "rle_counts", "height", "width"]
    views = from_table(table, str(out))
    assert list(views) == ["0001", "0002", "0003"]
    assert table.num_rows == sum(len(v) for v in views.values()) > 0
    for v in views.values():
        assert v.image_size == (480, 270) and v.masks is not None and len(v.masks) == len(v)
    assert sorted(p.name for p in out.parent.iterdir()) == ["detections.parquet"]  # no temp files left
    # An existing output is kept unless --overwrite.
    code, text = run_main(capsys, *args, "--out", str(out))
    assert code == 2 and text.count("error:") == 1 and "--overwrite" in text


def test_detect_with_precomputed_keeps_their_masks(tmp_path, small_fox, capsys):
    from trackref3d import storage
    from trackref3d.perception import to_table
    from trackref3d.perception.records import ViewDetections

    mask = np.zeros((1, 480, 270), bool)
    mask[0, 2:40, 1:30] = True
    dets = [
        ViewDetections("0001", (480, 270), [[1, 2, 30, 40]], ["fox"], [0.5]).with_masks(mask),
        ViewDetections.empty("0002", (480, 270)),
        ViewDetections.empty("0003", (480, 270)),
    ]
    src = tmp_path / "theirs.parquet"
    storage.write_parquet(str(src), to_table(dets))
    out = tmp_path / "ours.parquet"
    code, text = run_main(capsys, "detect", "--scene", str(small_fox), "--detector", f"precomputed:{src}", "--out", str(out))
    assert code == 0, text
    back = from_table(pq.read_table(out), str(out))
    assert [back[d.view_id] == d for d in dets] == [True, True, True]


def test_detect_errors_are_one_line(tmp_path, small_fox, capsys):
    scene = ["detect", "--scene", str(small_fox)]
    code, text = run_main(capsys, *scene, "--detector", "yolo:/x", "--out", str(tmp_path / "o.parquet"))
    assert code == 2 and text.strip().count("\n") == 0
    assert "unknown detector 'yolo'" in text and "florence2" in text
    code, text = run_main(capsys, *scene, "--detector", f"florence2:{tmp_path}", "--out", str(tmp_path / "o.parquet"))
    assert code == 2 and "no config.json" in text and "Traceback" not in text
    code, text = run_main(capsys, *scene, "--detector", "precomputed:/x.json", "--out", str(tmp_path / "o.csv"))
    assert code == 2 and ".parquet" in text
