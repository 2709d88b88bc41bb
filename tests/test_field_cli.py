"""``trackref3d train``, ``query`` and ``select`` on the tiny scene, in process, including the
errors a user meets: an existing checkpoint, unknown views, malformed camera files, a missing field."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from cli_runner import run_main as run
from field_fixtures import tiny_inputs

from trackref3d import storage
from trackref3d.cli import main
from trackref3d.field import load_checkpoint
from trackref3d.scene import read_ply


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    return tiny_inputs(tmp_path_factory, "field_cli")


@pytest.fixture(scope="module")
def field(setup):
    out = str(setup["root"] / "field.pt")
    try:
        main(
            [
                "train",
                "--dataset",
                setup["dataset"],
                "--out",
                out,
                "--epochs",
                "25",
                "--text-encoder",
                setup["bert"],
                "--texts-per-step",
                "6",
                "--mlp-lr",
                "3e-3",
                "--feature-lr",
                "1e-2",
                "--word-dropout",
                "0",
            ]
        )
    except SystemExit as exc:
        assert exc.code in (0, None)
    return out


def test_train_writes_a_checkpoint_and_refuses_to_overwrite(setup, field, capsys):
    state = load_checkpoint(field)
    assert state["config"]["epochs"] == 25 and state["step"] > 0
    code, text = run(capsys, "train", "--dataset", setup["dataset"], "--out", field, "--text-encoder", setup["bert"])
    assert code == 2 and "already" in text and "--resume" in text
    code, text = run(capsys, "train", "--dataset", setup["dataset"], "--out", str(setup["root"] / "x.pt"), "--objective", "clip")
    assert code == 2 and "objective" in text


def test_train_at_a_working_resolution_on_fewer_views(setup, capsys, tmp_path):
    out = str(tmp_path / "small.pt")
    code, text = run(
        capsys,
        "train",
        "--dataset",
        setup["dataset"],
        "--out",
        out,
        "--epochs",
        "1",
        "--text-encoder",
        setup["bert"],
        "--texts-per-step",
        "6",
        "--train-size",
        "24",
        "--max-views",
        "2",
    )
    assert code == 0, text
    state = load_checkpoint(out)
    assert state["config"]["train_size"] == 24 and state["config"]["max_views"] == 2 and "on 2 views" in text
    out = str(tmp_path / "full.pt")
    code, text = run(
        capsys,
        "train",
        "--dataset",
        setup["dataset"],
        "--out",
        out,
        "--epochs",
        "1",
        "--text-encoder",
        setup["bert"],
        "--texts-per-step",
        "6",
        "--train-size",
        "0",
        "--max-views",
        "0",
    )
    assert code == 0, text
    config = load_checkpoint(out)["config"]
    assert config["train_size"] is None and config["max_views"] is None


def test_resume_continues_to_more_epochs(setup, field, capsys, tmp_path):
    copy = str(tmp_path / "f.pt")
    storage.write_bytes(copy, storage.read_bytes(field))
    before = load_checkpoint(copy)["step"]
    code, text = run(capsys, "train", "--dataset", setup["dataset"], "--out", copy, "--resume", "--epochs", "26")
    assert code == 0, text
    after = load_checkpoint(copy)
    assert after["config"]["epochs"] == 26 and after["step"] == before * 26 // 25


def test_query_one_view_one_text(setup, field, capsys, tmp_path):
    out = str(tmp_path / "ball.png")
    code, text = run(capsys, "query", "--field", field, "--view", "0007", "--text", "the green ball", "--out", out)
    assert code == 0, text
    mask = storage.read_image(out) > 127
    prob = storage.read_image(str(tmp_path / "ball-prob.png"))
    truth = setup["maps"]["0007"] == 3
    assert mask.shape == truth.shape and prob.dtype == np.uint8
    assert (mask & truth).sum() / (mask | truth).sum() > 0.5
    assert np.array_equal(mask, prob >= 128)  # the mask is the probability map at 0.5
    assert "logit offset" in text and "(the field's calibration)" in text  # which offset the query used


def test_query_with_the_constant_calibration(setup, field, capsys, tmp_path):
    from trackref3d.field.postprocess import choose_calibration

    state = load_checkpoint(field)
    own, constant = choose_calibration(state, "field")[0], choose_calibration(state, "constant")[0]
    assert own != constant  # the test field records an offset of its own
    args = ["query", "--field", field, "--view", "0007", "--text", "the green ball", "--out", str(tmp_path / "b.png")]
    code, text = run(capsys, *args, "--calibration", "constant")
    assert code == 0, text
    assert f"logit offset {constant:+.3f} (the constant)" in text
    code, text = run(capsys, *args, "--calibration", "median")
    assert code != 0 and "unknown calibration 'median' (choose from field, constant)" in text and "Traceback" not in text


def test_query_many_texts_and_views(setup, field, capsys, tmp_path):
    cam = tmp_path / "cam.json"
    from trackref3d.scene import load_scene

    cam.write_text(json.dumps(load_scene(setup["scene"]).view("0003").camera.to_dict()))
    out = str(tmp_path / "q.png")
    code, text = run(
        capsys,
        "query",
        "--field",
        field,
        "--view",
        "0007",
        "--view",
        "0001",
        "--camera",
        str(cam),
        "--text",
        "mug",
        "--text",
        "the green ball",
        "--out",
        out,
    )
    assert code == 0, text
    listing = json.loads((tmp_path / "q.json").read_text())
    assert [(e["view"], e["text"]) for e in listing] == [
        (v, t) for v in ("0007", "0001", "cam") for t in ("mug", "the green ball")
    ]
    assert all(storage.exists(e["mask"]) and storage.exists(e["probability"]) for e in listing)


def test_query_errors(setup, field, capsys, tmp_path):
    code, text = run(capsys, "query", "--field", field, "--view", "0042", "--text", "mug", "--out", str(tmp_path / "a.png"))
    assert code == 2 and "0042" in text and "no such view" in text
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    code, text = run(capsys, "query", "--field", field, "--camera", str(bad), "--text", "mug", "--out", str(tmp_path / "a.png"))
    assert code == 2 and "bad.json" in text and "invalid JSON" in text
    partial = tmp_path / "partial.json"
    partial.write_text(json.dumps({"fx": 10, "fy": 10, "cx": 5, "cy": 5, "width": 10}))
    code, text = run(capsys, "query", "--field", field, "--camera", str(partial), "--text", "m", "--out", str(tmp_path / "a.png"))
    assert code == 2 and "partial.json" in text and "height" in text
    missing = str(tmp_path / "nope.pt")
    code, text = run(capsys, "query", "--field", missing, "--view", "0007", "--text", "mug", "--out", str(tmp_path / "a.png"))
    assert code == 2 and "nope.pt" in text and "does not exist" in text
    code, text = run(capsys, "query", "--field", field, "--text", "mug", "--out", str(tmp_path / "a.png"))
    assert code == 2 and "--view" in text
    code, text = run(capsys, "query", "--field", field, "--view", "0007", "--text", "mug", "--out", str(tmp_path / "a.jpg"))
    assert code == 2 and ".png" in text


def test_select_exports_a_readable_ply(setup, field, capsys, tmp_path):
    out = str(tmp_path / "ball.ply")
    code, text = run(capsys, "select", "--field", field, "--text", "the green ball", "--out", out)
    assert code == 0, text
    cloud = read_ply(out)
    ball_centre = torch.tensor([0.35, 0.0, 0.1])
    assert len(cloud) > 50 and (cloud.means - ball_centre).norm(dim=1).median() < 0.2
    code, text = run(capsys, "select", "--field", field, "--text", "mug", "--out", str(tmp_path / "x.ply"), "--threshold", "1.5")
    assert code == 2 and "threshold" in text


SHORT = (
    "--epochs",
    "4",
    "--texts-per-step",
    "6",
    "--mlp-lr",
    "3e-3",
    "--feature-lr",
    "1e-2",
    "--word-dropout",
    "0",
    "--seed",
    "1",
)


def published_copy(field: str, out) -> dict[str, bytes]:
    """Copy the published field ``field`` (checkpoint, manifest, marker) to ``out``; returns the bytes by file."""
    out.parent.mkdir(parents=True, exist_ok=True)
    copied = {}
    for suffix in ("", ".manifest.json", "._SUCCESS"):
        data = storage.read_bytes(field + suffix)
        storage.write_bytes(str(out) + suffix, data)
        copied[suffix] = data
    return copied


def test_a_train_killed_mid_epoch_leaves_the_old_field_and_resume_ends_as_an_uninterrupted_run(setup, field, capsys, tmp_path):
    import multiprocessing
    import os
    import signal
    import time

    from trackref3d.field import FieldNotPublishedError, field_state, load_published
    from trackref3d.field.publish import FieldPaths

    out = tmp_path / "f" / "field.pt"
    before = published_copy(field, out)
    args = ["train", "--dataset", setup["dataset"], "--out", str(out), "--text-encoder", setup["bert"], *SHORT]
    # A forked child runs the command: it inherits the imported torch and transformers, so it starts
    # training at once instead of after seconds of imports.
    proc = multiprocessing.get_context("fork").Process(target=main, args=([*args, "--overwrite"],))
    proc.start()
    paths = FieldPaths.of(str(out))
    deadline = time.monotonic() + 60
    while not os.path.exists(paths.staged):  # the first epoch's checkpoint: the second epoch is under way
        assert proc.is_alive(), f"the run ended (exit code {proc.exitcode}) before its first epoch was staged"
        assert time.monotonic() < deadline, "no staged checkpoint after 60 s"
        time.sleep(0.002)
    os.kill(proc.pid, signal.SIGKILL)
    proc.join()
    assert proc.exitcode == -signal.SIGKILL
    assert {s: storage.read_bytes(str(out) + s) for s in before} == before  # byte-identical, still published
    state = field_state(str(out))
    assert state.status == "published" and state.progress is not None and not state.training  # its trainer is dead
    assert load_published(str(out))["step"] == load_checkpoint(field)["step"]
    partial = tmp_path / "partial.pt"  # the staged checkpoint alone: an unfinished run, refused
    storage.write_bytes(str(partial), storage.read_bytes(paths.staged))
    with pytest.raises(FieldNotPublishedError, match="unfinished"):
        load_published(str(partial))
    code, text = run(capsys, *args)
    assert code == 2 and "--resume" in text

    code, text = run(capsys, *args, "--resume")
    assert code == 0 and "published" in text, text
    assert not os.path.exists(paths.staging)
    whole = tmp_path / "g" / "field.pt"
    code, text = run(capsys, "train", "--dataset", setup["dataset"], "--out", str(whole), "--text-encoder", setup["bert"], *SHORT)
    assert code == 0, text
    resumed, uninterrupted = load_published(str(out)), load_published(str(whole))
    assert resumed["step"] == uninterrupted["step"] and resumed["config"] == uninterrupted["config"]
    assert [r["loss"] for r in resumed["history"]] == [r["loss"] for r in uninterrupted["history"]]
    assert all(torch.equal(resumed["state"][k], uninterrupted["state"][k]) for k in uninterrupted["state"])
    manifest = json.loads(storage.read_text(f"{out}.manifest.json"))
    assert manifest["steps"] == resumed["step"] and manifest["config"]["epochs"] == 4
    assert manifest["final_loss"] == resumed["history"][-1]["loss"] and manifest["dataset"]["uri"] == setup["dataset"]
    assert manifest["scene"]["content_hash"] == resumed["scene"]["content_hash"] and "torch" in manifest["versions"]
    assert set(manifest["timings"]) == {"prepare", "train", "calibrate", "total"}
    assert manifest["calibration"] == resumed["calibration"] == uninterrupted["calibration"]  # the same field, calibrated alike


def test_overwrite_whose_training_fails_leaves_the_old_field(setup, field, capsys, tmp_path):
    from trackref3d.field import load_published

    out = tmp_path / "field.pt"
    before = published_copy(field, out)
    code, text = run(
        capsys, "train", "--dataset", setup["dataset"], "--out", str(out), "--overwrite", "--views", "0001,0099", *SHORT
    )
    assert code == 2 and "0099" in text
    assert {s: storage.read_bytes(str(out) + s) for s in before} == before
    assert load_published(str(out))["step"] > 0


def test_only_a_published_field_loads(setup, field, capsys, tmp_path):
    from trackref3d.field import FieldNotPublishedError, load_published

    out = tmp_path / "field.pt"
    published_copy(field, out)
    storage.write_json(f"{out}._SUCCESS", {"sha256": "0" * 64, "steps": 1})  # names other content
    with pytest.raises(FieldNotPublishedError, match="not the one"):
        load_published(str(out))
    storage.remove(f"{out}._SUCCESS")  # a manifest and no marker: a publish under way or failed
    code, text = run(capsys, "query", "--field", str(out), "--view", "0007", "--text", "mug", "--out", str(tmp_path / "a.png"))
    assert code == 2 and "not published" in text and "_SUCCESS" in text
    storage.remove(f"{out}.manifest.json")  # a finished checkpoint written before fields were published: read
    assert load_published(str(out))["step"] == load_checkpoint(field)["step"]
