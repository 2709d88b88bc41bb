"""Referring-field quality on SynthRef and the paper's ablations, against the targets below.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/field_bench.py [--seeds 0,1,2] [--workdir DIR]
        [--variants hts,hts-no-aliases,descriptions-only,hts-raw] [--epochs N] [--jobs 2]

Per seed: a SynthRef scene (6 objects, 48 views, 160x120; generated into ``--workdir`` and reused),
labelled twice with simulated ``paper-like`` perception (detector seed = scene seed):

- **full consensus**: the Gaussian-ID tracker, synonym clustering, voting, aliases, geometry descriptions;
- **raw per-view labels**: no tracking, no clustering, no voting (every mask is its own track and keeps
  the detector's label; descriptions from attributes only): the paper's "per-view Florence-2 + SAM-2 labels".

Then one field per variant, trained on the training views and evaluated on the test views:

- ``hts``: Hybrid Training Strategy on full consensus (canonical label + aliases + descriptions);
- ``hts-no-aliases``: the same without aliases (the effect of aliases on held-out phrasings);
- ``descriptions-only``: the ReferSplat-style baseline on full consensus (descriptions only);
- ``hts-raw``: HTS on the raw per-view labels (the paper's Table 6 effect);
- ``hts-word-dropout``, ``descriptions-only-word-dropout`` (only when asked for): both objectives with
  word dropout 0.2 (``TrainConfig.word_dropout``), the sensitivity of the HTS gap to it.

Query groups: ``paraphrase`` (held-out phrasings no training text uses: the referring score),
``description`` (the scene's ground-truth descriptions), ``category`` (short category names against
the union of the category's instances). Each (seed, variant) runs in its own process (``--jobs`` at a
time, one thread each), so timings are per-core; train + eval time is printed per run.

Exits 1 when a target fails: paraphrase mIoU >= 0.60 and category mIoU >= 0.75 for
``hts``; ``hts`` beats ``descriptions-only`` on category queries by >= 0.15; ``hts`` beats ``hts-raw``
(mean over the three groups); train + eval under 300 s per scene.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from synthref_scenes import published_scene

VARIANTS = {
    "hts": ("full", {"objective": "hts"}),
    "hts-no-aliases": ("full", {"objective": "hts", "aliases": False}),
    "descriptions-only": ("full", {"objective": "descriptions-only"}),
    "hts-raw": ("raw", {"objective": "hts"}),
    # sensitivity, not in the default run: both objectives with word dropout 0.2
    "hts-word-dropout": ("full", {"objective": "hts", "word_dropout": 0.2}),
    "descriptions-only-word-dropout": ("full", {"objective": "descriptions-only", "word_dropout": 0.2}),
}
DEFAULT_VARIANTS = ("hts", "hts-no-aliases", "descriptions-only", "hts-raw")
GROUPS = ("paraphrase", "description", "category")
#: The targets are stated on scenes of this shape.
SCENE = argparse.Namespace(objects=6, views=48, size="160x120")
TARGETS = {"paraphrase": 0.60, "category": 0.75, "hts_vs_descriptions_only": 0.15, "seconds": 300.0}


def _threads() -> None:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    import torch

    torch.set_num_threads(1)


def dataset_for(seed: int, scene_uri: str, labels: str, workdir: Path) -> str:
    """The consensus dataset of one labelling (``full`` or ``raw``), published under ``workdir`` once."""
    from trackref3d import storage
    from trackref3d.consensus import ConsensusConfig
    from trackref3d.dataset import scene_uri as dataset_scene_uri
    from trackref3d.dataset import write_dataset
    from trackref3d.pipeline.local import label_scene
    from trackref3d.scene import load_scene

    root = str(workdir / "datasets")
    scene = load_scene(scene_uri)
    dest = dataset_scene_uri(root, f"bench-{labels}", scene.scene_id)
    if storage.is_published(dest):
        return dest
    det = f"simulated:{scene_uri}?profile=paper-like&seed={seed}"
    if labels == "full":
        result = label_scene(scene, detector=det, segmenter=f"simulated:{scene_uri}")
    else:
        result = label_scene(scene, detector=det, segmenter=f"simulated:{scene_uri}", tracker="none",
                             config=ConsensusConfig(clustering=False, voting=False))  # fmt: skip
    return write_dataset(result.to_dataset(f"bench-{labels}"), root, overwrite=True)


def run_one(seed: int, variant: str, scene_uri: str, dataset_uri: str, workdir: str, epochs: int | None) -> dict:
    """Train one field and evaluate it; returns mIoU per group and the times (seconds, one thread)."""
    _threads()
    from trackref3d.eval import evaluate, synthref_queries
    from trackref3d.field import TrainConfig, load_predictor, train_field
    from trackref3d.synth import load_synthref

    _, overrides = VARIANTS[variant]
    config = TrainConfig(seed=seed, **overrides, **({} if epochs is None else {"epochs": epochs}))
    field_uri = str(Path(workdir) / "fields" / f"s{seed}-{variant}.pt")
    if os.path.exists(field_uri):
        os.remove(field_uri)
    t0, c0 = time.perf_counter(), time.process_time()
    train_field(dataset_uri, field_uri, config, scene_uri=scene_uri)
    train_s, train_cpu = time.perf_counter() - t0, time.process_time() - c0
    t1, c1 = time.perf_counter(), time.process_time()
    synth = load_synthref(scene_uri)
    predictor = load_predictor(field_uri, scene_uri=scene_uri)
    ev = evaluate(predictor, synthref_queries(synth, GROUPS), views=list(synth.split["test"]), instances=synth.instance_map)
    eval_s, eval_cpu = time.perf_counter() - t1, time.process_time() - c1
    return {"seed": seed, "variant": variant, **{g: ev.miou(g) for g in GROUPS},
            "train_s": train_s, "train_cpu_s": train_cpu, "eval_s": eval_s, "eval_cpu_s": eval_cpu}  # fmt: skip


def _mean(rows: list[dict], key: str) -> float:
    vals = [r[key] for r in rows if r.get(key) is not None]
    return sum(vals) / len(vals) if vals else float("nan")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--workdir", default=None, help="scenes, datasets and fields are kept (and reused) here")
    ap.add_argument("--variants", default=",".join(DEFAULT_VARIANTS), help=f"any of {', '.join(VARIANTS)}")
    ap.add_argument("--epochs", type=int, default=None)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--json", default=None, help="also write every run's numbers here")
    args = ap.parse_args()
    _threads()
    seeds = [int(s) for s in args.seeds.split(",")]
    variants = [v for v in args.variants.split(",") if v]
    unknown = [v for v in variants if v not in VARIANTS]
    if unknown:
        ap.error(f"unknown variants {unknown}; choose from {', '.join(VARIANTS)}")
    workdir = Path(args.workdir or tempfile.mkdtemp(prefix="field-bench-"))
    workdir.mkdir(parents=True, exist_ok=True)

    jobs = []
    for seed in seeds:
        t = time.perf_counter()
        scene_uri, _ = published_scene(workdir, seed, SCENE)
        datasets = {labels: dataset_for(seed, scene_uri, labels, workdir) for labels in {VARIANTS[v][0] for v in variants}}
        print(f"seed {seed}: scene and datasets ready in {time.perf_counter() - t:.0f} s", flush=True)
        jobs += [(seed, v, scene_uri, datasets[VARIANTS[v][0]], str(workdir), args.epochs) for v in variants]

    rows = []
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        for r in pool.map(run_one, *zip(*jobs)):
            rows.append(r)
            cells = "  ".join(f"{g} {r[g]:.3f}" for g in GROUPS if r[g] is not None)
            print(
                f"seed {r['seed']} {r['variant']:<18} {cells}  train {r['train_s']:.0f} s, eval {r['eval_s']:.0f} s", flush=True
            )
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))

    by = {v: [r for r in rows if r["variant"] == v] for v in variants}
    print(f"\nmIoU on the test views, mean over seeds {args.seeds} (SynthRef paper-like, 6 objects, 48 views, 160x120)\n")
    print(
        "| method | training labels | referring (held-out paraphrases) | referring (GT descriptions) | semantic (categories) | train + eval s |"
    )
    print("|---|---|---:|---:|---:|---:|")
    names = {"hts": "TrackRef3D (HTS)", "hts-no-aliases": "HTS without aliases", "descriptions-only": "ReferSplat-style (descriptions only)",
             "hts-raw": "HTS on per-view labels", "hts-word-dropout": "HTS, word dropout 0.2",
             "descriptions-only-word-dropout": "descriptions only, word dropout 0.2"}  # fmt: skip
    for v in variants:
        rs = by[v]
        labels = "full consensus" if VARIANTS[v][0] == "full" else "raw per-view"
        secs = _mean([{"s": r["train_s"] + r["eval_s"]} for r in rs], "s")
        print(f"| {names[v]} | {labels} | {_mean(rs, 'paraphrase'):.3f} | {_mean(rs, 'description'):.3f} | "
              f"{_mean(rs, 'category'):.3f} | {secs:.0f} |")  # fmt: skip

    failed = []
    if "hts" in by:
        hts = by["hts"]
        for g in ("paraphrase", "category"):
            if not _mean(hts, g) >= TARGETS[g]:
                failed.append(f"hts {g} mIoU {_mean(hts, g):.3f} < {TARGETS[g]}")
        worst = max(r["train_s"] + r["eval_s"] for r in hts)
        if worst > TARGETS["seconds"]:
            failed.append(f"hts train + eval took {worst:.0f} s > {TARGETS['seconds']:.0f} s")
        if "descriptions-only" in by:
            gap = _mean(hts, "category") - _mean(by["descriptions-only"], "category")
            print(f"\nHTS - descriptions-only on category queries: {gap:+.3f} (target >= +{TARGETS['hts_vs_descriptions_only']})")
            if not gap >= TARGETS["hts_vs_descriptions_only"]:
                failed.append(f"HTS beats descriptions-only on categories by {gap:+.3f} only")
        if "hts-word-dropout" in by and "descriptions-only-word-dropout" in by:
            gap = _mean(by["hts-word-dropout"], "category") - _mean(by["descriptions-only-word-dropout"], "category")
            print(f"with word dropout 0.2 on both: HTS - descriptions-only on category queries: {gap:+.3f}")
        if "hts-raw" in by:
            full = sum(_mean(hts, g) for g in GROUPS) / len(GROUPS)
            raw = sum(_mean(by["hts-raw"], g) for g in GROUPS) / len(GROUPS)
            print(f"full consensus vs raw per-view labels (mean of the groups): {full:.3f} vs {raw:.3f} ({full - raw:+.3f})")
            if not full > raw:
                failed.append("the field on full consensus does not beat the one on raw per-view labels")
        if "hts-no-aliases" in by:
            for g in GROUPS:
                d = _mean(hts, g) - _mean(by["hts-no-aliases"], g)
                print(f"aliases on vs off, {g}: {_mean(hts, g):.3f} vs {_mean(by['hts-no-aliases'], g):.3f} ({d:+.3f})")
    for f in failed:
        print(f"TARGET FAILED: {f}")
    print(f"\nworkdir: {workdir}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
