"""``trackref3d label --fit``: a scene without a 3DGS model is fitted, then labelled; the fit is cached
by the scene's hash; without ``--fit`` the error says to pass it. In-process, on a tiny SynthRef
scene with its model removed (a few hundred Gaussians, a few steps)."""

from __future__ import annotations

import glob
import os

import pytest
from cli_runner import run_main as run

from trackref3d import storage
from trackref3d.dataset import read_manifest
from trackref3d.pipeline.cache import cache_root
from trackref3d.pipeline.fitting import FIT_STAGE

FIT = [
    "--fit-steps", "8", "--fit-size", "32", "--fit-init-gaussians", "200", "--fit-holdout-every", "4",
    "--fit-sh-degree", "0", "--no-fit-densify",
]  # fmt: skip
LABEL = ["--detector", "simulated", "--lexicon", "none", "--in-process"]


@pytest.fixture(scope="module")
def capture(tmp_path_factory) -> str:
    """Posed images (and masks) only: the generated scene without its ``.ply``."""
    from trackref3d.synth.generate import SceneParams, make_scene

    out = str(tmp_path_factory.mktemp("fitlabel") / "capture")
    make_scene(out, SceneParams.profile("tiny", seed=3, objects=2, views=8, width=48, height=36))
    plies = glob.glob(os.path.join(out, "**", "*.ply"), recursive=True)
    assert plies
    for ply in plies:
        os.remove(ply)
    return out


def _fits(root: str) -> list[str]:
    base = storage.join(cache_root(root, "default"), FIT_STAGE)
    return sorted(n for n in storage.list_dir(base) if not n.startswith((".", "_"))) if storage.exists(base) else []


def test_label_without_fit_names_the_scene_and_suggests_fit(capture, tmp_path, capsys):
    code, text = run(capsys, "label", "--scene", capture, "--out", str(tmp_path), *LABEL)
    assert code == 2 and "capture" in text and "has no 3DGS model" in text and "--fit" in text, text
    assert not _fits(str(tmp_path))


def test_label_fit_publishes_a_dataset_and_a_rerun_reuses_the_fit(capture, tmp_path, capsys):
    root = str(tmp_path / "out")
    code, text = run(capsys, "label", "--scene", capture, "--out", root, "--fit", *FIT, *LABEL)
    assert code == 0, text
    assert "200 Gaussians in 8 steps" in text and "PSNR" in text, text
    fits = _fits(root)
    assert len(fits) == 1
    model = storage.join(cache_root(root, "default"), FIT_STAGE, fits[0])
    manifest = read_manifest(storage.join(root, "default", "capture"))
    fit = manifest["backends"]["fit"]
    assert fit["fitted"] is True and fit["cached"] is False and fit["steps"] == 8 and fit["gaussians"] == 200
    assert fit["source_uri"] == storage.normalize(capture) and fit["model_uri"] == model
    assert manifest["scene"]["id"] == "capture" and manifest["scene"]["uri"] == model and manifest["counts"]["tracks"]
    mtime = os.path.getmtime(os.path.join(model, "gaussians.ply"))

    code, text = run(capsys, "label", "--scene", capture, "--out", root, "--fit", "--overwrite", *FIT, *LABEL)
    assert code == 0, text
    assert "reused the fit cached at" in text and "fitted 200" not in text, text
    assert _fits(root) == fits and os.path.getmtime(os.path.join(model, "gaussians.ply")) == mtime
    again = read_manifest(storage.join(root, "default", "capture"))["backends"]["fit"]
    assert again["cached"] is True and again["model_uri"] == model


def test_the_fit_key_follows_the_scene_and_every_fit_setting():
    from trackref3d.fit import FitConfig
    from trackref3d.pipeline.fitting import fit_key

    base = fit_key("a" * 64, FitConfig())
    assert fit_key("a" * 64, FitConfig()) == base
    assert fit_key("b" * 64, FitConfig()) != base
    assert fit_key("a" * 64, FitConfig(seed=1)) != base and fit_key("a" * 64, FitConfig(steps=601)) != base
