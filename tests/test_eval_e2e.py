"""End to end on a small generated SynthRef scene: the rendering ceiling, reports, ``trackref3d eval``."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from trackref3d import storage
from trackref3d.cli import eval as cli_eval
from trackref3d.cli import main
from trackref3d.errors import StorageError
from trackref3d.eval import (
    DEFAULT_GROUPS,
    GaussianLabelPredictor,
    evaluate,
    evaluate_closed_set,
    synthref_closed_set,
    synthref_queries,
    write_report,
)
from trackref3d.synth import load_synthref
from trackref3d.synth.generate import SceneParams, make_scene


@pytest.fixture(scope="module")
def scene_uri(tmp_path_factory) -> str:
    out = str(tmp_path_factory.mktemp("synth") / "s0")
    make_scene(out, SceneParams(seed=0, objects=4, views=8, width=64, height=48, test_every=4))  # ~6 s
    return out


@pytest.fixture(scope="module")
def synth(scene_uri):
    return load_synthref(scene_uri)


@pytest.fixture(scope="module")
def ceiling(synth):
    return GaussianLabelPredictor.from_synthref(synth)


@pytest.fixture(scope="module")
def evaluation(synth, ceiling):
    return evaluate(ceiling, synthref_queries(synth), views=synth.split["test"], instances=synth.instance_map, keep_masks=True)


def test_default_query_set(synth):
    qs = synthref_queries(synth)
    assert [g for g in DEFAULT_GROUPS if any(q.group == g for q in qs)] == list(DEFAULT_GROUPS)
    for cat in {o.category for o in synth.objects}:
        (q,) = [q for q in qs if q.group == "category" and q.text == cat]
        assert q.objects == tuple(o.id for o in synth.objects if o.category == cat)  # every instance
    texts = {(q.group, q.text) for q in qs}
    for o in synth.objects:
        assert {("description", t) for t in o.descriptions} <= texts
        assert {("paraphrase", t) for t in o.paraphrases} <= texts
    assert len({q.id for q in qs}) == len(qs)
    assert [q.group for q in synthref_queries(synth, ["paraphrase"])] == ["paraphrase"] * sum(
        len(o.paraphrases) for o in synth.objects
    )


def test_ceiling_end_to_end(synth, ceiling, evaluation):
    ev = evaluation
    assert ev.views == synth.split["test"] == ["0003", "0007"]
    # SynthRef's instance maps are defined by the same rule (an object owns a pixel where its
    # Gaussians' blend weight is >= 0.5), so the ceiling is 1 up to float rounding.
    for g in DEFAULT_GROUPS:
        assert ev.miou(g) >= 0.99, g
    # Capping the contribution lists at one Gaussian per pixel loses weight: a lower ceiling.
    capped = GaussianLabelPredictor.from_synthref(synth, k=1)
    ev1 = evaluate(capped, synthref_queries(synth, ["description"]), views=["0003"], instances=synth.instance_map)
    assert ev1.miou() < ev.miou("description") - 0.02
    # A predictor that answers every text with the wrong object scores about 0.
    ids = [o.id for o in synth.objects]
    wrong = {t: [ids[(ids.index(v[0]) + 1) % len(ids)]] for t, v in ceiling.vocabulary.items() if len(v) == 1}
    liar = GaussianLabelPredictor(synth.scene, synth.gaussian_object_ids(), wrong)
    qs = [q for q in synthref_queries(synth, ["description", "paraphrase"]) if q.text in wrong]
    bad = evaluate(liar, qs, views=synth.split["test"], instances=synth.instance_map)
    assert bad.miou() < 0.02


def test_ceiling_closed_set(synth, ceiling):
    classes, truth = synthref_closed_set(synth)
    assert classes == list(dict.fromkeys(o.category for o in synth.objects)) and list(truth) == synth.split["test"]
    ev = evaluate_closed_set(ceiling, classes, truth)
    assert ev.protocol == "3d-ovs" and len(ev.pairs) == len(classes) * 2 and ev.miou() >= 0.99


def test_report_files(synth, evaluation, tmp_path):
    out = write_report(evaluation, str(tmp_path / "rep"), load_image=synth.scene.load_image, overlays=8)
    assert storage.is_published(out)
    rep = json.loads((tmp_path / "rep" / "report.json").read_text())
    assert rep["format"] == "trackref3d.eval" and rep["protocol"] == "referring"
    assert rep["summary"]["all"]["miou"] == pytest.approx(evaluation.miou())
    assert rep["summary"]["groups"]["paraphrase"]["miou"] == pytest.approx(evaluation.miou("paraphrase"))
    assert len(rep["pairs"]) == len(evaluation.pairs) and rep["predictor"]["kind"] == "oracle"
    md = (tmp_path / "rep" / "report.md").read_text()
    assert "| description |" in md and "## By category" in md and "(overlays/0003.png)" in md
    grid = storage.read_image(str(tmp_path / "rep" / "overlays" / "0003.png"))
    assert grid.ndim == 3 and grid.shape[1] >= 6 * 160  # 8 tiles: 6 columns of 160-px tiles
    with pytest.raises(StorageError, match="already published"):
        write_report(evaluation, out, overlays=0)


def test_nothing_is_half_written(synth, evaluation, tmp_path):
    calls = []

    def flaky(view_id):
        calls.append(view_id)
        if len(calls) == 2:
            raise OSError("disk on fire")
        return synth.scene.load_image(view_id)

    with pytest.raises(OSError, match="disk on fire"):
        write_report(evaluation, str(tmp_path / "rep"), load_image=flaky)
    assert os.listdir(tmp_path) == []  # neither the report nor its staging folder
    write_report(evaluation, str(tmp_path / "rep"), overlays=0)
    before = (tmp_path / "rep" / "report.json").read_bytes()
    calls.clear()
    with pytest.raises(OSError):
        write_report(evaluation, str(tmp_path / "rep"), load_image=flaky, overwrite=True)
    assert sorted(os.listdir(tmp_path)) == ["rep"] and (tmp_path / "rep" / "report.json").read_bytes() == before
    assert storage.is_published(str(tmp_path / "rep"))


def cli(capsys, *args: str) -> tuple[int, str, str]:
    with pytest.raises(SystemExit) as info:
        main(list(args))
    captured = capsys.readouterr()
    code = info.value.code
    assert isinstance(code, int), f"exit code {code!r}"
    return code, captured.out, captured.err


def test_cli_oracle(scene_uri, evaluation, tmp_path, capsys):
    code, out, err = cli(capsys, "eval", "--oracle", "--scene", scene_uri, "--out", str(tmp_path / "r"), "--json")
    assert code == 0, err
    s = json.loads(out)
    assert s["summary"]["all"]["miou"] == pytest.approx(evaluation.miou()) and s["views"] == ["0003", "0007"]
    assert "rendering ceiling" in s["predictor"]["label"] and "wrote" in err
    assert storage.is_published(str(tmp_path / "r")) and (tmp_path / "r" / "overlays" / "0007.png").exists()
    code, out, err = cli(capsys, "eval", "--oracle", "--scene", scene_uri, "--views", "0007", "--groups", "category")
    assert code == 0 and "rendering ceiling" in out and "category" in out and "paraphrase" not in out
    code, out, err = cli(capsys, "eval", "--oracle", "--scene", scene_uri, "--protocol", "3d-ovs", "--json")
    s = json.loads(out)
    assert code == 0 and s["protocol"] == "3d-ovs" and s["background_threshold"] == 0.5
    assert set(s["summary"]["groups"]) == {"class"} and s["summary"]["all"]["miou"] >= 0.99


def test_cli_field_goes_through_the_loader(scene_uri, synth, tmp_path, capsys, monkeypatch):
    seen = []

    def fake_loader(field_uri, scene_uri=None, device=None, **options):
        seen.append((field_uri, scene_uri, device, options))
        return GaussianLabelPredictor.from_synthref(synth)  # stands in for a trained field

    monkeypatch.setattr(cli_eval, "load_field_predictor", fake_loader)
    qfile = tmp_path / "q.json"
    qfile.write_text(json.dumps({"queries": [{"text": "the leftmost thing", "objects": [1]}]}))
    code, out, err = cli(capsys, "eval", "--field", "f.ckpt", "--scene", scene_uri, "--queries", str(qfile), "--json")
    # the stand-in does not know the user's first text: a clear error, not a wrong score
    assert code == 2 and "no ground-truth target for 'the leftmost thing'" in err
    assert seen == [("f.ckpt", scene_uri, None, {"nearest_text": True, "calibration": None})]
    qfile.write_text(json.dumps([{"text": o.descriptions[0], "objects": [o.id]} for o in synth.objects]))
    code, out, err = cli(capsys, "eval", "--field", "f.ckpt", "--scene", scene_uri, "--queries", str(qfile), "--json")
    assert code == 0, err
    s = json.loads(out)["summary"]
    assert s["all"]["pairs"] + s["all"]["skipped"] == 2 * len(synth.objects) and s["groups"]["custom"]["miou"] >= 0.99
    cli(capsys, "eval", "--field", "f.ckpt", "--scene", scene_uri, "--queries", str(qfile), "--calibration", "constant")
    assert seen[-1][3] == {"nearest_text": True, "calibration": "constant"}


def test_cli_errors(scene_uri, tmp_path, capsys):
    code, _, err = cli(capsys, "eval", "--oracle", "--scene", scene_uri, "--views", "0003,9999")
    assert code == 2 and "unknown view id(s) '9999'" in err
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps([{"text": "mug", "objects": [1]}, {"text": "cup", "objects": "two"}]))
    code, _, err = cli(capsys, "eval", "--oracle", "--scene", scene_uri, "--queries", str(bad))
    assert code == 2 and str(bad) in err and "queries[1] ('cup')" in err
    twice = tmp_path / "twice.json"
    twice.write_text(json.dumps([{"text": "that one", "objects": [1]}, {"text": "that one", "objects": [2]}]))
    code, _, err = cli(capsys, "eval", "--oracle", "--scene", scene_uri, "--queries", str(twice))
    assert code == 2 and "queries[1] ('that one')" in err and "two targets" in err
    code, _, err = cli(capsys, "eval", "--oracle", "--field", "x", "--scene", scene_uri)
    assert code == 2 and "exactly one" in err
    code, _, err = cli(capsys, "eval", "--field", str(tmp_path / "missing.pt"), "--scene", scene_uri)
    assert code == 2 and "missing.pt" in err
    code, _, err = cli(capsys, "eval", "--oracle", "--scene", scene_uri, "--protocol", "lerf-ovs")
    assert code == 2 and "needs --gt" in err
    assert not any(p.name.startswith(".staging") for p in tmp_path.iterdir())


def test_ceiling_probabilities(synth, ceiling):
    probs = ceiling.predict(synth.scene.view("0003").camera, [synth.objects[0].category, synth.objects[0].descriptions[0]])
    assert probs.dtype == np.float32 and probs.shape == (2, 48, 64) and 0.0 <= probs.min() and probs.max() <= 1.0
