"""Per-view time of the perception backends on tiny random models (CPU, and CUDA if present).

    .venv/bin/python benchmarks/perception_bench.py [--views 8] [--max-new-tokens 40]

Builds the tiny Florence-2 / SAM-2 used by the tests into a temporary folder, loads them
through the public specs and times detect, segment and caption per view on real fox images.
Absolute numbers say little about real checkpoints (the models are a few hundred thousand
parameters); the ratios (batch 4 vs batch 1, CUDA vs CPU) are what to look at.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from trackref3d.perception import load_captioner, load_detector, load_segmenter  # noqa: E402
from trackref3d.scene import load_scene  # noqa: E402

from perception_models import build_florence2, build_sam2  # noqa: E402
from sample_data import sample  # noqa: E402


def per_view(fn, n_views: int, repeats: int = 3) -> float:
    fn()  # warm-up
    best = float("inf")
    for _ in range(repeats):
        if torch.cuda.is_available():
            torch.cuda.synchronize()
        t = time.perf_counter()
        fn()
        if torch.cuda.is_available():
            torch.cuda.synchronize()
        best = min(best, time.perf_counter() - t)
    return best / n_views


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--views", type=int, default=8)
    ap.add_argument("--max-new-tokens", type=int, default=40)
    ap.add_argument("--repeats", type=int, default=5, help="timed runs per measurement; the fastest counts")
    args = ap.parse_args()
    scene = load_scene(str(sample("fox")))
    images = [scene.load_image(i) for i in range(args.views)]
    ids = [v.view_id for v in scene.views[: args.views]]
    boxes = np.array([[20, 40, 150, 300], [100, 200, 260, 470], [0, 0, 270, 480]], np.float32)
    mask = np.zeros(images[0].shape[:2], bool)
    mask[100:300, 50:200] = True
    tmp = Path(tempfile.mkdtemp(prefix="perception-bench-"))
    florence, sam = build_florence2(tmp / "florence2", seed=1), build_sam2(tmp / "sam2")
    devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    print(
        f"{args.views} fox views (270x480), tiny random models, torch {torch.__version__}, {torch.get_num_threads()} CPU threads"
    )
    results: dict[tuple[str, str], float] = {}
    for dev in devices:
        for bs in (1, 4):
            det = load_detector(f"florence2:{florence}?max_new_tokens={args.max_new_tokens}&batch_size={bs}", device=dev)
            results[(dev, f"detect bs={bs}")] = per_view(lambda d=det: d.detect(images, ids), len(images), args.repeats)
            seg = load_segmenter(f"sam2:{sam}?batch_size={bs}", device=dev)
            results[(dev, f"segment 3 boxes bs={bs}")] = per_view(
                lambda s=seg: s.segment_batch(images, [boxes] * len(images)), len(images), args.repeats
            )
        cap = load_captioner(f"florence2:{florence}?max_new_tokens={args.max_new_tokens}", device=dev)
        results[(dev, "caption (3 prompts)")] = per_view(
            lambda c=cap: c.describe_batch([(im, mask, None) for im in images]), len(images), args.repeats
        )
    print(f"{'device':7} {'stage':24} {'ms/view':>9}")
    for (dev, stage), t in results.items():
        print(f"{dev:7} {stage:24} {t * 1e3:9.1f}")
    for dev in devices:
        for stage in ("detect", "segment 3 boxes"):
            r = results[(dev, f"{stage} bs=1")] / results[(dev, f"{stage} bs=4")]
            print(f"{dev}: {stage} batch 4 is {r:.2f}x the per-view throughput of batch 1")
    if "cuda" in devices:
        for stage in [s for d, s in results if d == "cpu"]:
            print(f"cuda vs cpu, {stage}: {results[('cpu', stage)] / results[('cuda', stage)]:.2f}x")


if __name__ == "__main__":
    main()
