"""How each stage's time and peak memory grow with Gaussians, pixels and views.

    .venv/bin/python benchmarks/scale_bench.py [--quick] [--tiers 33k,250k,1M] [--sizes 160x120,480x360,960x720]
                                               [--views 200,1000] [--support-size 320] [--repeats 1]

Clouds: SynthRef rooms of the same twelve objects, only their density differs (``build_scene``
with object surfel spacing / background spacing scale 7.5 mm / 1 for ``33k``, 2 mm / 0.5 for
``250k``, 0.9 mm / 0.25 for ``1M``: the ``large`` profile). Each (tier, size) cell measures, in
a fresh subprocess each (so that ``ru_maxrss`` is the stage's own peak; it includes the cloud):

- ``load``: reading the cloud's INRIA ``.ply`` (what a scene load spends on a real model);
- ``contributions``: one view's complete contribution lists (:func:`trackref3d.render.contributions`);
- ``supports``: the Gaussian supports of 12 masks (the objects' projected boxes) of that view at
  full resolution, and ``supports@S`` at the working resolution ``--support-size``.

Per scene, independent of the image: ``tracking`` (:class:`GaussianIdTracker` on synthetic
supports of 20 objects x 20 masks per view, :mod:`trackref3d.tracking.synthetic`) for each
``--views`` count, with its peak memory: it must not grow with the views beyond the per-view records.

Then the growth exponent of each stage: the slope of log(time) against log(Gaussians) at the
largest size, and against log(pixels) at the largest tier (1: linear). Field training steps and
queries at scale are measured by ``benchmarks/field_scale_bench.py``; the speed-up of
``contributions()`` against an earlier commit by ``benchmarks/contributions_bench.py``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TIERS = {"33k": (0.0075, 1.0), "250k": (0.002, 0.5), "1M": (0.0009, 0.25)}
STAGES = ("load", "contributions", "supports", "supports@S")


def _cloud_and_camera(tier: str, width: int, height: int):
    from trackref3d.synth.generate import SceneParams, build_scene

    spacing, background = TIERS[tier]
    built = build_scene(
        SceneParams(objects=12, views=8, width=width, height=height, spacing=spacing, background_spacing_scale=background)
    )
    return built, built.cameras[1]


def _object_masks(built, camera):
    """(12, H, W) bool: each object's projected 3D box, clipped to the image (a mask per detection)."""
    import numpy as np

    masks = np.zeros((len(built.objects), camera.height, camera.width), bool)
    for i, o in enumerate(built.objects):
        corners = np.array(
            [
                [x, y, z]
                for x in (o.bbox_min[0], o.bbox_max[0])
                for y in (o.bbox_min[1], o.bbox_max[1])
                for z in (o.bbox_min[2], o.bbox_max[2])
            ]
        )
        uv, depth = camera.project(corners)
        if (depth <= 0).any():
            continue
        (u0, v0), (u1, v1) = np.floor(uv.min(0)).astype(int), np.ceil(uv.max(0)).astype(int)
        masks[i, max(v0, 0) : max(min(v1, camera.height), 0), max(u0, 0) : max(min(u1, camera.width), 0)] = True
    return masks


def worker(stage: str, tier: str, width: int, height: int, support_size: int) -> dict:
    import torch

    from trackref3d.render import contributions
    from trackref3d.scene.ply import read_ply, write_ply
    from trackref3d.tracking.supports import camera_supports

    built, camera = _cloud_and_camera(tier, width, height)
    extra: dict = {"gaussians": len(built.gaussians)}
    with torch.no_grad():
        if stage == "load":
            with tempfile.TemporaryDirectory() as tmp:
                path = str(Path(tmp) / "point_cloud.ply")
                write_ply(path, built.gaussians)
                extra["bytes"] = os.path.getsize(path)
                start = time.perf_counter()
                read_ply(path)
                seconds = time.perf_counter() - start
        elif stage == "contributions":
            start = time.perf_counter()
            c = contributions(built.gaussians, camera)
            seconds = time.perf_counter() - start
            extra["entries"] = c.num_entries
        else:
            masks = _object_masks(built, camera)
            size = None if stage == "supports" else support_size
            start = time.perf_counter()
            s = camera_supports(built.gaussians, camera, masks, support_size=size)
            seconds = time.perf_counter() - start
            extra["support_entries"] = sum(len(x) for x in s.supports)
            work = camera if size is None else camera.fit(size)
            extra["pixels"] = work.width * work.height
    return {"seconds": seconds, "peak_gb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20, **extra}


def tracking_worker(views: int) -> dict:
    from trackref3d.tracking import GaussianIdTracker
    from trackref3d.tracking.synthetic import synthetic_supports

    s = synthetic_supports(objects=20, views=views, masks_per_view=20, seed=0)
    inputs_gb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    start = time.perf_counter()
    tracks = GaussianIdTracker().track(s.view_ids, s.detections, s.supports)
    seconds = time.perf_counter() - start
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    return {"seconds": seconds, "peak_gb": peak, "inputs_gb": inputs_gb, "tracks": len(tracks)}


def _run(args: list[str]) -> dict:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    done = subprocess.run([sys.executable, __file__, "--worker", *args], capture_output=True, text=True, env=env)
    if done.returncode != 0:
        raise SystemExit(f"worker {args} failed:\n{done.stderr[-3000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def _slope(xs: list[float], ys: list[float]) -> float:
    lx, ly = [math.log(x) for x in xs], [math.log(y) for y in ys]
    mx, my = sum(lx) / len(lx), sum(ly) / len(ly)
    den = sum((a - mx) ** 2 for a in lx)
    return sum((a - mx) * (b - my) for a, b in zip(lx, ly)) / den if den else float("nan")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tiers", default="33k,250k,1M")
    ap.add_argument("--sizes", default="160x120,480x360,960x720")
    ap.add_argument("--views", default="200,1000", help="view counts of the per-scene tracking rows")
    ap.add_argument("--support-size", type=int, default=320)
    ap.add_argument("--repeats", type=int, default=1, help="best of this many runs per cell")
    ap.add_argument("--quick", action="store_true", help="33k and 1M at 160x120 and 960x720; 200 views")
    ap.add_argument("--worker", nargs="+", help=argparse.SUPPRESS)
    ap.add_argument("--json", help="also write the rows to this file")
    a = ap.parse_args()
    if a.worker:
        if a.worker[0] == "tracking":
            print(json.dumps(tracking_worker(int(a.worker[1]))))
        else:
            stage, tier, size, s = a.worker
            w, h = (int(v) for v in size.split("x"))
            print(json.dumps(worker(stage, tier, w, h, int(s))))
        return
    tiers = ["33k", "1M"] if a.quick else a.tiers.split(",")
    sizes = ["160x120", "960x720"] if a.quick else a.sizes.split(",")
    view_counts = [200] if a.quick else [int(v) for v in a.views.split(",")]
    rows = []
    print(f"{'tier':>5} {'gaussians':>9} {'size':>8} " + " ".join(f"{s.replace('@S', f'@{a.support_size}'):>16}" for s in STAGES))

    def best(stage: str, tier: str, size: str) -> dict:
        return min((_run([stage, tier, size, str(a.support_size)]) for _ in range(a.repeats)), key=lambda r: r["seconds"])

    for tier in tiers:
        load = best("load", tier, sizes[0])  # reading the model does not depend on the image size
        for size in sizes:
            cells = {"load": load, **{stage: best(stage, tier, size) for stage in STAGES[1:]}}
            n = cells["contributions"]["gaussians"]
            rows.append({"tier": tier, "gaussians": n, "size": size, **cells})
            text = " ".join(f"{cells[s]['seconds']:>7.2f}s {cells[s]['peak_gb']:>5.2f}GB" for s in STAGES)
            print(f"{tier:>5} {n:>9,} {size:>8} {text}", flush=True)

    print("\ngrowth exponents (slope of log time; 1 = linear)")
    big_size, big_tier = sizes[-1], tiers[-1]
    for stage in STAGES[1:]:
        by_g = [r for r in rows if r["size"] == big_size]
        by_p = [r for r in rows if r["tier"] == big_tier]
        eg = _slope([r["gaussians"] for r in by_g], [r[stage]["seconds"] for r in by_g]) if len(by_g) > 1 else float("nan")
        pixels = [r[stage].get("pixels", math.prod(int(v) for v in r["size"].split("x"))) for r in by_p]
        ep = _slope(pixels, [r[stage]["seconds"] for r in by_p]) if len(set(pixels)) > 1 else float("nan")
        print(
            f"  {stage.replace('@S', f'@{a.support_size}'):>16}: in Gaussians (at {big_size}) {eg:5.2f}   "
            f"in pixels (at {big_tier}) {ep:5.2f}"
        )

    print("\nper scene: Gaussian-ID tracking of 20 objects x 20 masks per view (synthetic supports)")
    print(f"{'views':>6} {'seconds':>8} {'peak GB':>8} {'inputs GB':>9} {'tracks':>6}")
    track_rows = []
    for v in view_counts:
        r = _run(["tracking", str(v)])
        track_rows.append({"views": v, **r})
        print(f"{v:>6} {r['seconds']:>8.2f} {r['peak_gb']:>8.2f} {r['inputs_gb']:>9.2f} {r['tracks']:>6}", flush=True)
    if a.json:
        Path(a.json).write_text(json.dumps({"cells": rows, "tracking": track_rows}, indent=1))


if __name__ == "__main__":
    main()
