"""`trackref3d eval` of one field with two source trees side by side: seconds per view, peak memory and
the mIoU of every query group, so that a faster evaluation is shown to give the same numbers.

    .venv/bin/python benchmarks/eval_speed_bench.py --field W/field.pt --baseline-tree /work/wt-old
                                                    [--views 0007,0047,0095] [--groups category,description,paraphrase]
                                                    [--calibration constant] [--threads 1] [--order baseline,current]

``--baseline-tree`` is a checkout of the implementation to compare with (``git worktree add
/work/wt-old <commit>``); the current one is this repository. Each run is the user's command, ``python
-m trackref3d.cli eval --field F --views V --groups G --overlays none --json``, as a child process with
``OMP_NUM_THREADS=--threads`` and ``PYTHONPATH`` set to the tree, one after the other in ``--order`` (on a
machine shared with other work, run it twice with the order reversed). Per run: wall seconds, seconds per
view (the whole command over the views: loading the field and scene included), the child's peak RSS
(GNU ``/usr/bin/time``),
and each group's mIoU; then the speed-up and the largest mIoU difference.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def run_eval(tree: Path, args: argparse.Namespace) -> dict:
    cmd = [sys.executable, "-m", "trackref3d.cli", "eval", "--field", args.field, "--views", args.views]
    cmd += ["--groups", args.groups, "--overlays", "none", "--json", "--calibration", args.calibration]
    env = {**os.environ, "OMP_NUM_THREADS": str(args.threads), "PYTHONPATH": str(tree)}
    t0 = time.perf_counter()
    # GNU time reports the child's own peak RSS (KiB) on its last stderr line.
    done = subprocess.run(["/usr/bin/time", "-f", "maxrss_kb=%M", *cmd], capture_output=True, text=True, env=env, cwd=tree)
    seconds = time.perf_counter() - t0
    if done.returncode != 0:
        sys.exit(f"{tree}: eval failed ({done.returncode}):\n{done.stderr[-3000:]}")
    peak = int(done.stderr.strip().splitlines()[-1].split("=", 1)[1])
    report = json.loads(done.stdout)
    groups = {g: c["miou"] for g, c in report["summary"]["groups"].items()}
    return {
        "tree": str(tree),
        "seconds": seconds,
        "per_view": seconds / len(report["views"]),
        "peak_gb": peak / 2**20,
        "groups": groups,
        "pairs": report["summary"]["all"]["pairs"],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--field", required=True)
    ap.add_argument("--baseline-tree", required=True, type=Path)
    ap.add_argument("--views", default="0007,0047,0095")
    ap.add_argument("--groups", default="category,description,paraphrase")
    ap.add_argument("--calibration", default="field")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--order", default="baseline,current")
    ap.add_argument("--json", type=Path, help="also write the results here")
    args = ap.parse_args()
    trees = {"baseline": args.baseline_tree.resolve(), "current": ROOT}
    results = {}
    for name in args.order.split(","):
        results[name] = run_eval(trees[name], args)
        r = results[name]
        print(
            f"{name:8s} {r['seconds']:8.1f} s  {r['per_view']:7.1f} s/view  peak {r['peak_gb']:.2f} GB  pairs {r['pairs']}  {r['groups']}"
        )
    base, cur = results["baseline"], results["current"]
    diff = max(abs((base["groups"][g] or 0) - (cur["groups"][g] or 0)) for g in base["groups"])
    print(f"speed-up per view: {base['per_view'] / cur['per_view']:.2f}x; largest mIoU difference {diff:.4f}")
    if args.json:
        args.json.write_text(json.dumps({"args": vars(args), **results}, indent=1, default=str))


if __name__ == "__main__":
    main()
