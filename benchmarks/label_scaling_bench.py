"""Tracking + consensus time against the number of views (target: 1000 views x 20 masks in under
60 s on one core, growing about linearly).

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/label_scaling_bench.py [--views 250,500,1000] [--masks 20]

The detections are synthetic (:func:`trackref3d.tracking.synthetic.synthetic_supports`: 20 objects
orbited by the camera, leaving and re-entering the view, with misses, duplicates, merges and false
positives), so the sizes go past any rendered scene. Each object gets a SynthRef category and its
labels follow the ``paper-like`` label chains of :mod:`trackref3d.synth.noise`; masks are boxes in
a 120x160 image whose area follows the support size. The Gaussian-ID tracker then runs on the
supports and the full consensus (clustering with the packaged MiniLM, voting, keyframes, aliases,
geometry descriptions) on its tracks. Printed: seconds per stage (wall and CPU of this process),
the ratios between sizes, and whether 1000 views stay under 60 s.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

from trackref3d.consensus import run_consensus
from trackref3d.perception import load_text_encoder
from trackref3d.perception.records import ViewDetections
from trackref3d.rle import encode
from trackref3d.synth.categories import CATEGORIES
from trackref3d.synth.noise import NoiseProfile, label_chain, label_distribution
from trackref3d.tracking import GaussianIdTracker
from trackref3d.tracking.synthetic import synthetic_supports

HEIGHT, WIDTH = 120, 160


def labelled(synth, seed: int = 0) -> dict[str, ViewDetections]:
    """The synthetic detections with paper-like labels, scores and box masks."""
    rng = np.random.default_rng(seed)
    profile = NoiseProfile.preset("paper-like")
    names = sorted(CATEGORIES)
    n_views = len(synth.view_ids)
    objects = sorted({int(o) for gt in synth.ground_truth.values() for o in gt if o > 0})
    chains = {}
    for o in objects:
        choices, _, p = label_distribution(names[o % len(names)], profile)
        chains[o] = [choices[i] for i in label_chain(p, n_views, profile.label_persistence, rng)]
    out = {}
    for t, vid in enumerate(synth.view_ids):
        gt, sups = synth.ground_truth[vid], synth.supports[vid].supports
        labels, boxes, masks = [], [], []
        for o, sup in zip(gt, sups):
            if o > 0:
                labels.append(chains[int(o)][t])
            else:
                fp_labels, _, p = label_distribution(names[int(rng.integers(len(names)))], profile)
                labels.append(fp_labels[int(rng.choice(len(fp_labels), p=p))])
            side = int(np.clip(np.sqrt(len(sup)), 2, 40))
            x, y = int(rng.integers(0, WIDTH - side)), int(rng.integers(0, HEIGHT - side))
            m = np.zeros((HEIGHT, WIDTH), bool)
            m[y : y + side, x : x + side] = True
            boxes.append((x, y, x + side, y + side))
            masks.append(encode(m))
        scores = rng.uniform(0.3, 0.95, len(labels)).astype(np.float32)
        out[vid] = ViewDetections(
            vid, (HEIGHT, WIDTH), np.array(boxes, np.float32).reshape(-1, 4), tuple(labels), scores, tuple(masks)
        )
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--views", default="250,500,1000")
    ap.add_argument("--masks", type=int, default=20)
    args = ap.parse_args()
    sizes = [int(v) for v in args.views.split(",")]
    if os.environ.get("OMP_NUM_THREADS") != "1":
        print("note: set OMP_NUM_THREADS=1 to measure on one core")
    encoder = load_text_encoder("minilm")
    image = np.full((HEIGHT, WIDTH, 3), 128, np.uint8)
    warm = synthetic_supports(views=10, masks_per_view=args.masks)
    run_consensus(
        GaussianIdTracker().track(warm.view_ids, labelled(warm), warm.supports, means=warm.means),
        labelled(warm),
        encoder=encoder,
        images=lambda v: image,
    )  # (imports, the encoder's first call)
    rows = {}
    print(f"{'views':>6} {'masks':>7} {'tracks':>7} {'track s':>8} {'consensus s':>12} {'total s':>8} {'CPU s':>7}")
    for n in sizes:
        synth = synthetic_supports(views=n, masks_per_view=args.masks)
        dets = labelled(synth)
        wall, cpu = time.perf_counter(), time.process_time()
        tracks = GaussianIdTracker().track(synth.view_ids, dets, synth.supports, means=synth.means)
        t_track = time.perf_counter() - wall
        cons = run_consensus(tracks, dets, encoder=encoder, images=lambda v: image)
        total, total_cpu = time.perf_counter() - wall, time.process_time() - cpu
        rows[n] = total
        print(
            f"{n:>6} {sum(len(d) for d in dets.values()):>7} {len(tracks):>7} {t_track:>8.2f} {total - t_track:>12.2f} "
            f"{total:>8.2f} {total_cpu:>7.2f}"
        )
        del cons
    for a, b in zip(sizes, sizes[1:]):
        print(f"ratio {b}/{a} views: time x{rows[b] / rows[a]:.2f} (linear: x{b / a:.2f})")
    if 1000 in rows:
        ok = rows[1000] < 60
        print(f"1000 views x {args.masks} masks: {rows[1000]:.1f} s ({'under' if ok else 'NOT under'} 60 s)")
        return 0 if ok else 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
