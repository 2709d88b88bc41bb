"""The main job end to end (``trackref3d demo``) on a small scene: every stage runs and the report
holds what it promises. Quality is measured by benchmarks/field_bench.py, not here."""

from __future__ import annotations

import json
import re

import pytest

from trackref3d import storage
from trackref3d.cli import main
from trackref3d.demo import DemoConfig, run_demo

SMALL = DemoConfig(seed=1, objects=3, views=16, width=96, height=72, epochs=1)


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo") / "out"
    stages = []
    result = run_demo(str(out), SMALL, progress=lambda stage, done, total: stages.append(stage))
    return out, result, stages


def test_every_stage_runs_and_publishes(demo):
    out, result, stages = demo
    for stage in ("scene", "label", "train", "queries", "eval"):
        assert stage in stages
    for uri in (result.scene_uri, result.dataset_uri, result.eval_uri, str(out / "report")):
        assert storage.is_published(uri), uri
    assert storage.exists(result.field_uri)
    assert set(result.miou) >= {"all", "category", "description", "paraphrase"}
    assert all(v is None or 0.0 <= v <= 1.0 for v in result.miou.values())
    assert result.timings["total"] >= result.timings["train"] > 0


def test_report_holds_tracks_queries_and_miou(demo):
    out, result, _ = demo
    html = (out / "report" / "report.html").read_text()
    md = (out / "report" / "report.md").read_text()
    ds_tracks = json.loads((out / "eval" / "report.json").read_text())
    assert ds_tracks["protocol"] == "referring"
    for section in ("mIoU on the test views", "Example queries", "Tracks (least certain first)"):
        assert section in html and section in md
    images = re.findall(r'<img src="([^"]+)"', html)
    assert any(i.startswith("queries/") for i in images) and any(i.startswith("tracks/") for i in images)
    for name in images:
        assert (out / "report" / name).is_file(), name
    # the overall mIoU printed in the report is the evaluation's
    assert f"{result.miou['all']:.3f}" in md


def test_cli_reruns_into_the_same_folder(demo, capsys):
    out, _, _ = demo
    with pytest.raises(SystemExit) as exc:
        main(["demo", "--out", str(out), "--seed", "1", "--objects", "3", "--views", "16", "--size", "96x72", "--epochs", "1",
              "--profile", "noisy"])  # fmt: skip
    assert exc.value.code == 2
    assert "unknown noise profile 'noisy'" in capsys.readouterr().err
    assert storage.is_published(str(out / "report"))  # a refused run leaves the earlier one alone


def test_eval_cli_scores_the_trained_field(demo, tmp_path, capsys):
    _, result, _ = demo
    out = tmp_path / "report"
    with pytest.raises(SystemExit) as exc:
        main(["eval", "--field", result.field_uri, "--scene", result.scene_uri, "--out", str(out), "--json"])
    assert exc.value.code in (0, None)
    summary = json.loads((out / "report.json").read_text())["summary"]
    # the same field, views and queries as the demo's own evaluation
    assert summary["all"]["miou"] == pytest.approx(result.miou["all"])
