"""Throughput of the Ray pipeline's perception: Ray with 1 and 2 workers against a plain loop.

    .venv/bin/python benchmarks/ray_bench.py [--scenes 3] [--max-new-tokens 256] [--repeats 2]

The backend is CPU-bound real compute: the tiny random Florence-2 (detection, autoregressive
generation) and SAM-2 (box-prompted masks) of the tests, built into a temporary folder and loaded
through the public specs, on the real fox capture (``../shared/data/fox``, 50 views at 270x480),
its frames repeated ``--copies`` times under new names into one scene (so that one scene's
tracking and consensus do not share the two cores with the others' perception while it is timed). ``--max-new-tokens`` sets the detector's generation length and with it the balance of the
two stages: at 256 detection costs about 8x segmentation, as generation dominates a real
Florence-2; at 40 the two cost about the same (see the note at the end of the output).

Measured in one run, side by side (these machines are noisy; each configuration runs
``--repeats`` times, alternating, and its best run counts):

- **plain loop**: this process, no Ray, one torch thread: for each chunk of 4 views the detector,
  then the segmenter (the same stage classes the actors run, without the cache).
- **two plain loops**: two processes, each the plain loop over every other chunk, started together:
  what the two cores give without Ray, so the ceiling of the scaling ratio on this machine.
- **Ray, N workers**: ``run_label_job`` on a local Ray with N actors per pool (N detectors, N
  segmenters, one torch thread each), ``pipeline_depth`` 1 (a worker's chunk goes detector, then
  segmenter, before it takes the next); and 1 worker at depth 2 (its detector starts the next chunk
  while its segmenter works), the overlap a shared GPU wants, printed for comparison. Views per second are counted over the
  job's perception span (first perception call sent to last one answered, the summary's
  ``perception_views_per_second``); starting Ray and loading the models (once per actor) are not in
  it, nor is tracking + consensus (the finish tasks of early scenes do overlap it).

Printed: each configuration's views/s, and two ratios: Ray 2 workers / Ray
1 worker (scaling) and Ray 1 worker / plain loop (overhead; above 1 means Ray is faster, which
happens because the detector and segmenter pools work on different chunks at once).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_HUB_DISABLE_PROGRESS_BARS", "1")

import torch  # noqa: E402

from trackref3d.pipeline import LabelJobConfig, run_label_job  # noqa: E402
from trackref3d.pipeline.stages import Chunk, DetectStage, SegmentStage  # noqa: E402
from trackref3d.scene import load_scene  # noqa: E402

from perception_models import build_florence2, build_sam2  # noqa: E402
from sample_data import copy_sample  # noqa: E402

BATCH = 4


def plain_loop(scenes, det_spec: str, seg_spec: str) -> tuple[float, dict]:
    """Views per second of detect + segment in this process, one thread; and per-stage seconds."""
    torch.set_num_threads(1)
    det, seg = DetectStage(det_spec, batch_size=BATCH, num_cpus=1), SegmentStage(seg_spec, batch_size=BATCH, num_cpus=1)
    chunks, views = [], []
    for scene in scenes:
        mine = [v for v in scene.views if v.image_uri]
        views += mine
        chunks += [Chunk(scene.uri, "bench", i // BATCH, tuple(mine[i : i + BATCH])) for i in range(0, len(mine), BATCH)]
    spent = {"detect": 0.0, "segment": 0.0}
    boxes = 0
    t0 = time.perf_counter()
    for c in chunks:
        t = time.perf_counter()
        out = det(c)
        spent["detect"] += time.perf_counter() - t
        t = time.perf_counter()
        seg(c, out.detections)
        spent["segment"] += time.perf_counter() - t
        boxes += sum(len(d) for d in out.detections)
    spent["views"] = len(views)
    spent["boxes_per_view"] = boxes / len(views)
    return len(views) / (time.perf_counter() - t0), spent


def _half_loop(scene_uri: str, det_spec: str, seg_spec: str, half: int, barrier) -> float:
    """One of two plain loops run side by side (a process each): views/s over its half of the chunks."""
    torch.set_num_threads(1)
    scene = load_scene(scene_uri)
    det, seg = DetectStage(det_spec, batch_size=BATCH, num_cpus=1), SegmentStage(seg_spec, batch_size=BATCH, num_cpus=1)
    views = [v for v in scene.views if v.image_uri]
    chunks = [Chunk(scene.uri, "bench", i // BATCH, tuple(views[i : i + BATCH])) for i in range(0, len(views), BATCH)][half::2]
    barrier.wait()  # models loaded in both: start together
    t0 = time.perf_counter()
    for c in chunks:
        seg(c, det(c).detections)
    return sum(len(c.views) for c in chunks) / (time.perf_counter() - t0)


def two_plain_loops(scene_uri: str, det_spec: str, seg_spec: str) -> float:
    """Views/s of two plain loops in two processes at once: what two cores give without Ray."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    ctx = mp.get_context("spawn")
    with ctx.Manager() as manager, ProcessPoolExecutor(2, mp_context=ctx) as pool:
        barrier = manager.Barrier(2)
        futures = [pool.submit(_half_loop, scene_uri, det_spec, seg_spec, h, barrier) for h in (0, 1)]
        return sum(f.result() for f in futures)


def repeated_fox(dst: Path, copies: int) -> Path:
    """One scene of the fox capture's frames repeated ``copies`` times (images copied under new names)."""
    import json
    import shutil

    src = copy_sample("fox", dst.parent / "fox-src")
    doc = json.loads((src / "transforms.json").read_text())
    (dst / "images").mkdir(parents=True, exist_ok=True)
    frames = []
    for c in range(copies):
        for f in doc["frames"]:
            name = f"images/c{c}_{Path(f['file_path']).name}"
            shutil.copyfile(src / f["file_path"], dst / name)
            frames.append({**f, "file_path": name})
    (dst / "transforms.json").write_text(json.dumps({**doc, "frames": frames}))
    return dst


def ray_run(scene_uris: list[str], det_spec: str, seg_spec: str, workers: int, out: str, depth: int = 1) -> tuple[float, str]:
    config = LabelJobConfig(
        out=out,
        detector=det_spec,
        segmenter=seg_spec,
        tracker="none",
        workers=workers,
        pipeline_depth=depth,
        batch_size=BATCH,
        cache=False,
        overwrite=True,
    )
    summary = run_label_job(scene_uris, config)
    t = summary.totals()
    return t["perception_views_per_second"], f"{t['published']} of {t['scenes']} scenes published"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--copies", type=int, default=3, help="times the 50 fox frames are repeated in the scene")
    ap.add_argument("--max-new-tokens", type=int, default=256, help="Florence-2 generation length (the detector's cost)")
    ap.add_argument("--repeats", type=int, default=2, help="runs per configuration; the best counts")
    args = ap.parse_args()

    tmp = Path(tempfile.mkdtemp(prefix="ray-bench-"))
    scene_dirs = [repeated_fox(tmp / "scenes" / "fox", args.copies)]
    florence, sam = build_florence2(tmp / "florence2", seed=1), build_sam2(tmp / "sam2")
    det_spec = f"florence2:{florence}?max_new_tokens={args.max_new_tokens}"
    seg_spec = f"sam2:{sam}"
    scenes = [load_scene(str(d)) for d in scene_dirs]
    n = sum(len([v for v in s.views if v.image_uri]) for s in scenes)
    print(
        f"{args.copies} x 50 fox views (270x480) = {n} views, tiny random Florence-2 "
        f"(max_new_tokens={args.max_new_tokens}) + SAM-2, batch {BATCH}, {os.cpu_count()} CPU cores, torch {torch.__version__}"
    )

    best = {"plain": 0.0, "ray1": 0.0, "ray2": 0.0, "ray1d2": 0.0, "plain2": 0.0}
    for r in range(args.repeats):
        vps, spent = plain_loop(scenes, det_spec, seg_spec)
        best["plain"] = max(best["plain"], vps)
        print(
            f"  run {r + 1}: plain loop {vps:.2f} views/s (detect {spent['detect'] / n * 1e3:.0f} ms/view, segment "
            f"{spent['segment'] / n * 1e3:.0f} ms/view, {spent['boxes_per_view']:.1f} boxes/view)",
            flush=True,
        )
        for w in (1, 2):
            vps, status = ray_run([str(d) for d in scene_dirs], det_spec, seg_spec, w, str(tmp / f"out-{w}"))
            best[f"ray{w}"] = max(best[f"ray{w}"], vps)
            print(f"  run {r + 1}: Ray, {w} worker{'s' if w > 1 else ''}: {vps:.2f} views/s ({status})", flush=True)
        vps = two_plain_loops(str(scene_dirs[0]), det_spec, seg_spec)
        best["plain2"] = max(best["plain2"], vps)
        print(f"  run {r + 1}: two plain loops in two processes: {vps:.2f} views/s", flush=True)
        vps, status = ray_run([str(d) for d in scene_dirs], det_spec, seg_spec, 1, str(tmp / "out-1d2"), depth=2)
        best["ray1d2"] = max(best["ray1d2"], vps)
        print(f"  run {r + 1}: Ray, 1 worker, pipeline depth 2: {vps:.2f} views/s ({status})", flush=True)

    print()
    print(f"{'configuration':24} {'views/s':>8}")
    rows = (
        ("plain", "plain loop (1 thread)"),
        ("ray1", "Ray, 1 worker"),
        ("ray2", "Ray, 2 workers"),
        ("ray1d2", "Ray, 1 worker, depth 2"),
        ("plain2", "2 plain loops, 2 procs"),
    )
    for name, label in rows:
        print(f"{label:24} {best[name]:8.2f}")
    print(f"Ray 2 workers / 1 worker: {best['ray2'] / best['ray1']:.2f}x (target >= 1.7)")
    print(f"Ray 1 worker / plain loop: {best['ray1'] / best['plain']:.2f}x (target >= 0.85: at most 15% slower)")
    print(
        f"two plain loops side by side / one: {best['plain2'] / best['plain']:.2f}x (what the 2 cores give without Ray: "
        f"the ceiling of the scaling ratio here); Ray 2 workers / two plain loops: {best['ray2'] / best['plain2']:.2f}x"
    )
    print(
        f"Ray 1 worker at pipeline depth 2 / depth 1: {best['ray1d2'] / best['ray1']:.2f}x (its stages overlap on the two cores)"
    )


if __name__ == "__main__":
    main()
