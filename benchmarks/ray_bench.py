"""Throughput of the Ray pipeline's perception: Ray with 1 and 2 workers against a plain loop.

    .venv/bin/python benchmarks/ray_bench.py [--views 50] [--max-new-tokens 40] [--repeats 2]

The backend is CPU-bound real compute: the tiny random Florence-2 (detection, autoregressive
generation) and SAM-2 (box-prompted masks) of the tests, built into a temporary folder and loaded
through the public specs, on the real fox capture (``../shared/data/fox``, 270x480 images).

Measured in one run, side by side (these machines are noisy; each configuration runs
``--repeats`` times, alternating, and its best run counts):

- **plain loop**: this process, no Ray, one torch thread: for each chunk of 4 views the detector,
  then the segmenter (the same stage classes the actors run, without the cache).
- **Ray, N workers**: ``run_label_job`` on a local Ray with N actors per pool (N detectors, N
  segmenters, one torch thread each). Views per second are counted over the scene's perception
  (first chunk submitted to last view done, the ``perception`` timing of the job summary); starting
  Ray and loading the models (once per actor) are not in it, nor is tracking + consensus.

Printed: each configuration's views/s, and the ratios the issue asks for: Ray 2 workers / Ray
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


def plain_loop(scene, det_spec: str, seg_spec: str) -> tuple[float, dict]:
    """Views per second of detect + segment in this process, one thread; and per-stage seconds."""
    torch.set_num_threads(1)
    det, seg = DetectStage(det_spec, batch_size=BATCH, num_cpus=1), SegmentStage(seg_spec, batch_size=BATCH, num_cpus=1)
    views = [v for v in scene.views if v.image_uri]
    chunks = [Chunk(scene.uri, "bench", i // BATCH, tuple(views[i : i + BATCH])) for i in range(0, len(views), BATCH)]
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
    spent["boxes_per_view"] = boxes / len(views)
    return len(views) / (time.perf_counter() - t0), spent


def ray_run(scene_uri: str, det_spec: str, seg_spec: str, workers: int, out: str) -> tuple[float, str]:
    config = LabelJobConfig(out=out, detector=det_spec, segmenter=seg_spec, tracker="none", workers=workers,
                            batch_size=BATCH, cache=False, overwrite=True)  # fmt: skip
    summary = run_label_job([scene_uri], config)
    s = summary.scenes[0]
    return s.views / s.timings["perception"], s.status


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--views", type=int, default=50, help="views of the fox capture to use (it has 50)")
    ap.add_argument("--max-new-tokens", type=int, default=40, help="Florence-2 generation length (the detector's cost)")
    ap.add_argument("--repeats", type=int, default=2, help="runs per configuration; the best counts")
    args = ap.parse_args()

    tmp = Path(tempfile.mkdtemp(prefix="ray-bench-"))
    scene_dir = copy_sample("fox", tmp / "fox")
    if args.views < 50:  # keep the first N frames
        import json

        doc = json.loads((scene_dir / "transforms.json").read_text())
        doc["frames"] = doc["frames"][: args.views]
        (scene_dir / "transforms.json").write_text(json.dumps(doc))
    florence, sam = build_florence2(tmp / "florence2", seed=1), build_sam2(tmp / "sam2")
    det_spec = f"florence2:{florence}?max_new_tokens={args.max_new_tokens}"
    seg_spec = f"sam2:{sam}"
    scene = load_scene(str(scene_dir))
    n = len([v for v in scene.views if v.image_uri])
    print(f"{n} fox views (270x480), tiny random Florence-2 (max_new_tokens={args.max_new_tokens}) + SAM-2, batch {BATCH}, "
          f"{os.cpu_count()} CPU cores, torch {torch.__version__}")  # fmt: skip

    best = {"plain": 0.0, "ray1": 0.0, "ray2": 0.0}
    for r in range(args.repeats):
        vps, spent = plain_loop(scene, det_spec, seg_spec)
        best["plain"] = max(best["plain"], vps)
        print(f"  run {r + 1}: plain loop {vps:.2f} views/s (detect {spent['detect'] / n * 1e3:.0f} ms/view, segment "
              f"{spent['segment'] / n * 1e3:.0f} ms/view, {spent['boxes_per_view']:.1f} boxes/view)", flush=True)  # fmt: skip
        for w in (1, 2):
            vps, status = ray_run(str(scene_dir), det_spec, seg_spec, w, str(tmp / f"out-{w}"))
            best[f"ray{w}"] = max(best[f"ray{w}"], vps)
            print(f"  run {r + 1}: Ray, {w} worker{'s' if w > 1 else ''}: {vps:.2f} views/s (scene {status})", flush=True)

    print()
    print(f"{'configuration':24} {'views/s':>8}")
    for name, label in (("plain", "plain loop (1 thread)"), ("ray1", "Ray, 1 worker"), ("ray2", "Ray, 2 workers")):
        print(f"{label:24} {best[name]:8.2f}")
    print(f"Ray 2 workers / 1 worker: {best['ray2'] / best['ray1']:.2f}x (target >= 1.7)")
    print(f"Ray 1 worker / plain loop: {best['ray1'] / best['plain']:.2f}x (target >= 0.85: at most 15% slower)")


if __name__ == "__main__":
    main()
