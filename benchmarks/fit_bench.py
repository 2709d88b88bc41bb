"""Fitting benchmark: ``trackref3d fit`` on the real ``ethiopian_head`` capture on CPU.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/fit_bench.py [--steps N] [--size PX] \
        [--masks background] [--init-gaussians N] [--set NAME=VALUE ...] [--out DIR]

Fits the capture (66 photos at 500x500 with foreground masks, LLFF poses) with ``trackref3d fit``'s
defaults (:class:`~trackref3d.fit.config.FitConfig`: 250 px, half resolution here) except where an
option is given, ``--masks background`` by default, every 8th view held out (9 views: 0, 8, ..., 64), and
prints one JSON line: steps, Gaussians (initial and final), held-out PSNR / SSIM (and the initial
model's), which region they cover (``--masks``: ``background`` puts the object on black, ``loss``
scores foreground pixels only, ``none`` the whole photo), time per step, total time and peak
memory, and ``fg_psnr`` / ``fg_ssim``: the same held-out views scored over the foreground pixels
only, against the photos (whatever ``--masks`` trained with). Any other
:class:`~trackref3d.fit.config.FitConfig` option can be given as ``--set NAME=VALUE``.
``--score-only URI`` prints only the foreground scores of a fit published at URI. Run it with
``OMP_NUM_THREADS=1`` on the shared machine.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from trackref3d.fit import FitConfig, fit_scene, read_report  # noqa: E402
from trackref3d.fit.trainer import evaluate  # noqa: E402
from trackref3d.fit.views import load_views  # noqa: E402
from trackref3d.options import from_dict  # noqa: E402
from trackref3d.scene import load_scene  # noqa: E402

DATA = Path(os.environ.get("TRACKREF3D_TEST_DATA", ROOT.parent / "shared" / "data"))


def _value(text: str):
    for cast in (int, float):
        try:
            return cast(text)
        except ValueError:
            pass
    return {"true": True, "false": False}.get(text.lower(), text)


def foreground_scores(uri: str) -> dict:
    """Held-out PSNR / SSIM of the fit published at ``uri`` over the foreground pixels only."""
    report = read_report(uri)
    scene = load_scene(uri)
    assert scene.gaussians is not None
    config = from_dict(FitConfig, {**report["config"], "masks": "loss"})
    held = set(report["eval_views"])
    views = [v for v in load_views(scene, config.size) if v.view_id in held]
    scores = evaluate(scene.gaussians, views, config, config.sh_degree)
    return {"fg_psnr": round(scores["psnr"], 2), "fg_ssim": round(scores["ssim"], 4), "fg_views": len(views)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default=str(DATA / "ethiopian_head"))
    ap.add_argument("--steps", type=int)
    ap.add_argument("--size", type=int)
    ap.add_argument("--masks", default="background", choices=("none", "loss", "background"))
    ap.add_argument("--init-gaussians", type=int)
    ap.add_argument("--set", action="append", default=[], help="NAME=VALUE of any other FitConfig option")
    ap.add_argument("--out", help="where to publish the fitted scene (default: a temporary folder, removed)")
    ap.add_argument("--score-only", metavar="URI", help="only print the foreground scores of the fit published at URI")
    args = ap.parse_args()
    if args.score_only:
        print(json.dumps(foreground_scores(args.score_only)))
        return
    given = {"steps": args.steps, "size": args.size, "masks": args.masks, "init_gaussians": args.init_gaussians}
    values = {k: v for k, v in given.items() if v is not None}
    for item in args.set:
        name, _, text = item.partition("=")
        values[name.replace("-", "_")] = _value(text)
    config = from_dict(FitConfig, values)
    last = {"t": time.perf_counter()}

    def progress(stage: str, done: int, total: int, rec: dict) -> None:
        if stage == "fit" and (done == total or time.perf_counter() - last["t"] > 60):
            last["t"] = time.perf_counter()
            print(f"step {done}/{total}: loss {rec['loss']:.4f}, {rec['gaussians']} Gaussians", file=sys.stderr, flush=True)

    with tempfile.TemporaryDirectory() as tmp:
        out = args.out or os.path.join(tmp, "fitted")
        report = fit_scene(args.scene, out, config, overwrite=args.out is not None, progress=progress)
        foreground = foreground_scores(out)
    print(
        json.dumps(
            {
                "scene": os.path.basename(args.scene.rstrip("/")),
                "steps": report["steps"],
                "working_size": report["working_size"],
                "masks": config.masks,
                "metric_region": report["metric_region"],
                "train_views": len(report["train_views"]),
                "eval_views": len(report["eval_views"]),
                "initial_gaussians": report["initial_gaussians"],
                "gaussians": report["gaussians"],
                "initial_psnr": round(report["initial_psnr"], 2),
                "psnr": round(report["psnr"], 2),
                "ssim": round(report["ssim"], 4),
                **foreground,
                "fit_s": report["seconds"]["fit"],
                "s_per_step": round(report["seconds"]["fit"] / report["steps"], 3),
                "total_s": report["seconds"]["total"],
                "peak_rss_mb": report["peak_rss_mb"],
                "threads": os.environ.get("OMP_NUM_THREADS"),
                "config": {k: v for k, v in config.to_dict().items() if k in values},
            }
        )
    )


if __name__ == "__main__":
    main()
