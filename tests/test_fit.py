"""``trackref3d fit`` on a tiny SynthRef scene: the published scene, the report, masks, the errors."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
from cli_runner import run_main as run

from trackref3d import storage
from trackref3d.errors import ConfigError, SceneFormatError, StorageError
from trackref3d.fit import FitConfig, fit_scene, read_report
from trackref3d.scene import load_scene

#: A few tiny views, a few hundred Gaussians, a few dozen steps with two densifications.
FAST = [
    "--steps", "30", "--size", "40", "--init-gaussians", "300", "--holdout-every", "4", "--sh-degree", "1",
    "--sh-degree-every", "15", "--refine-start", "5", "--refine-every", "10", "--refine-stop", "25",
]  # fmt: skip


def fast_config(**overrides) -> FitConfig:
    values = dict(steps=10, size=32, init_gaussians=200, holdout_every=4, sh_degree=0, densify=False)
    return FitConfig(**{**values, **overrides})


@pytest.fixture(scope="module")
def capture(tmp_path_factory) -> str:
    from trackref3d.synth.generate import SceneParams, make_scene

    out = str(tmp_path_factory.mktemp("fit") / "capture")
    make_scene(out, SceneParams.profile("tiny", seed=3, objects=2, views=8, width=48, height=36))
    return out


def test_fit_publishes_a_scene_every_command_reads(capture, tmp_path, capsys):
    out = str(tmp_path / "fitted")
    code, text = run(capsys, "fit", "--scene", capture, "--out", out, "--json", *FAST)
    assert code == 0, text
    assert "PSNR" in text and "published" in text
    scene, source = load_scene(out), load_scene(capture, load_gaussians=False)
    assert scene.gaussians is not None and scene.source_format == "transforms"
    assert [v.view_id for v in scene.views] == [v.view_id for v in source.views]
    for a, b in zip(scene.views, source.views):
        assert (a.camera.width, a.camera.height, a.camera.model) == (b.camera.width, b.camera.height, b.camera.model)
        assert np.allclose(
            [a.camera.fx, a.camera.fy, a.camera.cx, a.camera.cy], [b.camera.fx, b.camera.fy, b.camera.cx, b.camera.cy]
        )
        assert np.allclose(a.camera.world_to_camera, b.camera.world_to_camera, atol=1e-12)
        assert storage.read_bytes(a.image_uri) == storage.read_bytes(b.image_uri)
        assert a.metadata["synthref_split"] == b.metadata["synthref_split"]  # frame metadata kept
    report = read_report(out)
    assert report["steps"] == 30 and report["gaussians"] == len(scene.gaussians)
    assert report["gaussians"] != report["initial_gaussians"]  # DefaultStrategy grew or pruned on CPU
    assert report["eval_on"] == "held_out" and report["eval_views"] == ["0000", "0004"]
    assert set(report["train_views"]) == {f"{i:04d}" for i in range(8)} - {"0000", "0004"}
    assert report["working_size"] == [40, 30] and report["metric_region"] == "whole image"
    assert report["psnr"] > report["initial_psnr"] + 1.0 and 0 < report["ssim"] <= 1
    assert report["seconds"]["fit"] > 0 and report["peak_rss_mb"] > 0
    assert set(report["per_view"]) == {"0000", "0004"}
    tf = json.loads(storage.read_text(storage.join(out, "transforms.json")))
    assert [f["fit_split"] for f in tf["frames"]] == ["held_out" if i % 4 == 0 else "train" for i in range(8)]
    printed = json.loads(text[text.index("{") : text.rindex("}") + 1])
    assert printed["psnr"] == report["psnr"]
    # A published fit is not replaced without --overwrite; with it, it is.
    code, text = run(capsys, "fit", "--scene", capture, "--out", out, "--steps", "1", "--no-densify", "--size", "24")
    assert code == 2 and "already holds a published fit" in text and "Traceback" not in text
    run_ok, _ = run(
        capsys, "fit", "--scene", capture, "--out", out, "--steps", "2", "--no-densify", "--size", "24", "--overwrite"
    )
    assert run_ok == 0 and read_report(out)["steps"] == 2


def test_masks_restrict_the_loss_and_are_published(capture, tmp_path):
    """The capture's images and a mask per frame in a transforms.json: ``--masks loss``."""
    tf = json.loads(storage.read_text(storage.join(capture, "transforms.json")))
    masked = tmp_path / "masked"
    os.makedirs(masked / "masks")
    mask = np.zeros((36, 48), dtype=np.uint8)
    mask[6:30, 8:40] = 255
    for frame in tf["frames"]:
        stem = os.path.splitext(os.path.basename(frame["file_path"]))[0]
        storage.write_image(str(masked / "masks" / f"{stem}.png"), mask)
        storage.write_bytes(str(masked / frame["file_path"]), storage.read_bytes(storage.join(capture, frame["file_path"])))
        frame["mask_path"] = f"masks/{stem}.png"
    storage.write_json(str(masked / "transforms.json"), tf)
    out = str(tmp_path / "out")
    report = fit_scene(str(masked), out, fast_config(masks="loss"))
    assert report["metric_region"] == "foreground pixels only"
    scene = load_scene(out)
    assert scene.has_masks and all(np.array_equal(scene.load_mask(v), mask > 0) for v in scene.views)


def test_bad_input_and_bad_out_are_typed_errors(capture, tmp_path):
    ply_only = tmp_path / "model"
    os.makedirs(ply_only)
    storage.write_bytes(str(ply_only / "gaussians.ply"), storage.read_bytes(storage.join(capture, "gaussians.ply")))
    with pytest.raises(SceneFormatError, match="no posed views with images"):
        fit_scene(str(ply_only), str(tmp_path / "a"), fast_config())
    with pytest.raises(ConfigError, match="input scene's folder"):
        fit_scene(capture, capture, fast_config())
    with pytest.raises(ConfigError, match="inside it"):
        fit_scene(capture, storage.join(capture, "fitted"), fast_config())
    assert not storage.exists(storage.join(capture, "fitted"))
    with pytest.raises(ConfigError, match="--holdout-every"):
        fit_scene(capture, str(tmp_path / "b"), fast_config(holdout_every=1))
    with pytest.raises(ConfigError, match="--masks"):
        FitConfig(masks="sometimes")
    occupied = tmp_path / "occupied"
    os.makedirs(occupied)
    (occupied / "notes.txt").write_text("keep me")
    with pytest.raises(StorageError, match="not a published fit"):
        fit_scene(capture, str(occupied), fast_config())
    assert (occupied / "notes.txt").read_text() == "keep me"
    assert not any(n.startswith(storage.STAGING_PREFIX) for n in os.listdir(tmp_path))


def test_a_failed_publish_leaves_nothing_at_out(capture, tmp_path, monkeypatch):
    import trackref3d.fit.publish as publish

    def broken(cloud):
        raise OSError("disk full")

    monkeypatch.setattr(publish, "ply_bytes", broken)
    with pytest.raises(OSError, match="disk full"):
        fit_scene(capture, str(tmp_path / "out"), fast_config(steps=2))
    assert os.listdir(tmp_path) == []


def test_psnr_and_ssim():
    import torch

    from trackref3d.fit.metrics import photometric_loss, psnr, ssim, ssim_map

    g = torch.Generator().manual_seed(0)
    x = torch.rand(20, 24, 3, generator=g, dtype=torch.float64)
    assert psnr(x, (x + 0.1).clamp(max=10)) == pytest.approx(20.0, abs=1e-4)
    weight = torch.zeros(20, 24)
    weight[:10] = 1.0
    y = x.clone()
    y[10:] += 0.5  # outside the weighted region: no effect
    assert psnr(x, y, weight) == float("inf") and ssim(x, x) == pytest.approx(1.0)
    # The separable window against the 11x11 window of the 3DGS code (zero padding, C1, C2).
    z = torch.rand(20, 24, 3, generator=g, dtype=torch.float64)
    k = torch.exp(-((torch.arange(11.0, dtype=torch.float64) - 5) ** 2) / (2 * 1.5**2))
    k = (k / k.sum())[:, None] * (k / k.sum())[None, :]
    w = k.expand(3, 1, 11, 11)

    def blur(t):
        return torch.nn.functional.conv2d(t, w, padding=5, groups=3)

    a, b = x.permute(2, 0, 1)[None], z.permute(2, 0, 1)[None]
    mu_a, mu_b = blur(a), blur(b)
    s_ab = blur(a * b) - mu_a * mu_b
    s_aa, s_bb = blur(a * a) - mu_a**2, blur(b * b) - mu_b**2
    c1, c2 = 0.01**2, 0.03**2
    reference = ((2 * mu_a * mu_b + c1) * (2 * s_ab + c2) / ((mu_a**2 + mu_b**2 + c1) * (s_aa + s_bb + c2)))[0].mean(0)
    torch.testing.assert_close(ssim_map(x, z), reference, rtol=1e-5, atol=1e-6)
    assert float(photometric_loss(x, x, None, 0.2)) == pytest.approx(0.0, abs=1e-6)


def test_the_fit_command_offers_every_fit_setting_with_its_default():
    from typer.core import TyperGroup
    from typer.main import get_command

    from trackref3d.cli import app
    from trackref3d.options import option_fields

    group = get_command(app)
    assert isinstance(group, TyperGroup)
    params = {p.name: p for p in group.commands["fit"].params}
    fields = option_fields(FitConfig)
    assert set(params) == {f.name for f in fields} | {"scene", "out_uri", "overwrite", "as_json"}
    for f in fields:
        assert params[f.name].default == f.default, f.name
