"""Supervision label accuracy of the Trajectory-aware Semantic Consensus on SynthRef, with its ablation.

    .venv/bin/python benchmarks/consensus_bench.py [--seeds 20] [--objects 6] [--views 48] [--size 160x120]
                                                   [--profile paper-like] [--workdir DIR] [--tracker oracle|gaussian]
                                                   [--support-size PX]

Per seed: a SynthRef scene (generated into ``--workdir`` and reused there, or a temporary folder),
``simulated`` detections with the profile (detector seed = scene seed), tracks, then
:func:`trackref3d.consensus.run_consensus` in four configurations: raw per-view labels (no clustering,
no voting), clustering only, voting only, and clustering + voting (full).

**Tracks.** ``oracle`` (default): each detection's ground-truth object by
:func:`trackref3d.synth.stats.assign_objects`; the detections of one object form one track (if a view
had two, the one covering more of the object's pixels; the other becomes a track of its own), each
false positive its own track; object tracks carry the object's ground-truth bounding-box centre and
size as centroid and extent. ``gaussian``: :func:`trackref3d.tracking.track_scene` (the Gaussian-ID tracker;
``--support-size``: its supports at that working resolution).

**Supervision label accuracy.** Over the *object masks* (detections whose ground-truth object is not
0; false positives have no correct label): the share whose final label (``MaskLabel.canonical_label``)
is correct. With phi the configuration's cluster map (the identity after normalisation without
clustering) and ``c`` the object's category: correct iff the final label equals ``phi(c)`` when ``c`` is
among the scene's raw labels (normalised), else equals ``c``. So a cluster named "mug" holding "mugs"
and "coffee mug" is right for a mug, and a mask labelled "mugs" is wrong without clustering.

A fifth column, ``untracked``, is the full consensus on ``TrackSet.singletons`` (the no-tracking
ablation: every mask its own track, so voting changes nothing and it equals clustering only).

Targets (means over >= 5 seeds): full >= 0.95 and raw <= clustering only < voting only < full;
exit code 1 if they fail. Also printed: keyframe statistics per strategy (full consensus), alias
statistics (aliases per object track; share of aliases that are synonyms of the object's category per
``trackref3d.synth.noise.VOCABULARY``: the category or one of its variants), colour naming accuracy
(keyframe colour's head term vs ground truth, and on ground-truth masks; ``benchmarks/colour_bench.py``
compares namers) and descriptions per track.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import time
from collections import Counter
from typing import Any, TypedDict

import numpy as np
from synthref_scenes import add_scene_arguments, published_scene, scene_root

from trackref3d import storage
from trackref3d.consensus import ConsensusConfig, GeometryDescriber, normalize_label, run_consensus
from trackref3d.language.colors import ColorNamer, basic_term
from trackref3d.perception import load_text_encoder
from trackref3d.synth import load_synthref
from trackref3d.synth.groundtruth import GT_DIR, SCENE_JSON
from trackref3d.synth.noise import VOCABULARY
from trackref3d.synth.simulated import SimulatedDetector
from trackref3d.synth.stats import assign_objects
from trackref3d.tracking.records import TrackSet


class Switches(TypedDict):
    """The ablation's :class:`ConsensusConfig` switches."""

    clustering: bool
    voting: bool


ABLATION = {
    "raw": Switches(clustering=False, voting=False),
    "clustering": Switches(clustering=True, voting=False),
    "voting": Switches(clustering=False, voting=True),
    "full": Switches(clustering=True, voting=True),
}
# (row name, strategy, sigma): the paper's strategies, and the weighting with sigma scaled to these small images.
KEYFRAMES = (
    ("weighted", "weighted", 100.0),
    ("median", "median", 100.0),
    ("random", "random", 100.0),
    ("max", "max", 100.0),
    ("min", "min", 100.0),
    ("weighted s=15", "weighted", 15.0),
)


def oracle_tracks(sr, dets: dict) -> tuple[TrackSet, dict[tuple[str, int], int]]:
    """Ground-truth tracks (see the module docstring) and each detection's object id (0: false positive)."""
    objects = {o.id: o for o in sr.objects}
    next_id = max(objects, default=0) + 1
    assignment, obj_of = {}, {}
    for vid in sr.view_ids:
        det = dets[vid]
        obj, counts = assign_objects(sr, det)
        a = np.full(len(det), -1, np.int64)
        for k in sorted(set(obj.tolist()) - {0}):
            rows = np.flatnonzero(obj == k)
            best = rows[np.argmax(counts[rows, k])]  # lowest index among equals
            a[best] = k
        for i in range(len(det)):
            obj_of[(vid, i)] = int(obj[i])
            if a[i] == -1:
                a[i] = next_id
                next_id += 1
        assignment[vid] = a
    fields = {o.id: {"centroid": tuple(o.centroid), "extent": tuple(o.size)} for o in sr.objects}
    return TrackSet.from_assignment(sr.view_ids, assignment, "oracle", fields), obj_of


def real_tracks(sr, dets: dict, tracker: str, support_size: int | None = None) -> TrackSet:
    from trackref3d.tracking import track_scene

    options = {"support_size": support_size} if support_size is not None else {}
    return track_scene(sr.scene, dets, tracker=tracker, **options)


def accuracy(cons, sr, obj_of: dict, raw_labels: set[str]) -> float:
    categories = {o.id: o.category for o in sr.objects}
    ok = n = 0
    for m in cons.masks:
        oid = obj_of[(m.view_id, m.det_id)]
        if oid == 0:
            continue
        c = categories[oid]
        target = cons.clusters.get(c, normalize_label(c)) if c in raw_labels else c
        ok += m.canonical_label == target
        n += 1
    return ok / n if n else float("nan")


def keyframe_stats(cons, sr, dets, obj_of, namer: ColorNamer) -> dict:
    """Over object tracks: the object's visible fraction in the keyframe view, the keyframe mask's IoU
    with the object's visible mask, the share of merged keyframes (the mask covers half of another
    visible object) and of keyframe colours named right."""
    objects = {o.id: o for o in sr.objects}
    vis, ious, merged, colour_ok, n = [], [], 0, 0, 0
    for t in cons.tracks.values():
        d = next(i for v, i in ((m.view_id, m.det_id) for m in cons.masks if m.track_id == t.track_id) if v == t.keyframe_view)
        oid = obj_of[(t.keyframe_view, d)]
        if oid == 0:
            continue
        inst = sr.instance_map(t.keyframe_view)
        mask = dets[t.keyframe_view].masks[d].decode()
        gt = inst == oid
        vis.append(sr.visibility[t.keyframe_view][oid].visible_fraction)
        ious.append((mask & gt).sum() / max(1, (mask | gt).sum()))
        merged += any(
            k != oid and 2 * (mask & (inst == k)).sum() >= max(1, (inst == k).sum()) for k in objects if (inst == k).any()
        )
        colour_ok += basic_term(namer.of_mask(sr.scene.load_image(t.keyframe_view), mask) or "") == objects[oid].color
        n += 1
    return {"visible": float(np.mean(vis)), "iou": float(np.mean(ious)), "merged": merged / n, "colour": colour_ok / n}


def track_objects(cons, obj_of) -> dict[int, int]:
    """Each track's ground-truth object: the most frequent object among its masks (ties: the smaller id; 0: false positive)."""
    votes: dict[int, Counter] = {}
    for m in cons.masks:
        votes.setdefault(m.track_id, Counter())[obj_of[(m.view_id, m.det_id)]] += 1
    return {tid: min(c, key=lambda k: (-c[k], k)) for tid, c in votes.items()}


def alias_kind(alias: str, category: str) -> str:
    """What ``alias`` is to ``category`` in the simulated detector's vocabulary."""
    vocab = VOCABULARY.get(category, {})
    if alias == category or alias in vocab.get("variants", ()):
        return "synonym"
    for kind in ("hypernyms", "confusable", "rare"):
        if alias in vocab.get(kind, ()):
            return kind
    return "other"


def alias_stats(cons, sr, obj_of) -> tuple[list[int], Counter]:
    """Aliases per object track, and the object tracks' aliases by :func:`alias_kind`."""
    categories = {o.id: o.category for o in sr.objects}
    owner = track_objects(cons, obj_of)
    per_track: list[int] = []
    kinds: Counter[str] = Counter()
    for tid, t in cons.tracks.items():
        if owner[tid] == 0:
            continue
        per_track.append(len(t.aliases))
        kinds.update(alias_kind(a, categories[owner[tid]]) for a in t.aliases)
    return per_track, kinds


def description_stats(cons, sr, obj_of) -> list[int]:
    owner = track_objects(cons, obj_of)
    return [len(t.descriptions) for tid, t in cons.tracks.items() if owner[tid] != 0]


def gt_colour_accuracy(sr, namer: ColorNamer, min_pixels: int = 20) -> tuple[int, int]:
    """Colour naming on the ground-truth visible masks (objects with >= ``min_pixels`` pixels), every view:
    right when the name's head term ("light red" -> "red") is the object's colour."""
    ok = n = 0
    for v in sr.view_ids:
        inst, image = sr.instance_map(v), sr.scene.load_image(v)
        for o in sr.objects:
            m = inst == o.id
            if m.sum() >= min_pixels:
                ok += basic_term(namer.of_mask(image, m) or "") == o.color
                n += 1
    return ok, n


def synthetic_detections(n_views: int, per_view: int, seed: int = 0, size: tuple[int, int] = (120, 160)):
    """``n_views`` views of ``per_view`` masks (object ``i`` is detection ``i`` of every view, a block of pixels),
    labels drawn independently from the ``paper-like`` label distribution of a category per object; and
    the oracle tracks (one per object, with a centroid and extent)."""
    from trackref3d.perception.records import ViewDetections
    from trackref3d.rle import encode
    from trackref3d.synth.categories import CATEGORIES
    from trackref3d.synth.noise import NoiseProfile, label_distribution

    rng = np.random.default_rng(seed)
    names = sorted(CATEGORIES)
    cats = [names[i % len(names)] for i in range(per_view)]
    dists = [label_distribution(c, NoiseProfile.preset("paper-like"))[::2] for c in cats]
    h, w = size
    masks = []
    for i in range(per_view):
        m = np.zeros((h, w), bool)
        r, c = divmod(i, 5)
        m[r * 24 : r * 24 + 12 + i % 7, c * 30 : c * 30 + 14 + i % 5] = True
        masks.append(encode(m))
    dets, view_ids = {}, [f"{t:05d}" for t in range(n_views)]
    boxes = np.array([[0, 0, w, h]] * per_view, np.float32)
    for vid in view_ids:
        labels = tuple(lab[rng.choice(len(lab), p=p)] for lab, p in dists)
        dets[vid] = ViewDetections(vid, size, boxes, labels, rng.uniform(0.3, 0.95, per_view).astype(np.float32), tuple(masks))
    assignment = {v: np.arange(per_view, dtype=np.int64) for v in view_ids}
    fields = {
        i: {"centroid": (0.1 * (i % 5) - 0.2, 0.1 * (i // 5) - 0.2, 0.05), "extent": (0.06, 0.06, 0.1)} for i in range(per_view)
    }
    return dets, TrackSet.from_assignment(view_ids, assignment, "oracle", fields)


def timing(encoder, per_view: int = 20) -> None:
    """Consensus time (full, with geometry descriptions and colours) for 250 / 500 / 1000 views x ``per_view`` masks."""
    image = np.full((120, 160, 3), 128, np.uint8)
    print(f"\nconsensus time, synthetic detections ({per_view} masks per view, 20 oracle tracks; one process, OMP_NUM_THREADS=1)")
    dets, tracks = synthetic_detections(10, per_view)
    run_consensus(tracks, dets, encoder=encoder, images=lambda v: image)  # imports and the encoder's first call
    times = {}
    for n in (250, 500, 1000):
        dets, tracks = synthetic_detections(n, per_view)
        t = time.perf_counter()
        cons = run_consensus(tracks, dets, encoder=encoder, images=lambda v: image)
        times[n] = time.perf_counter() - t
        t = time.perf_counter()
        single = run_consensus(TrackSet.singletons(tracks.view_ids, dets), dets, encoder=encoder, images=lambda v: image)
        t_single = time.perf_counter() - t
        print(
            f"  {n:>5} views: {times[n]:6.2f} s ({len(cons.masks)} masks, {len(cons.clusters)} labels); "
            f"no-tracking ablation ({len(single.tracks)} tracks): {t_single:6.2f} s"
        )
    print(f"  ratio 500/250 = {times[500] / times[250]:.2f}, 1000/500 = {times[1000] / times[500]:.2f} (linear: 2.0)")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    # 20 seeds, not 5: on paper-like, voting alone already gets ~96% of the masks right, and the
    # gap to clustering + voting (tracks whose plurality is a surface variant, e.g. "mugs") shows
    # in about one object in thirty: 5 seeds (30 objects) often contain none.
    add_scene_arguments(ap, seeds=20)
    ap.add_argument("--profile", default="paper-like")
    ap.add_argument("--tracker", default="oracle", choices=("oracle", "gaussian"))
    ap.add_argument("--support-size", type=int, help="gaussian tracker: supports at this long side in pixels (default: full)")
    ap.add_argument("--timing", action="store_true", help="only time the consensus on synthetic 250/500/1000-view sets")
    ap.add_argument("--alias-min-share", type=float, default=ConsensusConfig.alias_min_share)
    ap.add_argument("--alias-min-similarity", type=float, default=ConsensusConfig.alias_min_similarity)
    args = ap.parse_args()
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    root = scene_root(args, "consensus-bench-")
    encoder = load_text_encoder("minilm")
    if args.timing:
        timing(encoder)
        return 0
    namer = ColorNamer()
    try:
        rows = []
        for seed in range(args.seeds):
            uri, _ = published_scene(root, seed, args)
            sr = load_synthref(uri, load_gaussians=args.tracker != "oracle")
            table = storage.read_json(storage.join(uri, GT_DIR, SCENE_JSON))["table"]["size"]
            detector = SimulatedDetector(sr, profile=args.profile, seed=seed)
            dets = {v: detector.detect_view(v) for v in sr.view_ids}
            oracle, obj_of = oracle_tracks(sr, dets)
            tracks = oracle if args.tracker == "oracle" else real_tracks(sr, dets, args.tracker, args.support_size)
            raw_labels = {normalize_label(lab) for d in dets.values() for lab in d.labels}
            row: dict[str, Any] = {"seed": seed}
            for name, switches in ABLATION.items():
                cfg = ConsensusConfig(**switches, descriptions=False, aliases=False)
                row[name] = accuracy(run_consensus(tracks, dets, encoder=encoder, config=cfg), sr, obj_of, raw_labels)
            singles = TrackSet.singletons(sr.view_ids, dets)  # the no-tracking ablation: full consensus, every mask alone
            cfg = ConsensusConfig(descriptions=False, aliases=False)
            row["untracked"] = accuracy(run_consensus(singles, dets, encoder=encoder, config=cfg), sr, obj_of, raw_labels)
            t = time.perf_counter()
            describer = GeometryDescriber(table_extent=tuple(table))
            cfg = ConsensusConfig(alias_min_share=args.alias_min_share, alias_min_similarity=args.alias_min_similarity)
            full = run_consensus(tracks, dets, encoder=encoder, describer=describer, images=sr.scene.load_image, config=cfg)
            row["seconds"] = time.perf_counter() - t
            row["full_consensus"] = full
            row["keyframes"] = {}
            for name, strategy, sigma in KEYFRAMES:
                cfg = ConsensusConfig(keyframe=strategy, sigma=sigma, descriptions=False, aliases=False, seed=seed)
                cons = run_consensus(tracks, dets, encoder=encoder, config=cfg)
                row["keyframes"][name] = keyframe_stats(cons, sr, dets, obj_of, namer)
            per_track, kinds = alias_stats(full, sr, obj_of)
            categories = {o.id: o.category for o in sr.objects}
            owner = track_objects(full, obj_of)
            row.update(
                masks=len(full.masks),
                tracks=len(full.tracks),
                aliases_per_track=per_track,
                alias_kinds=kinds,
                alias_examples=[
                    f"{categories[owner[t]]}: {', '.join(c.aliases)}" for t, c in full.tracks.items() if owner[t] and c.aliases
                ],
                descriptions=description_stats(full, sr, obj_of),
                gt_colour=gt_colour_accuracy(sr, namer),
            )
            del row["full_consensus"]
            rows.append(row)
            print(f"seed {seed}: " + "  ".join(f"{k} {row[k]:.3f}" for k in ABLATION) + f"  ({row['seconds']:.1f} s)", flush=True)
        return report(rows, args)
    finally:
        if not args.workdir:
            shutil.rmtree(root, ignore_errors=True)


def report(rows, args) -> int:
    names = [*ABLATION, "untracked"]
    print(
        f"\nsupervision label accuracy ({args.tracker} tracks, {args.profile}; {len(rows)} scenes of {args.objects} objects, "
        f"{args.views} views, {args.size})"
    )
    print(f"{'seed':>6}  " + "  ".join(f"{n:>10}" for n in names) + f"  {'masks':>6}  {'tracks':>6}")
    for r in rows:
        print(f"{r['seed']:>6}  " + "  ".join(f"{r[n]:>10.3f}" for n in names) + f"  {r['masks']:>6}  {r['tracks']:>6}")
    mean = {n: float(np.mean([r[n] for r in rows])) for n in names}
    print(f"{'mean':>6}  " + "  ".join(f"{mean[n]:>10.3f}" for n in names))

    print(
        "\nkeyframes (full consensus, object tracks): object's visible fraction, mask IoU with the object, merged, colour named right"
    )
    print(f"{'strategy':>14}  {'visible':>8}  {'IoU':>6}  {'merged':>7}  {'colour':>7}")
    for s, _, _ in KEYFRAMES:
        k = {key: float(np.mean([r["keyframes"][s][key] for r in rows])) for key in ("visible", "iou", "merged", "colour")}
        print(f"{s:>14}  {k['visible']:>8.3f}  {k['iou']:>6.3f}  {k['merged']:>7.3f}  {k['colour']:>7.3f}")

    per_track = [n for r in rows for n in r["aliases_per_track"]]
    kinds: Counter[str] = sum((r["alias_kinds"] for r in rows), Counter())
    total = sum(kinds.values())
    print(
        f"\naliases (full consensus): {np.mean(per_track):.2f} per object track (max {max(per_track, default=0)}); "
        f"{total} aliases: "
        + ", ".join(
            f"{k} {kinds[k]} ({kinds[k] / max(1, total):.0%})" for k in ("synonym", "hypernyms", "confusable", "rare", "other")
        )
    )
    examples = sorted({a for r in rows for a in r["alias_examples"]})
    print("  examples (category: aliases): " + "; ".join(examples[:12]))

    desc = [n for r in rows for n in r["descriptions"]]
    print(
        f"\ndescriptions (geometry describer): {np.mean(desc):.1f} per object track (min {min(desc)}, "
        f"share with >= 8: {np.mean([n >= 8 for n in desc]):.2f})"
    )
    ok, n = (sum(r["gt_colour"][i] for r in rows) for i in (0, 1))
    print(f"colour naming on ground-truth masks (>= 20 px, every view): {ok}/{n} = {ok / max(1, n):.3f}")
    print(f"consensus with descriptions: {np.mean([r['seconds'] for r in rows]):.2f} s per scene (mean)")

    if len(rows) < 5:
        print(f"\nnote: the targets are stated over at least 5 seeds; this run has {len(rows)}")
    misses = []
    if not mean["full"] >= 0.95:
        misses.append(f"full = {mean['full']:.3f} < 0.95")
    if not mean["raw"] <= mean["clustering"]:
        misses.append(f"raw {mean['raw']:.3f} > clustering only {mean['clustering']:.3f}")
    if not mean["clustering"] < mean["voting"]:
        misses.append(f"clustering only {mean['clustering']:.3f} >= voting only {mean['voting']:.3f}")
    if not mean["voting"] < mean["full"]:
        misses.append(f"voting only {mean['voting']:.3f} >= full {mean['full']:.3f}")
    if misses:
        print("\ntargets (full >= 0.95; raw <= clustering only < voting only < full) NOT met:\n  " + "\n  ".join(misses))
        return 1
    print("\ntargets met (full >= 0.95; raw <= clustering only < voting only < full)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
