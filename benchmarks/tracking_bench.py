"""Tracking quality on SynthRef and the Gaussian-ID tracker's running time at scale.

    .venv/bin/python benchmarks/tracking_bench.py [--seeds 5] [--objects 6] [--views 48] [--size 160x120]
                                                  [--workdir DIR] [--scale 250,500,1000] [--skip-scenes | --skip-scale]
                                                  [--support-size 80,120 | --long 200,1000 | --versus]

1. **Quality.** One SynthRef scene per seed (generated into a temporary folder, or ``--workdir``,
   where published scenes are reused; about 25-45 s each), ``simulated`` detections with the
   ``paper-like`` profile (detector seed = scene seed), then :class:`GaussianIdTracker` (supports
   rendered from the scene's Gaussians) and :class:`FlowTracker` on the same detections. Prints
   per seed and on average IDF1, ID switches, purity and fragmentation
   (:mod:`trackref3d.tracking.metrics`), with the oracle's IDF1 (ground-truth tracks, false
   positives as singletons: the ceiling the detections allow). States whether the Gaussian
   tracker's mean IDF1 is at least 0.9 and above the flow tracker's (the targets); exit code 1 if not.
   With ``--support-size S[,S...]`` the quality part compares working resolutions instead: per seed, the
   Gaussian tracker with supports at full resolution and at each long side ``S`` (pixels;
   :func:`~trackref3d.tracking.supports.scene_supports`), side by side: IDF1, the supports' seconds
   and the supervision label accuracy of the full consensus on those tracks (clustering + voting, no
   descriptions; as ``benchmarks/consensus_bench.py`` computes it). Target: IDF1 and accuracy within
   0.01 of full resolution on average; exit code 1 if not.
   With ``--versus`` it compares the tracker as it was before its long-capture rules (``part_threshold=None,
   merge_overlap=0``: :data:`BEFORE`) with today's defaults on the same supports: per seed IDF1,
   fragmentation and the supervision label accuracy of the full consensus (as with ``--support-size``).
   Target: the accuracy not below the former tracker's by more than 0.005 on average; exit code 1 if not.
   With ``--long N[,N...]`` it measures long captures instead (:func:`long_captures`): per seed one
   SynthRef room of ``--objects`` objects (12 for the target) with as many views as the largest ``N``;
   ``N`` views are every ``max / N``-th view of it, which are the cameras an ``N``-view scene has (the
   orbit places view ``i`` at ``i / views`` of the turn), with the detections and supports of those
   views. The tracker before its long-capture rules and today's, side by side: IDF1, purity,
   fragmentation, ID switches and tracks per object (:mod:`trackref3d.tracking.metrics`), and the
   tracker's seconds per view. Targets at every ``N``: fragmentation <= 1.2, IDF1 >= 0.95, purity
   >= 0.98, and tracks per object not growing from the smallest ``N`` to the largest (by more than
   0.05); exit code 1 if not. The detections and supports of each scene are kept in ``--workdir``
   (``inputs-*.pkl``) and reused by later runs.
2. **Scale.** :func:`~trackref3d.tracking.synthetic.synthetic_supports` with 20 objects and 20
   masks per view for each ``--scale`` view count; times ``GaussianIdTracker.track`` alone on one
   core (the supports are inputs) and prints the time ratios between consecutive sizes (about 2
   for doubling when the time grows linearly). Target: tracking plus consensus for 1000 views
   x 20 masks in under 60 s; this aims at under 20 s for tracking.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")  # one core, before numpy and torch load their thread pools

import argparse  # noqa: E402
import math  # noqa: E402
import pickle  # noqa: E402
import shutil  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402
from synthref_scenes import add_scene_arguments, image_size, published_scene, scene_root  # noqa: E402

from trackref3d.synth import SimulatedDetector, load_synthref  # noqa: E402
from trackref3d.synth.oracle import oracle_tracks, synthref_ground_truth  # noqa: E402
from trackref3d.tracking import FlowTracker, GaussianIdTracker, tracking_metrics  # noqa: E402
from trackref3d.tracking.supports import scene_supports  # noqa: E402
from trackref3d.tracking.synthetic import synthetic_supports  # noqa: E402

IDF1_TARGET = 0.9
#: The Gaussian-ID tracker's options before its long-capture rules (the part rule, shared views in a merge).
BEFORE: dict[str, Any] = {"part_threshold": None, "merge_overlap": 0, "merged_share": None}
ACCURACY_TOLERANCE = 0.005
LONG_TARGETS = {"fragmentation": 1.2, "idf1": 0.95, "purity": 0.98}
LONG_GROWTH_TOLERANCE = 0.05
SUPPORT_SIZE_TOLERANCE = 0.01
SCALE_AIM_S = 20.0
COLUMNS = (
    ("idf1", "IDF1", ".3f"),
    ("id_switches", "IDsw", "d"),
    ("purity", "purity", ".3f"),
    ("fragmentation", "frag", ".2f"),
    ("tracks", "tracks", "d"),
)


def _cells(m: dict) -> str:
    return "  ".join(f"{m[k]:>{max(len(h), 6)}{'.2f' if isinstance(m[k], float) and f == 'd' else f}}" for k, h, f in COLUMNS)


def _header() -> str:
    one = "  ".join(f"{h:>{max(len(h), 6)}}" for _, h, _ in COLUMNS)
    return f"{'seed':>6}  {'gaussian: ' + one}   |  {'flow: ' + one}  |  {'oracle':>6}  {'support s':>9}  {'track s':>7}"


def _mean(rows: list[dict]) -> dict:
    return {k: float(np.nanmean([r[k] for r in rows])) for k, _, _ in COLUMNS}


def _seed_inputs(root: Path, seed: int, args):
    """``(scene, detections, ground truth)`` of one seed: the published SynthRef scene, its
    ``paper-like`` simulated detections (detector seed = scene seed) and their ground-truth tracks."""
    sr = load_synthref(published_scene(root, seed, args)[0])
    detector = SimulatedDetector(sr, profile="paper-like", seed=seed)
    dets = {v: detector.detect_view(v) for v in sr.view_ids}
    return sr, dets, synthref_ground_truth(sr, dets)


def quality(args, root: Path) -> bool:
    width, height = image_size(args)
    print(
        f"quality: {args.seeds} SynthRef scenes of {args.objects} objects, {args.views} views, {width}x{height}, "
        f"paper-like detections\n{_header()}"
    )
    gauss_rows, flow_rows, oracle, wins = [], [], [], 0
    for seed in range(args.seeds):
        sr, dets, gt = _seed_inputs(root, seed, args)
        g = GaussianIdTracker().track_scene(sr.scene, dets)
        f = FlowTracker().track(sr.view_ids, dets, sr.scene)
        o = oracle_tracks(sr.view_ids, dets, gt)
        mg, mf = tracking_metrics(g, gt), tracking_metrics(f, gt)
        gauss_rows.append(mg)
        flow_rows.append(mf)
        oracle.append(tracking_metrics(o, gt)["idf1"])
        wins += mg["idf1"] > mf["idf1"]
        print(
            f"{seed:>6}  {'':>10}{_cells(mg)}   |  {'':>6}{_cells(mf)}  |  {oracle[-1]:>6.3f}  "
            f"{g.stats['supports_s']:>9.1f}  {g.stats['seconds']:>7.2f}",
            flush=True,
        )
    mg, mf = _mean(gauss_rows), _mean(flow_rows)
    print(f"{'mean':>6}  {'':>10}{_cells(mg)}   |  {'':>6}{_cells(mf)}  |  {np.mean(oracle):>6.3f}")
    ok = mg["idf1"] >= IDF1_TARGET and mg["idf1"] > mf["idf1"]
    verdict = "met" if ok else "NOT met"
    print(
        f"\nGaussianIdTracker mean IDF1 {mg['idf1']:.3f} (target >= {IDF1_TARGET}), FlowTracker {mf['idf1']:.3f}; "
        f"Gaussian better on {wins}/{args.seeds} seeds: target {verdict}"
    )
    if args.seeds < 5:
        print(f"note: the target is stated over at least 5 seeds; this run has {args.seeds}")
    return ok


def compare_support_sizes(args, root: Path) -> bool:
    """The Gaussian tracker at full resolution and at each ``--support-size``, side by side (module docstring)."""
    from consensus_bench import accuracy
    from consensus_bench import oracle_tracks as object_of_detections

    from trackref3d.consensus import ConsensusConfig, normalize_label, run_consensus
    from trackref3d.perception import load_text_encoder

    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    sizes = [int(v) for v in args.support_size.split(",") if v.strip()]
    encoder = load_text_encoder("minilm")
    width, height = image_size(args)
    names = ["full", *(f"S={n}" for n in sizes)]
    print(
        f"support sizes: {args.seeds} SynthRef scenes of {args.objects} objects, {args.views} views, {width}x{height}, "
        f"paper-like detections; Gaussian tracker at full resolution and at long side S (pixels)"
    )
    print(
        f"{'seed':>6}  "
        + "  ".join(f"{'IDF1 ' + n:>11}" for n in names)
        + "  |  "
        + "  ".join(f"{'acc ' + n:>10}" for n in names)
        + "  |  "
        + "  ".join(f"{'sup s ' + n:>11}" for n in names)
    )
    idf1: dict[str, list[float]] = {n: [] for n in names}
    acc: dict[str, list[float]] = {n: [] for n in names}
    secs: dict[str, list[float]] = {n: [] for n in names}
    for seed in range(args.seeds):
        sr, dets, gt = _seed_inputs(root, seed, args)
        _, obj_of = object_of_detections(sr, dets)
        raw_labels = {normalize_label(lab) for d in dets.values() for lab in d.labels}
        cfg = ConsensusConfig(descriptions=False, aliases=False)
        for name, size in zip(names, [None, *sizes]):
            ts = GaussianIdTracker().track_scene(sr.scene, dets, support_size=size)
            idf1[name].append(tracking_metrics(ts, gt)["idf1"])
            acc[name].append(accuracy(run_consensus(ts, dets, encoder=encoder, config=cfg), sr, obj_of, raw_labels))
            secs[name].append(ts.stats["supports_s"])
        print(
            f"{seed:>6}  "
            + "  ".join(f"{idf1[n][-1]:>11.3f}" for n in names)
            + "  |  "
            + "  ".join(f"{acc[n][-1]:>10.3f}" for n in names)
            + "  |  "
            + "  ".join(f"{secs[n][-1]:>11.1f}" for n in names),
            flush=True,
        )
    mean = {k: {n: float(np.mean(v[n])) for n in names} for k, v in (("idf1", idf1), ("acc", acc), ("secs", secs))}
    print(
        f"{'mean':>6}  "
        + "  ".join(f"{mean['idf1'][n]:>11.3f}" for n in names)
        + "  |  "
        + "  ".join(f"{mean['acc'][n]:>10.3f}" for n in names)
        + "  |  "
        + "  ".join(f"{mean['secs'][n]:>11.1f}" for n in names)
    )
    ok = True
    for n in names[1:]:
        d_idf1, d_acc = mean["idf1"][n] - mean["idf1"]["full"], mean["acc"][n] - mean["acc"]["full"]
        met = abs(d_idf1) <= SUPPORT_SIZE_TOLERANCE and abs(d_acc) <= SUPPORT_SIZE_TOLERANCE
        ok &= met
        print(
            f"{n}: IDF1 {d_idf1:+.3f}, supervision label accuracy {d_acc:+.3f} vs full resolution; supports "
            f"{mean['secs']['full'] / max(mean['secs'][n], 1e-9):.2f}x faster (target within {SUPPORT_SIZE_TOLERANCE}: "
            f"{'met' if met else 'NOT met'})"
        )
    return ok


def _supported_inputs(root: Path, seed: int, args) -> dict:
    """One seed's scene inputs with every view's supports (full resolution, ``csr`` on the CPU):
    ``view_ids``, ``detections``, ``gt`` and ``supports``, kept in ``root`` and reused."""
    width, height = image_size(args)
    cache = root / f"inputs-s{seed}-o{args.objects}-v{args.views}-{width}x{height}.pkl"
    if cache.exists():
        return pickle.loads(cache.read_bytes())
    sr, dets, gt = _seed_inputs(root, seed, args)
    t = time.perf_counter()
    sups = scene_supports(sr.scene, dets, method="csr")
    print(f"supports of seed {seed}: {time.perf_counter() - t:.1f} s", flush=True)
    out = {"view_ids": list(sr.view_ids), "detections": dets, "gt": gt, "supports": sups}
    cache.write_bytes(pickle.dumps(out))
    return out


def _tracked(options: dict, inputs: dict, view_ids: list[str]) -> tuple[dict, float]:
    """``(metrics, seconds)`` of the Gaussian tracker with ``options`` on the views ``view_ids`` of ``inputs``."""
    sub = lambda d: {v: d[v] for v in view_ids if v in d}  # noqa: E731
    t = time.perf_counter()
    ts = GaussianIdTracker(**options).track(view_ids, sub(inputs["detections"]), sub(inputs["supports"]))
    return tracking_metrics(ts, sub(inputs["gt"])), time.perf_counter() - t


LONG_COLUMNS = (
    ("idf1", "IDF1", ".3f"),
    ("purity", "purity", ".3f"),
    ("fragmentation", "frag", ".2f"),
    ("id_switches", "IDsw", ".1f"),
    ("tracks_per_object", "trk/obj", ".2f"),
    ("tracks", "tracks", ".1f"),
)


def long_captures(args, root: Path) -> bool:
    """The tracker before its long-capture rules and today's on long captures (module docstring)."""
    counts = sorted(int(v) for v in args.long.split(",") if v.strip())
    args.views = counts[-1]
    if any(counts[-1] % n for n in counts):
        raise SystemExit(f"--long: every view count must divide the largest ({counts[-1]})")
    width, height = image_size(args)
    print(
        f"long captures: {args.seeds} SynthRef rooms of {args.objects} objects, {counts[-1]} views at {width}x{height}, "
        f"paper-like detections; N views = every {counts[-1]}/N-th; 'before': {BEFORE}"
    )
    head = "  ".join(f"{h:>7}" for _, h, _ in LONG_COLUMNS)
    print(f"{'seed':>4}  {'views':>5}  {'tracker':>7}  {head}  {'ms/view':>7}")
    rows: dict[tuple[int, str], list[dict]] = {}
    for seed in range(args.seeds):
        inputs = _supported_inputs(root, seed, args)
        for n in counts:
            view_ids = inputs["view_ids"][:: counts[-1] // n]
            for name, options in (("before", BEFORE), ("now", {})):
                m, secs = _tracked(options, inputs, view_ids)
                m["ms_per_view"] = 1000 * secs / len(view_ids)
                rows.setdefault((n, name), []).append(m)
                cells = "  ".join(f"{m[k]:>7{f}}" for k, _, f in LONG_COLUMNS)
                print(f"{seed:>4}  {n:>5}  {name:>7}  {cells}  {m['ms_per_view']:>7.1f}", flush=True)
    mean = {
        key: {k: float(np.mean([r[k] for r in v])) for k in (*(c for c, _, _ in LONG_COLUMNS), "ms_per_view")}
        for key, v in rows.items()
    }
    print(f"\nmeans over seeds 0-{args.seeds - 1}")
    print(f"{'views':>5}  {'tracker':>7}  {head}  {'ms/view':>7}")
    for n in counts:
        for name in ("before", "now"):
            m = mean[(n, name)]
            print(f"{n:>5}  {name:>7}  " + "  ".join(f"{m[k]:>7{f}}" for k, _, f in LONG_COLUMNS) + f"  {m['ms_per_view']:>7.1f}")
    ok = True
    for n in counts:
        m = mean[(n, "now")]
        met = m["fragmentation"] <= LONG_TARGETS["fragmentation"] and all(m[k] >= LONG_TARGETS[k] for k in ("idf1", "purity"))
        ok &= met
        print(
            f"{n} views: fragmentation {m['fragmentation']:.2f} (<= 1.2), IDF1 {m['idf1']:.3f} (>= 0.95), purity "
            f"{m['purity']:.3f} (>= 0.98): {'met' if met else 'NOT met'}"
        )
    grow = mean[(counts[-1], "now")]["tracks_per_object"] - mean[(counts[0], "now")]["tracks_per_object"]
    ok &= grow <= LONG_GROWTH_TOLERANCE
    print(
        f"tracks per object from {counts[0]} to {counts[-1]} views: {grow:+.2f} (not growing: "
        f"{'met' if grow <= LONG_GROWTH_TOLERANCE else 'NOT met'})"
    )
    if args.seeds < 5:
        print(f"note: the targets are stated over seeds 0-4; this run has {args.seeds}")
    return ok


def versus(args, root: Path) -> bool:
    """IDF1, fragmentation and supervision label accuracy before and after the long-capture rules (module docstring)."""
    from consensus_bench import accuracy
    from consensus_bench import oracle_tracks as object_of_detections

    from trackref3d.consensus import ConsensusConfig, normalize_label, run_consensus
    from trackref3d.perception import load_text_encoder

    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    encoder = load_text_encoder("minilm")
    width, height = image_size(args)
    print(
        f"before vs now: {args.seeds} SynthRef scenes of {args.objects} objects, {args.views} views, {width}x{height}, "
        f"paper-like detections; 'before': {BEFORE}"
    )
    print(
        f"{'seed':>6}  {'IDF1 before':>11}  {'IDF1 now':>8}  {'frag before':>11}  {'frag now':>8}  {'acc before':>10}  {'acc now':>7}"
    )
    got: dict[str, list[tuple[float, float, float]]] = {"before": [], "now": []}
    cfg = ConsensusConfig(descriptions=False, aliases=False)
    for seed in range(args.seeds):
        sr = load_synthref(published_scene(root, seed, args)[0])
        inputs = _supported_inputs(root, seed, args)
        dets = inputs["detections"]
        _, obj_of = object_of_detections(sr, dets)
        raw_labels = {normalize_label(lab) for d in dets.values() for lab in d.labels}
        for name, options in (("before", BEFORE), ("now", {})):
            ts = GaussianIdTracker(**options).track(inputs["view_ids"], dets, inputs["supports"])
            m = tracking_metrics(ts, inputs["gt"])
            acc = accuracy(run_consensus(ts, dets, encoder=encoder, config=cfg), sr, obj_of, raw_labels)
            got[name].append((m["idf1"], m["fragmentation"], acc))
        (ib, fb, ab), (i_n, fn, an) = got["before"][-1], got["now"][-1]
        print(f"{seed:>6}  {ib:>11.3f}  {i_n:>8.3f}  {fb:>11.2f}  {fn:>8.2f}  {ab:>10.3f}  {an:>7.3f}", flush=True)
    (ib, fb, ab), (i_n, fn, an) = (tuple(np.mean(got[k], axis=0)) for k in ("before", "now"))
    print(f"{'mean':>6}  {ib:>11.3f}  {i_n:>8.3f}  {fb:>11.2f}  {fn:>8.2f}  {ab:>10.4f}  {an:>7.4f}")
    ok = an >= ab - ACCURACY_TOLERANCE
    print(
        f"supervision label accuracy {an:.4f} now vs {ab:.4f} before (within {ACCURACY_TOLERANCE}): {'met' if ok else 'NOT met'}"
    )
    return ok


def scale(args) -> None:
    torch.set_num_threads(1)
    sizes = [int(v) for v in args.scale.split(",") if v.strip()]
    print(
        f"\nscale: GaussianIdTracker.track on synthetic supports (20 objects, 20 masks per view), one core "
        f"(OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS')})"
    )
    print(f"{'views':>6}  {'masks':>6}  {'tracks':>6}  {'seconds':>8}  {'ratio':>6}  {'cpu s':>6}  {'IDF1':>6}  {'purity':>6}")
    times, cpu = [], []
    for n in sizes:
        s = synthetic_supports(objects=20, views=n, masks_per_view=20, seed=0)
        t, c = time.perf_counter(), time.process_time()
        ts = GaussianIdTracker().track(s.view_ids, s.detections, s.supports, means=s.means)
        times.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
        m = tracking_metrics(ts, s.ground_truth)
        ratio = f"{times[-1] / times[-2]:.2f}" if len(times) > 1 else "-"
        masks = sum(len(d) for d in s.detections.values())
        print(
            f"{n:>6}  {masks:>6}  {len(ts):>6}  {times[-1]:>8.2f}  {ratio:>6}  {cpu[-1]:>6.2f}  {m['idf1']:>6.3f}  {m['purity']:>6.3f}",
            flush=True,
        )
    if len(sizes) > 1:
        growth = math.log(times[-1] / times[0]) / math.log(sizes[-1] / sizes[0])
        print(f"time ~ views^{growth:.2f} from {sizes[0]} to {sizes[-1]} views (1.00 is linear)")
    if 1000 in sizes:
        t = times[sizes.index(1000)]
        print(
            f"1000 views x 20 masks: {t:.1f} s (aim < {SCALE_AIM_S:g} s for tracking: {'met' if t < SCALE_AIM_S else 'NOT met'})"
        )
    print("(seconds: wall clock; cpu s: this process's CPU time, less sensitive to other load on a shared machine)")
    print("(IDF1 here is capped by the false positives that fill each view to 20 masks, about 3 per view, each tracked)")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_scene_arguments(ap, seeds_help="scenes 0..N-1 (at least 5 for the target)")
    ap.add_argument("--scale", default="250,500,1000", help="view counts of the scale part")
    ap.add_argument("--skip-scenes", action="store_true", help="only the scale part")
    ap.add_argument("--skip-scale", action="store_true", help="only the quality part")
    ap.add_argument(
        "--support-size",
        help="comma-separated long sides (px): compare the Gaussian tracker at these "
        "working resolutions with full resolution instead of the quality part",
    )
    ap.add_argument("--long", help="comma-separated view counts: the long-capture comparison instead of the quality part")
    ap.add_argument("--versus", action="store_true", help="the tracker before its long-capture rules vs now, with consensus")
    args = ap.parse_args()
    root = scene_root(args, "tracking-bench-")
    try:
        part = compare_support_sizes if args.support_size else long_captures if args.long else versus if args.versus else quality
        ok = True if args.skip_scenes else part(args, root)
        if not args.skip_scale:
            scale(args)
        return 0 if ok else 1
    finally:
        if not args.workdir:
            shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
