"""Noise statistics of the simulated detector on generated SynthRef scenes, per preset and seed.

    .venv/bin/python benchmarks/synth_noise_bench.py [--seeds 5] [--objects 6] [--views 48] [--size 160x120]
                                                     [--workdir DIR] [--presets clean,paper-like,hard]

Generates one scene per seed (into a temporary folder, or ``--workdir``, where published scenes
are reused on the next run), runs ``simulated`` with each preset (detector seed = scene seed) and
prints, per preset, a table of :func:`trackref3d.synth.stats.noise_statistics` per seed and their
mean. Then states whether the ``paper-like`` means meet the calibration targets
(:data:`~trackref3d.synth.stats.PAPER_LIKE_TARGETS`); exit code 1 if they do not.
"""

from __future__ import annotations

import argparse
import math
import shutil
import sys

import numpy as np
from synthref_scenes import add_scene_arguments, image_size, published_scene, scene_root

from trackref3d.synth import load_synthref
from trackref3d.synth.noise import NoiseProfile
from trackref3d.synth.simulated import SimulatedDetector
from trackref3d.synth.stats import PAPER_LIKE_TARGETS, noise_statistics, target_misses

COLUMNS = (
    ("label_accuracy", "acc"),
    ("mean_distinct_labels", "labels/obj"),
    ("recall", "recall>.5"),
    ("false_positives_per_view", "FP/view"),
    ("merge_rate", "merges"),
    ("mean_mask_iou", "mask IoU"),
    ("wrong_label_repeat", "wrong rep"),
)


def _nanmean(values: list[float]) -> float:
    finite = [v for v in values if not math.isnan(v)]
    return float(np.mean(finite)) if finite else float("nan")


def _row(name: str, stats: dict) -> str:
    cells = [f"{stats[k]:>{max(len(h), 6)}.3f}" for k, h in COLUMNS]
    return f"{name:>8}  " + "  ".join(cells) + f"  {stats['detections'] / max(1, stats['views']):>8.2f}"


def _header() -> str:
    return f"{'seed':>8}  " + "  ".join(f"{h:>{max(len(h), 6)}}" for _, h in COLUMNS) + f"  {'dets/view':>8}"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_scene_arguments(ap, seeds_help="scenes 0..N-1 (at least 5 for the targets)")
    ap.add_argument("--presets", default=",".join(NoiseProfile.presets()))
    args = ap.parse_args()
    width, height = image_size(args)
    presets = [p.strip() for p in args.presets.split(",") if p.strip()]
    for p in presets:
        NoiseProfile.preset(p)  # fail early on a typo
    root = scene_root(args, "synth-noise-bench-")
    try:
        scenes, generation = [], []
        for seed in range(args.seeds):
            uri, seconds = published_scene(root, seed, args)
            if seconds is not None:
                generation.append(seconds)
            scenes.append(load_synthref(uri, load_gaussians=False))
        means: dict[str, dict] = {}
        for preset in presets:
            print(f"\n{preset}  ({args.seeds} scenes of {args.objects} objects, {args.views} views, {width}x{height})")
            print(_header())
            rows = []
            for seed, sr in enumerate(scenes):
                det = SimulatedDetector(sr, profile=preset, seed=seed)
                stats = noise_statistics(sr, [det.detect_view(v) for v in sr.view_ids])
                rows.append(stats)
                print(_row(str(seed), stats))
            mean = {k: _nanmean([r[k] for r in rows]) for k in (*(c for c, _ in COLUMNS), "detections", "views")}
            means[preset] = mean
            print(_row("mean", mean))
        if generation:
            # Target: a 6-object, 48-view, 160x120 scene in under 60 s on the 2-core machine.
            print(
                f"\nsynth make: {min(generation):.1f}-{max(generation):.1f} s per scene "
                f"(mean {np.mean(generation):.1f} s; the bound for 6 objects, 48 views, 160x120 is 60 s)"
            )
        if "paper-like" not in means:
            return 0
        if args.seeds < 5:
            print(f"\nnote: the targets are stated over at least 5 seeds; this run has {args.seeds}")
        misses = target_misses(means["paper-like"])
        bands = ", ".join(
            f"{k} in [{lo:g}, {hi:g}]" if math.isfinite(hi) else f"{k} >= {lo:g}" for k, (lo, hi) in PAPER_LIKE_TARGETS.items()
        )
        if misses:
            print(f"\npaper-like targets ({bands}) NOT met:\n  " + "\n  ".join(misses))
            return 1
        print(f"\npaper-like targets met ({bands})")
        return 0
    finally:
        if not args.workdir:
            shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
