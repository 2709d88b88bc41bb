"""The main job end to end (``trackref3d demo``) on a small scene: every stage runs and the report
holds what it promises. Quality is measured by benchmarks/field_bench.py, not here."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import pytest

from trackref3d import storage
from trackref3d.cli import main
from trackref3d.demo import DemoConfig, run_demo

SMALL = DemoConfig(seed=1, objects=3, views=16, width=96, height=72, epochs=1)


@pytest.fixture(scope="module", autouse=True)
def _one_torch_thread():
    """The demo's steps in this process (scene rendering, in-process labelling, training, evaluation)
    on one torch thread, as its Ray actors run: on a busy 2-core machine, OpenMP threads waiting for
    each other make two threads many times slower than one."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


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
    # the lexicon is on in the demo: every described track's WordNet sense is in the tracks table
    assert "sense (WordNet)" in md and re.search(r"\b[a-z_]+\.n\.\d\d; synonyms ", md)


def test_cli_reruns_into_the_same_folder(demo, tmp_path, capsys):
    """``trackref3d demo`` into a folder that holds a finished demo: a refused run leaves it alone; a
    run that goes through replaces every output (here a smaller scene, labelled in-process to spare
    a second Ray start: the outputs and their publishing are the same)."""
    from trackref3d.dataset import read_dataset
    from trackref3d.scene import load_scene

    first, result, _ = demo
    out = tmp_path / "out"
    shutil.copytree(first, out)  # a copy: the module's other tests read the first run's outputs
    args = ["demo", "--out", str(out), "--seed", "1", "--objects", "3", "--size", "96x72", "--epochs", "1"]
    with pytest.raises(SystemExit) as exc:
        main([*args, "--views", "16", "--profile", "noisy"])
    assert exc.value.code == 2
    assert "unknown noise profile 'noisy'" in capsys.readouterr().err
    assert storage.is_published(str(out / "report"))  # a refused run leaves the earlier one alone

    scene, dataset = (out / Path(uri).relative_to(first) for uri in (result.scene_uri, result.dataset_uri))
    assert len(load_scene(str(scene)).views) == SMALL.views
    stale = [folder / "stale.txt" for folder in (scene, dataset, out / "eval", out / "report")]
    for path in stale:
        path.write_text("left by the first run")
    field = out / Path(result.field_uri).relative_to(first)
    field_mtime = field.stat().st_mtime_ns
    with pytest.raises(SystemExit) as exc:
        main([*args, "--views", "8", "--in-process"])
    assert exc.value.code in (0, None), capsys.readouterr().err
    assert "report: " in capsys.readouterr().out
    for uri in (scene, dataset, out / "eval", out / "report"):
        assert storage.is_published(str(uri)), uri
    assert not any(path.exists() for path in stale)  # each output replaced as a whole
    assert len(load_scene(str(scene)).views) == 8 and len(read_dataset(str(dataset)).views) == 8
    assert field.stat().st_mtime_ns > field_mtime  # trained afresh


def test_eval_cli_scores_the_trained_field(demo, tmp_path, capsys):
    _, result, _ = demo
    out = tmp_path / "report"
    with pytest.raises(SystemExit) as exc:
        main(["eval", "--field", result.field_uri, "--scene", result.scene_uri, "--out", str(out), "--json"])
    assert exc.value.code in (0, None)
    summary = json.loads((out / "report.json").read_text())["summary"]
    # the same field, views and queries as the demo's own evaluation
    assert summary["all"]["miou"] == pytest.approx(result.miou["all"])
