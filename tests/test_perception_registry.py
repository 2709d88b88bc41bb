"""Spec strings, the backend registry, device selection, and the two global guarantees:
no backend imports torchvision, and nothing is downloaded."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import pytest

from trackref3d.errors import ConfigError
from trackref3d.perception import Spec, known, load_detector, load_segmenter, parse_spec, register, select_device

from perception_models import build_florence2, build_idefics3, build_sam2
from sample_data import sample


def test_parse_spec():
    s = parse_spec("florence2:/models/Florence-2-large?task=<OD>&num_beams=3&prompt=a%20red%20cup&fast=true&th=0.5")
    assert s.name == "florence2" and s.path == "/models/Florence-2-large"
    assert s.options == {"task": "<OD>", "num_beams": 3, "prompt": "a red cup", "fast": True, "th": 0.5}
    assert parse_spec("minilm") == Spec(text="minilm", name="minilm", path=None, options={})  # a bare name
    assert parse_spec(" MiniLM ") == Spec(text="MiniLM", name="minilm", path=None, options={})
    assert parse_spec("precomputed:s3://bucket/a/b.json").path == "s3://bucket/a/b.json"
    for bad, why in [("", "empty"), ("sam2:/x?flag", "KEY=VALUE"), ("a b:/x", "bad backend name"), ("x:/p?a=1&a=2", "twice")]:
        with pytest.raises(ConfigError, match=why):
            parse_spec(bad)


def test_unknown_backend_lists_the_known_ones():
    with pytest.raises(ConfigError, match="unknown detector 'yolo'; known: florence2, precomputed"):
        load_detector("yolo:/models/yolo")
    with pytest.raises(ConfigError, match="known: sam2"):
        load_segmenter("sam:/x")


def test_register_a_backend():
    made = {}

    def factory(path, *, where, noise=0.0):
        made.update(path=path, where=where, noise=noise)
        return "a detector"

    register("detector", "testonly", factory)
    try:
        assert load_detector("testonly:/p?noise=0.25") == "a detector"
        assert made == {"path": "/p", "where": "testonly:/p?noise=0.25", "noise": 0.25}
        assert "testonly" in known("detector")
        with pytest.raises(ValueError, match="already registered"):
            register("detector", "testonly", factory)
        with pytest.raises(ConfigError, match="unsupported option"):
            load_detector("testonly:/p?nois=1")
    finally:
        from trackref3d.perception import registry

        registry._REGISTRY["detector"].pop("testonly")


def test_plugins_register_their_backends_when_first_asked():
    """The synthref plugin (an entry point) adds ``simulated`` and ``oracle``; importing the
    registries imports no plugin, asking them for a name or their list does."""
    script = textwrap.dedent(
        """
        import sys
        import trackref3d.perception, trackref3d.tracking
        assert not [m for m in sys.modules if m.startswith("trackref3d.synth")], "a registry imported a plugin"
        from trackref3d.perception import known
        assert "simulated" in known("detector") and "simulated" in known("segmenter")
        assert "trackref3d.synth.plugin" in sys.modules
        assert trackref3d.tracking.trackers()[:4] == ["gaussian", "flow", "none", "oracle"]
        print("OK")
        """
    )
    r = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    assert r.stdout.strip() == "OK"


def test_a_plugin_that_does_not_load_is_named(monkeypatch):
    from importlib import metadata

    from trackref3d import plugins
    from trackref3d.tracking import check_tracker

    broken = metadata.EntryPoint(name="broken", value="trackref3d_no_such_module:register", group=plugins.GROUP)
    monkeypatch.setattr(plugins, "_loaded", False)
    monkeypatch.setattr(plugins, "_failures", {})
    monkeypatch.setattr(metadata, "entry_points", lambda group: [broken] if group == plugins.GROUP else [])
    why = r"plugin 'broken' did not load \(trackref3d_no_such_module:register: ModuleNotFoundError: No module named"
    with pytest.raises(ConfigError, match=rf"^mock: unknown detector 'mock'; known: .*; {why}"):
        load_detector("mock")
    with pytest.raises(ConfigError, match=rf"^tracker: unknown tracker 'mock' \(choose from gaussian, .*\); {why}"):
        check_tracker("mock")
    assert "sam2" in known("segmenter")  # the built-in backends are unaffected


def test_select_device():
    import torch

    if torch.cuda.is_available():
        half = torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
        assert select_device() == (torch.device("cuda"), half)
    else:
        assert select_device() == (torch.device("cpu"), torch.float32)
    assert select_device("cpu") == (torch.device("cpu"), torch.float32)
    assert select_device("cpu", "bf16") == (torch.device("cpu"), torch.bfloat16)
    with pytest.raises(ConfigError, match="unknown dtype"):
        select_device("cpu", "int3")
    if not torch.cuda.is_available():
        with pytest.raises(ConfigError, match="CUDA is not available"):
            select_device("cuda")


@pytest.mark.parametrize("bf16", [True, False])
def test_select_device_on_a_gpu(monkeypatch, bf16):
    """Where CUDA is available (faked here, so a CPU-only machine checks it too): CUDA by default, in
    bfloat16 where the GPU supports it, else float16; a device or dtype given overrides either."""
    import torch

    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda *args, **kwargs: bf16)
    half = torch.bfloat16 if bf16 else torch.float16
    assert select_device() == (torch.device("cuda"), half)
    assert select_device("auto") == (torch.device("cuda"), half)
    assert select_device("cuda:1") == (torch.device("cuda", 1), half)
    assert select_device("cuda", "fp32") == (torch.device("cuda"), torch.float32)
    assert select_device("cpu") == (torch.device("cpu"), torch.float32)


def test_no_torchvision_and_no_download(tmp_path_factory, tmp_path):
    """In a fresh interpreter with an empty HF cache and sockets disabled: import every
    backend, build each through its spec and run it; torchvision is never imported and the
    cache stays empty."""
    base = tmp_path_factory.getbasetemp() / "models"
    florence = build_florence2(base / "florence2", seed=1)
    sam = build_sam2(base / "sam2")
    vlm = build_idefics3(base / "idefics3")
    hf_home = tmp_path / "hf-home"
    script = textwrap.dedent(
        f"""
        import socket, sys
        def refuse(*a, **k):
            raise OSError("network access attempted")
        socket.socket.connect = refuse
        socket.create_connection = refuse
        import trackref3d, trackref3d.perception
        assert "torch" not in sys.modules, "import trackref3d.perception must stay light"
        import trackref3d.perception.florence2, trackref3d.perception.sam2, trackref3d.perception.text
        import trackref3d.perception.vlm, trackref3d.perception.precomputed
        from trackref3d.perception import load_detector, load_segmenter, load_captioner, load_text_encoder
        from trackref3d.scene import load_scene
        scene = load_scene({str(sample("fox"))!r})
        img = scene.load_image(0)
        det = load_detector("florence2:{florence}?max_new_tokens=16")
        d = det.detect([img], ["0001"])[0]
        seg = load_segmenter("sam2:{sam}")
        masks = seg.segment(img, d.boxes)
        cap = load_captioner("florence2:{florence}?max_new_tokens=8")
        cap.describe(img, masks[0] if len(masks) else img[..., 0] > 100)
        vlm = load_captioner("vlm:{vlm}?max_new_tokens=4")
        assert vlm.describe(img, img[..., 0] > 100, context="fox")[0] == "fox"
        enc = load_text_encoder("minilm")
        enc.encode_sentences(["cup"])
        assert "torchvision" not in sys.modules, sorted(m for m in sys.modules if "torchvision" in m)
        print("OK", len(d))
        """
    )
    env = {
        **os.environ,
        "HF_HOME": str(hf_home),
        "HF_HUB_CACHE": str(hf_home / "hub"),
        "HF_HUB_OFFLINE": "1",
        "TRANSFORMERS_OFFLINE": "1",
    }
    r = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300, env=env)
    assert r.returncode == 0, r.stderr[-3000:]
    assert r.stdout.strip().startswith("OK")
    downloaded = [str(p) for p in hf_home.rglob("*") if p.is_file()] if hf_home.exists() else []
    assert downloaded == [], json.dumps(downloaded)
