"""The rendering ceiling on SynthRef test views, and what evaluating it costs.

    .venv/bin/python benchmarks/eval_ceiling_bench.py [--seeds 3] [--objects 6] [--views 48] [--size 160x120]
                                                      [--workdir DIR] [--caps 1,2,4,8]

Per seed: a SynthRef scene (generated into ``--workdir`` and reused there, or a temporary folder),
:class:`trackref3d.eval.GaussianLabelPredictor` (every Gaussian labelled with its true object) on the
default query set (categories, descriptions, paraphrases) of the test views, with complete
contribution lists and with each pixel's list capped at ``k``. Prints mIoU per group, pairs and
skipped pairs, and wall / CPU time of the evaluation (contributions included) and of writing the
report with overlays. Numbers are measurements, not assertions.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

import torch


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--objects", type=int, default=6)
    ap.add_argument("--views", type=int, default=48)
    ap.add_argument("--size", default="160x120")
    ap.add_argument("--workdir", default=None)
    ap.add_argument("--caps", default="1,2,4,8")
    args = ap.parse_args()
    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "1")))

    from trackref3d.eval import DEFAULT_GROUPS, GaussianLabelPredictor, evaluate, synthref_queries, write_report
    from trackref3d.synth import load_synthref
    from trackref3d.synth.generate import SceneParams, make_scene

    w, h = (int(v) for v in args.size.lower().split("x"))
    caps = [int(k) for k in args.caps.split(",") if k.strip()]
    work = args.workdir or tempfile.mkdtemp(prefix="eval-ceiling-")
    print(f"scenes in {work}; torch threads {torch.get_num_threads()}")
    header = (
        f"{'seed':>4} {'k':>5} "
        + " ".join(f"{g:>11}" for g in DEFAULT_GROUPS)
        + f" {'pairs':>6} {'skip':>5} {'wall s':>7} {'cpu s':>6}"
    )
    print(header)
    for seed in range(args.seeds):
        uri = os.path.join(work, f"s{seed}-o{args.objects}-v{args.views}-{w}x{h}")
        if not os.path.exists(os.path.join(uri, "_SUCCESS")):
            make_scene(uri, SceneParams(seed=seed, objects=args.objects, views=args.views, width=w, height=h))
        synth = load_synthref(uri)
        queries = synthref_queries(synth)
        for k in [None, *caps]:
            t, c = time.perf_counter(), time.process_time()
            pred = GaussianLabelPredictor.from_synthref(synth, k=k)
            ev = evaluate(pred, queries, views=synth.split["test"], instances=synth.instance_map, keep_masks=k is None)
            wall, cpu = time.perf_counter() - t, time.process_time() - c
            skipped = sum(p.skipped for p in ev.pairs)
            cells = " ".join(f"{ev.miou(g):>11.4f}" for g in DEFAULT_GROUPS)
            print(f"{seed:>4} {str(k or 'all'):>5} {cells} {len(ev.pairs) - skipped:>6} {skipped:>5} {wall:>7.2f} {cpu:>6.2f}")
            if k is None:
                t, c = time.perf_counter(), time.process_time()
                write_report(ev, os.path.join(work, f"report-s{seed}"), load_image=synth.scene.load_image, overwrite=True)
                print(f"     report with overlays: {time.perf_counter() - t:.2f} s wall, {time.process_time() - c:.2f} s CPU")


if __name__ == "__main__":
    main()
