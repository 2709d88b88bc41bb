"""Referring-field training steps and queries at real size, against the implementation of a base commit.

    .venv/bin/python benchmarks/field_scale_bench.py [--base 0bb2560] [--scales small,large] [--steps 3]

Scales: ``small`` is a SynthRef-like scene (6 objects, about 33k Gaussians) at 160x120, ``large``
22 objects, about 1M Gaussians (``spacing=0.001``) at 960x720 (:func:`trackref3d.synth.generate.build_scene`; nothing is
rendered but each view's contribution lists). Each measurement runs in a fresh subprocess, once with
this tree and once with ``git archive <base> trackref3d`` (PYTHONPATH), and prints seconds and peak RSS
(``ru_maxrss``) side by side with their ratio:

- ``prepare``: one training view's contribution lists computed (and stored);
- ``step``: median seconds of ``--steps`` training steps on that view, at the defaults (``default``) and
  with ``pixels_per_step`` 4096 (small) or 65536 (large) (``sampled``); the Gaussians each step embeds;
- ``query``: in a fresh process, the view's stored lists read (``lists_s``), then
  :meth:`FieldPredictor.predict` of 4 texts on it, then of 4 new texts.

The training input is a one-view consensus dataset over the scene's objects: a rectangle mask per
object (the box of its projected centres), its category as the label and two descriptions; what the
masks say does not change a step's cost. The text encoder is the packaged MiniLM.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypedDict

ROOT = Path(__file__).resolve().parents[1]


class Scale(TypedDict):
    """The :class:`~trackref3d.synth.generate.SceneParams` of one scale."""

    objects: int
    spacing: float
    width: int
    height: int


SCALES = {
    "small": Scale(objects=6, spacing=0.005, width=160, height=120),
    "large": Scale(objects=22, spacing=0.001, width=960, height=720),
}
#: Training configurations: the defaults, and pixels sampled at a fixed count (4096 px at 160x120).
MODES: dict[str, Callable[[str], dict[str, Any]]] = {
    "default": lambda scale: {},
    "sampled": lambda scale: {"pixels_per_step": 4096 if scale == "small" else 65536},
}


def _scene(scale: str):
    import numpy as np

    from trackref3d.dataset import MaskRecord, TrackRecord, ViewRecord
    from trackref3d.dataset.records import ConsensusDataset
    from trackref3d.rle import encode
    from trackref3d.scene.scene import Scene, View
    from trackref3d.synth.generate import SceneParams, build_scene

    p = SCALES[scale]
    built = build_scene(SceneParams(views=8, **p))
    views = [
        View(f"{i:04d}", cam, None, metadata={"synthref_split": "train" if i == 0 else "test"})
        for i, cam in enumerate(built.cameras[:2])
    ]
    scene = Scene("bench", "memory://bench", "synthetic", views=views, gaussians=built.gaussians)
    cam = views[0].camera
    means = built.gaussians.means.numpy().astype(np.float64)
    masks, tracks = [], []
    for k, o in enumerate(built.objects):
        x = means[o.gaussians[0] : o.gaussians[1]]
        cx = x @ cam.world_to_camera[:3, :3].T + cam.world_to_camera[:3, 3]
        cx = cx[cx[:, 2] > 1e-3]
        uv = cx[:, :2] / cx[:, 2:3] * [cam.fx, cam.fy] + [cam.cx, cam.cy]
        x0, y0 = np.clip(np.floor(uv.min(0)).astype(int), 0, [cam.width, cam.height])
        x1, y1 = np.clip(np.ceil(uv.max(0)).astype(int), 0, [cam.width, cam.height])
        if x1 <= x0 or y1 <= y0:
            continue
        m = np.zeros((cam.height, cam.width), bool)
        m[y0:y1, x0:x1] = True
        label = o.category
        masks.append(
            MaskRecord("0000", k, o.id, label, label, label, 0.9, (float(x0), float(y0), float(x1), float(y1)), None, encode(m))
        )
        descriptions = (f"the {o.color} {o.category}", f"a {o.category} that is {o.color}")
        tracks.append(TrackRecord(o.id, label, 1.0, {label: 1}, "0000", descriptions, (), 1))
    records = tuple(ViewRecord.of_camera(v.view_id, None, v.camera) for v in views)
    # One training view, one mask per object, no tracker: TrainConfig.min_track_views does not apply.
    ds = ConsensusDataset(
        "bench", "bench", "unchecked", records, tuple(masks), tuple(tracks), scene_uri=scene.uri, tracking={"tracker": "none"}
    )
    return scene, ds


def worker(scale: str, mode: str, steps: int, cache: str) -> dict:
    import dataclasses

    import torch

    from trackref3d.field import TrainConfig, Trainer
    from trackref3d.field.predict import FieldPredictor
    from trackref3d.perception.registry import load_text_encoder

    torch.manual_seed(0)
    t0 = time.perf_counter()
    scene, ds = _scene(scale)
    out: dict = {"gaussians": len(scene.gaussians), "build_s": time.perf_counter() - t0}
    known = {f.name for f in dataclasses.fields(TrainConfig)}
    options = MODES[mode](scale) if mode in MODES else {}
    cfg = TrainConfig(**{k: v for k, v in options.items() if k in known})
    encoder = load_text_encoder("minilm", device="cpu")
    trainer = Trainer(ds, scene, cfg, device="cpu", encoder=encoder, cache_uri=cache, check_scene=False)
    if mode == "query":
        predictor = FieldPredictor(trainer.model, encoder, scene, device="cpu", cache_uri=cache)
        cam = scene.view("0000").camera
        t = time.perf_counter()
        predictor.views.get(cam)
        out["lists_s"] = time.perf_counter() - t
        texts = ["the red mug", "a chair", "the blue ball", "lamp"]
        t = time.perf_counter()
        predictor.predict(cam, texts)
        out["query_s"] = time.perf_counter() - t
        t = time.perf_counter()
        predictor.predict(cam, ["the green cup", "the table", "a yellow banana", "the bowl on the left"])
        out["query2_s"] = time.perf_counter() - t
    else:
        out["prepare_s"] = trainer.prepare()
        times, reached = [], []
        for _ in range(steps):
            t = time.perf_counter()
            rec = trainer.train_step()
            times.append(time.perf_counter() - t)
            reached.append(rec["gaussians"])
        # The median: the first step of a process also pays for allocations the others reuse.
        out.update(step_s=sorted(times)[len(times) // 2], steps=times, reached=reached, texts=rec["texts"])
    out["maxrss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return out


def _run(tree: str, scale: str, mode: str, steps: int, cache: str) -> dict:
    env = {**os.environ, "PYTHONPATH": tree, "HF_HUB_OFFLINE": "1", "TRANSFORMERS_OFFLINE": "1", "OMP_NUM_THREADS": "2"}
    cmd = [sys.executable, __file__, "--worker", scale, mode, str(steps), cache]
    res = subprocess.run(cmd, env=env, capture_output=True, text=True)
    if res.returncode != 0:
        return {"error": res.stderr.strip().splitlines()[-1] if res.stderr.strip() else f"exit {res.returncode}"}
    return json.loads(res.stdout.strip().splitlines()[-1])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--base", default="0bb2560", help="commit of /work/main (or --repo) to compare against")
    ap.add_argument("--repo", default=str(ROOT), help="git repository holding --base")
    ap.add_argument("--scales", default="small,large")
    ap.add_argument("--modes", default="default,sampled,query")
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--worker", nargs=4, metavar=("SCALE", "MODE", "STEPS", "CACHE"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        scale, mode, steps, cache = args.worker
        print(json.dumps(worker(scale, mode, int(steps), cache)))
        return 0
    with tempfile.TemporaryDirectory(prefix="field-scale-") as tmp:
        base = os.path.join(tmp, "base")
        os.makedirs(base)
        archive = subprocess.run(["git", "-C", args.repo, "archive", args.base, "trackref3d"], capture_output=True, check=True)
        subprocess.run(["tar", "-x", "-C", base], input=archive.stdout, check=True)
        for scale in args.scales.split(","):
            for mode in args.modes.split(","):
                row = {}
                for name, tree in (("base", base), ("new", str(ROOT))):
                    # One cache per tree and scale: the query runs on lists a previous run left there.
                    cache = os.path.join(tmp, f"cache-{name}-{scale}")
                    row[name] = _run(tree, scale, mode, args.steps, cache)
                _report(scale, mode, row)
    return 0


def _report(scale: str, mode: str, row: dict) -> None:
    b, n = row["base"], row["new"]
    for name, r in row.items():
        if "error" in r:
            print(f"{scale:5s} {mode:8s} {name}: FAILED {r['error']}")
    if "error" in b or "error" in n:
        return
    keys = ("lists_s", "query_s", "query2_s") if mode == "query" else ("prepare_s", "step_s")
    parts = [f"{k} {b[k]:7.2f} -> {n[k]:7.2f} ({b[k] / max(n[k], 1e-9):5.1f}x)" for k in keys]
    parts.append(f"peak RSS {b['maxrss_mb']:6.0f} -> {n['maxrss_mb']:6.0f} MB")
    if mode != "query":
        parts.append(f"Gaussians/step {b['reached'][-1]} -> {n['reached'][-1]} ({n['texts']} texts)")
    print(f"{scale:5s} {mode:8s} N={n['gaussians']}: " + "; ".join(parts), flush=True)


if __name__ == "__main__":
    sys.exit(main())
