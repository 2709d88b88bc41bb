"""Referring-field quality on SynthRef and the paper's ablations, against the targets below.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/field_bench.py [--seeds 0,1,2] [--workdir DIR]
        [--variants hts,hts-no-lexicon,hts-relation-aliases,hts-no-aliases,descriptions-only,hts-raw] [--epochs N] [--jobs 2]
        [--backoffs both,lexical,none,no-rules] [--calibrations field,constant] [--reuse-only]

Per seed: a SynthRef scene (6 objects, 48 views, 160x120; generated into ``--workdir`` and reused),
labelled with simulated ``paper-like`` perception (detector seed = scene seed):

- **full consensus**: the Gaussian-ID tracker, synonym clustering, voting, aliases, geometry descriptions,
  and the WordNet lexicon at its defaults (senses, synonym / hypernym / plural texts, descriptions with
  other head nouns, aliases by the cosine rule) restricted to its **train half**
  (``LexiconConfig(split="train-half")``: the lexical words whose SHA-256 is even); the other half is the
  ``lexical`` query group;
- **without lexicon**: the same with ``lexicon="none"`` (the dataset of the code before the lexicon);
- **relation aliases**: the lexicon's train half, aliases by lexical relation;
- **raw per-view labels**: no tracking, no clustering, no voting (every mask is its own track and keeps
  the detector's label; descriptions from attributes only): the paper's "per-view Florence-2 + SAM-2 labels".

Then one field per variant, trained on the training views and evaluated on the test views:

- ``hts``: Hybrid Training Strategy on full consensus (canonical label + aliases + lexical words + descriptions);
- ``hts-no-lexicon``: HTS on the consensus without lexicon;
- ``hts-relation-aliases``: HTS on the consensus whose aliases follow the lexical relation;
- ``hts-no-aliases``: the same without aliases (the effect of aliases on held-out phrasings);
- ``descriptions-only``: the ReferSplat-style baseline on full consensus (descriptions only);
- ``hts-raw``: HTS on the raw per-view labels (the paper's Table 6 effect);
- ``hts-word-dropout``, ``descriptions-only-word-dropout`` (only when asked for): both objectives with
  word dropout 0.2 (``TrainConfig.word_dropout``), the sensitivity of the HTS gap to it;
- ``hts-min-views-1``, ``-2``, ``-3`` (only when asked for): HTS with ``TrainConfig.min_track_views`` 1
  (every track), 2 and 3 (tracks seen in fewer views left out of training).

Query groups: ``paraphrase`` (held-out phrasings no training text uses: the referring score),
``description`` (the scene's ground-truth descriptions), ``category`` (short category names against
the union of the category's instances), ``lexical`` ("the <word>" for every synonym, hypernym and
plural of an object's ground-truth category in the lexicon's **test half** that no training text of
any of the seed's datasets contains; its target is every object whose category the lexicon relates the
word to as a synonym or hypernym), and the two groups of :mod:`trackref3d.eval.heldout`, held out
from training the same way: ``class`` ("the <word>" for every hypernym, plural of a category with two
or more instances, or plural of such a hypernym in the test half that names two or more objects and
that no training text contains; its target is every object it names) and ``relational`` (superlatives
over every object and relations to one other object with the scene's generic noun, ``object``, for
head; texts no training text is). Every field is evaluated with both query-time back-offs on (the
default: lexical and nearest training text, with the rules over the tracks), with the lexical one only
(``load_predictor(nearest_text=False)``, the rows ``(lexical back-off only)``) and with neither
(``lexicon="none"``, the rows ``(no back-off)``); ``--backoffs`` keeps some of them, and ``no-rules``
adds both back-offs without the class and relation rules over the tracks
(``load_predictor(track_rules=False)``, the rows ``(no track rules)``: the resolution before them).
Each is evaluated with the field's own calibration of the logits (``field``, the default; a field whose
checkpoint records none, trained before training calibrated, gets it computed from the checkpoint and
its dataset by :func:`~trackref3d.field.calibrate_published`, as training would have) and, with
``--calibrations field,constant``, with the constant offset too (rows ``[constant calibration]``, after
the back-off's suffix). Each (seed, variant) runs in its own process (``--jobs`` at a time, one thread
each), so timings are per-core; train + eval time is printed per run. A field already published in
``--workdir`` whose manifest records the run's training configuration (``TrainConfig.to_dict()``) is
reused, not retrained (its train time is the one its manifest records); any other field is trained, and
the new one replaces the published one only once it is published itself. With ``--reuse-only`` none is
trained: the field published in ``--workdir`` is evaluated as it is, whatever configuration it records
(a different one is reported; a missing one is an error).

Exits 1 when a target fails (``TARGETS``): for ``hts`` with back-off, paraphrase mIoU >= 0.80, category
>= 0.95, description >= 0.85, lexical >= 0.70, class >= 0.85, relational >= 0.75; ``hts`` beats ``descriptions-only`` on category queries by
>= 0.15; ``hts`` beats ``hts-raw`` (mean over the groups); train + eval under 300 s per scene.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
import tempfile
import time
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

from synthref_scenes import published_scene

VARIANTS: dict[str, tuple[str, dict[str, Any]]] = {
    "hts": ("full", {"objective": "hts"}),
    "hts-no-lexicon": ("nolex", {"objective": "hts"}),
    "hts-relation-aliases": ("relation", {"objective": "hts"}),
    "hts-no-aliases": ("full", {"objective": "hts", "aliases": False}),
    "descriptions-only": ("full", {"objective": "descriptions-only"}),
    "hts-raw": ("raw", {"objective": "hts"}),
    # sensitivity, not in the default run: both objectives with word dropout 0.2
    "hts-word-dropout": ("full", {"objective": "hts", "word_dropout": 0.2}),
    "descriptions-only-word-dropout": ("full", {"objective": "descriptions-only", "word_dropout": 0.2}),
    # sensitivity, not in the default run: HTS leaving out tracks seen in fewer than 1, 2 or 3 views
    "hts-min-views-1": ("full", {"objective": "hts", "min_track_views": 1}),
    "hts-min-views-2": ("full", {"objective": "hts", "min_track_views": 2}),
    "hts-min-views-3": ("full", {"objective": "hts", "min_track_views": 3}),
}
DEFAULT_VARIANTS = ("hts", "hts-no-lexicon", "hts-relation-aliases", "hts-no-aliases", "descriptions-only", "hts-raw")
GROUPS = ("paraphrase", "description", "category", "lexical", "class", "relational")
SYNTH_GROUPS = ("paraphrase", "description", "category")
#: The targets are stated on scenes of this shape.
SCENE = argparse.Namespace(objects=6, views=48, size="160x120")
TARGETS = {
    "paraphrase": 0.80,
    "category": 0.95,
    "description": 0.85,
    "lexical": 0.70,
    "class": 0.85,
    "relational": 0.75,
    "hts_vs_descriptions_only": 0.15,
    "seconds": 300.0,
}


#: ``--backoffs``: the query-time back-offs of an evaluation, ``(lexicon, nearest_text, track_rules, row suffix)``.
BACKOFFS = {
    "both": ("wordnet", True, True, ""),
    "lexical": ("wordnet", False, True, " (lexical back-off only)"),
    "none": ("none", False, False, " (no back-off)"),
    "no-rules": ("wordnet", True, False, " (no track rules)"),
}
DEFAULT_BACKOFFS = ("both", "lexical", "none")
#: ``--calibrations``: the row suffix of each calibration of the logits (``load_predictor(calibration=...)``).
CALIBRATION_ROWS = {"field": "", "constant": " [constant calibration]"}


def _threads() -> None:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    import torch

    torch.set_num_threads(1)


def dataset_for(seed: int, scene_uri: str, labels: str, workdir: Path) -> str:
    """The consensus dataset of one labelling (``full``, ``nolex``, ``relation`` or ``raw``), published under
    ``workdir`` once."""
    from trackref3d import storage
    from trackref3d.consensus import ConsensusConfig
    from trackref3d.dataset import scene_uri as dataset_scene_uri
    from trackref3d.dataset import write_dataset
    from trackref3d.language.lexicon import Lexicon, LexiconConfig
    from trackref3d.pipeline.local import label_scene
    from trackref3d.scene import load_scene

    root = str(workdir / "datasets")
    scene = load_scene(scene_uri)
    dest = dataset_scene_uri(root, f"bench-{labels}", scene.scene_id)
    if storage.is_published(dest):
        return dest
    det = f"simulated:{scene_uri}?profile=paper-like&seed={seed}"
    lexicons: dict[str, Lexicon | str] = {
        "full": Lexicon(LexiconConfig(split="train-half")),
        "nolex": "none",
        "relation": Lexicon(LexiconConfig(split="train-half", aliases="relation")),
        "raw": "none",
    }
    lexicon = lexicons[labels]
    if labels != "raw":
        result = label_scene(scene, detector=det, segmenter=f"simulated:{scene_uri}", lexicon=lexicon)
    else:
        result = label_scene(
            scene,
            detector=det,
            segmenter=f"simulated:{scene_uri}",
            tracker="none",
            config=ConsensusConfig(clustering=False, voting=False),
            lexicon=lexicon,
        )
    return write_dataset(result.to_dataset(f"bench-{labels}"), root, overwrite=True)


def heldout_queries(scene_uri: str, dataset_uris: list[str]) -> list[tuple[str, str, tuple[int, ...]]]:
    """The held-out groups of one scene, ``(text, group, object ids)``: ``lexical`` per word of the
    lexicon's test half (the module docstring) that no training text of ``dataset_uris`` contains, then
    ``class`` and ``relational`` (:mod:`trackref3d.eval.heldout`) against the same training texts."""
    from trackref3d.dataset import read_dataset
    from trackref3d.eval.heldout import category_senses, class_queries, contains, relational_queries
    from trackref3d.field.texts import training_texts
    from trackref3d.language.lexicon import Lexicon, LexiconConfig, encoder_similarity
    from trackref3d.perception.registry import load_text_encoder
    from trackref3d.synth import load_synthref

    synth = load_synthref(scene_uri)
    trained: set[str] = set()
    for uri in dataset_uris:
        ds = read_dataset(uri)
        trained |= set(training_texts(ds, [v.view_id for v in ds.views]).texts)
    test = Lexicon(LexiconConfig(split="test-half"))
    senses = category_senses(test, [o.category for o in synth.objects], encoder_similarity(load_text_encoder("minilm")))
    words = sorted({w for s in senses.values() if s is not None for w in (*s.synonyms, *s.hypernyms, *s.plurals)})
    out: list[tuple[str, str, tuple[int, ...]]] = []
    for w in words:
        if any(contains(t, w) for t in trained):
            continue
        names = {"synonym", "hypernym"}
        ids = tuple(
            o.id for o in synth.objects if (sense := senses[o.category]) is not None and test.relation(w, sense.offset) in names
        )
        if ids:
            out.append((f"the {w}", "lexical", ids))
    for q in class_queries(synth, trained, test, senses) + relational_queries(synth, trained, test, senses):
        out.append((q.text, q.group, q.objects))
    return out


def trained_field(field_uri: str, dataset_uri: str, scene_uri: str, config, reuse_only: bool) -> tuple[float, float | None, bool]:
    """Reuse the field published at ``field_uri`` when its manifest records ``config``, else train it
    (:func:`~trackref3d.field.train_field` replaces a published one only once the new one is published);
    with ``reuse_only`` take the published one whatever its configuration and never train (SystemExit
    when none is published). Returns ``(train seconds, train CPU seconds or None when reused, reused)``."""
    from trackref3d.field import field_state, train_field

    state = field_state(field_uri)
    manifest = state.manifest if state.status == "published" else None
    same = manifest is not None and manifest.get("config") == config.to_dict()
    if manifest is not None and (same or reuse_only):
        if not same:
            print(f"{field_uri}: reused with the configuration its manifest records, not this run's", flush=True)
        return float(manifest.get("timings", {}).get("total", float("nan"))), None, True
    if reuse_only:
        raise SystemExit(f"{field_uri}: no published field to reuse ({state.status})")
    t0, c0 = time.perf_counter(), time.process_time()
    train_field(dataset_uri, field_uri, config, scene_uri=scene_uri)
    return time.perf_counter() - t0, time.process_time() - c0, False


def run_one(
    seed: int,
    variant: str,
    scene_uri: str,
    dataset_uri: str,
    workdir: str,
    options: dict,
    heldout: Sequence[tuple[str, str, tuple[int, ...]]] = (),
    backoffs: Sequence[str] = DEFAULT_BACKOFFS,
    calibrations: Sequence[str] = ("field",),
    reuse_only: bool = False,
) -> list[dict]:
    """Train (or reuse) one field and evaluate it with each of ``calibrations`` and ``backoffs``; returns per
    evaluation the mIoU per group, the logit offset and the times (seconds, one thread)."""
    _threads()
    from trackref3d.eval import Query, evaluate, synthref_queries
    from trackref3d.field import TrainConfig, calibrate_published, load_checkpoint, load_predictor
    from trackref3d.synth import load_synthref

    _, overrides = VARIANTS[variant]
    config = TrainConfig(seed=seed, **{**overrides, **options})
    field_uri = str(Path(workdir) / "fields" / f"s{seed}-{variant}.pt")
    train_s, train_cpu, reused = trained_field(field_uri, dataset_uri, scene_uri, config, reuse_only)
    synth = load_synthref(scene_uri)
    queries = synthref_queries(synth, SYNTH_GROUPS)
    queries += [Query(text, group, ids, target=text, id=f"{group}:{i}") for i, (text, group, ids) in enumerate(heldout)]
    own, calibrate_s = load_checkpoint(field_uri).get("calibration"), 0.0
    if own is None and "field" in calibrations:  # trained before training calibrated: as training would have
        t1 = time.perf_counter()
        own = {**calibrate_published(field_uri, scene_uri=scene_uri), "computed": "at evaluation"}
        calibrate_s = time.perf_counter() - t1
    rows = []
    for calibration in calibrations:
        offset = own["offset"] if calibration == "field" and own is not None else None
        for backoff in backoffs:
            lexicon, nearest, rules, suffix = BACKOFFS[backoff]
            t1, c1 = time.perf_counter(), time.process_time()
            predictor = load_predictor(
                field_uri,
                scene_uri=scene_uri,
                lexicon=lexicon,
                nearest_text=nearest,
                track_rules=rules,
                calibration=calibration,
                logit_offset=offset,
            )
            ev = evaluate(predictor, queries, views=list(synth.split["test"]), instances=synth.instance_map)
            eval_s, eval_cpu = time.perf_counter() - t1, time.process_time() - c1
            rows.append(
                {
                    "seed": seed,
                    "variant": f"{variant}{suffix}{CALIBRATION_ROWS[calibration]}",
                    **{g: ev.miou(g) for g in GROUPS},
                    "calibration": calibration,
                    "logit_offset": predictor.logit_offset,
                    "field_calibration": own,
                    "calibrate_s": calibrate_s,
                    "reused": reused,
                    "train_s": train_s,
                    "train_cpu_s": train_cpu,
                    "eval_s": eval_s,
                    "eval_cpu_s": eval_cpu,
                    **{f"{g}_queries": sum(q.group == g for q in queries) for g in GROUPS},
                }
            )
    return rows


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
    ap.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="OPTION=VALUE",
        help="a TrainConfig option for every run (JSON value), e.g. --set max_steps=400; repeatable",
    )
    ap.add_argument("--json", default=None, help="also write every run's numbers here")
    ap.add_argument(
        "--backoffs", default=",".join(DEFAULT_BACKOFFS), help=f"the evaluations of each field, any of {', '.join(BACKOFFS)}"
    )
    ap.add_argument(
        "--calibrations", default="field", help=f"the calibrations of the logits evaluated: any of {', '.join(CALIBRATION_ROWS)}"
    )
    ap.add_argument(
        "--reuse-only",
        action="store_true",
        help="evaluate the fields published in --workdir as they are; train none (a missing one is an error)",
    )
    args = ap.parse_args()
    _threads()
    seeds = [int(s) for s in args.seeds.split(",")]
    variants = [v for v in args.variants.split(",") if v]
    unknown = [v for v in variants if v not in VARIANTS]
    if unknown:
        ap.error(f"unknown variants {unknown}; choose from {', '.join(VARIANTS)}")
    backoffs = [b for b in args.backoffs.split(",") if b]
    if not backoffs or any(b not in BACKOFFS for b in backoffs):
        ap.error(f"--backoffs takes some of {', '.join(BACKOFFS)}, got {args.backoffs!r}")
    calibrations = [c for c in args.calibrations.split(",") if c]
    if not calibrations or any(c not in CALIBRATION_ROWS for c in calibrations):
        ap.error(f"--calibrations takes some of {', '.join(CALIBRATION_ROWS)}, got {args.calibrations!r}")
    options = {} if args.epochs is None else {"epochs": args.epochs}
    for item in args.set:
        key, sep, value = item.partition("=")
        if not sep:
            ap.error(f"--set takes OPTION=VALUE, got {item!r}")
        options[key] = json.loads(value)
    workdir = Path(args.workdir or tempfile.mkdtemp(prefix="field-bench-"))
    workdir.mkdir(parents=True, exist_ok=True)

    jobs = []
    for seed in seeds:
        t = time.perf_counter()
        scene_uri, _ = published_scene(workdir, seed, SCENE)
        labellings = sorted({VARIANTS[v][0] for v in variants})
        datasets = {labels: dataset_for(seed, scene_uri, labels, workdir) for labels in labellings}
        heldout = heldout_queries(scene_uri, [datasets[k] for k in labellings if k != "raw"])
        print(f"seed {seed}: scene and datasets ready in {time.perf_counter() - t:.0f} s", flush=True)
        for g in ("lexical", "class", "relational"):
            said = [q for q, group, _ in heldout if group == g]
            print(f"  {len(said)} {g} queries: {', '.join(said)}", flush=True)
        jobs += [
            (
                seed,
                v,
                scene_uri,
                datasets[VARIANTS[v][0]],
                str(workdir),
                options,
                heldout,
                backoffs,
                calibrations,
                args.reuse_only,
            )
            for v in variants
        ]

    rows = []
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        for rs in pool.map(run_one, *zip(*jobs)):
            for r in rs:
                rows.append(r)
                cells = "  ".join(f"{g} {r[g]:.3f}" for g in GROUPS if r[g] is not None)
                print(
                    f"seed {r['seed']} {r['variant']:<32} {cells}  offset {r['logit_offset']:+.2f}  "
                    f"train {r['train_s']:.0f} s{' (reused)' if r['reused'] else ''}, eval {r['eval_s']:.0f} s",
                    flush=True,
                )
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))

    evaluated = [f"{v}{BACKOFFS[b][3]}{CALIBRATION_ROWS[c]}" for v in variants for c in calibrations for b in backoffs]
    by = {v: [r for r in rows if r["variant"] == v] for v in evaluated}
    print(f"\nmIoU on the test views, mean over seeds {args.seeds} (SynthRef paper-like, 6 objects, 48 views, 160x120)\n")
    print(
        "| method | training labels | held-out paraphrases | GT descriptions | categories | lexical | class | relational "
        "| offset | train + eval s |"
    )
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    names = {
        "hts": "TrackRef3D (HTS)",
        "hts-no-lexicon": "HTS without lexicon",
        "hts-relation-aliases": "HTS, aliases by relation",
        "hts-no-aliases": "HTS without aliases",
        "descriptions-only": "ReferSplat-style (descriptions only)",
        "hts-raw": "HTS on per-view labels",
        "hts-word-dropout": "HTS, word dropout 0.2",
        "descriptions-only-word-dropout": "descriptions only, word dropout 0.2",
        "hts-min-views-1": "HTS, every track (min_track_views 1)",
        "hts-min-views-2": "HTS, tracks in >= 2 views",
        "hts-min-views-3": "HTS, tracks in >= 3 views",
    }
    kinds = {
        "full": "full consensus + lexicon (train half)",
        "nolex": "full consensus, no lexicon",
        "relation": "full consensus + lexicon, relation aliases",
        "raw": "raw per-view",
    }
    for name in evaluated:
        rs = by[name]
        v = re.split(r" [(\[]", name)[0]
        label = names[v] + name[len(v) :]
        secs = _mean([{"s": r["train_s"] + r["eval_s"]} for r in rs], "s")
        print(
            f"| {label} | {kinds[VARIANTS[v][0]]} | {_mean(rs, 'paraphrase'):.3f} | {_mean(rs, 'description'):.3f} | "
            f"{_mean(rs, 'category'):.3f} | {_mean(rs, 'lexical'):.3f} | {_mean(rs, 'class'):.3f} | "
            f"{_mean(rs, 'relational'):.3f} | {_mean(rs, 'logit_offset'):+.2f} | {secs:.0f} |"
        )

    failed = []
    if "hts" in by:
        hts = by["hts"]
        for g in GROUPS:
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
