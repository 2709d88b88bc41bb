"""contributions() benchmark: this tree's compositor against a previous commit's, side by side.

    .venv/bin/python benchmarks/contributions_bench.py [--quick] [--repeats 3] [--ref 0bb2560]
                                                       [--sizes 160x120,320x240,480x360,960x720]

Scenes: SynthRef-like clouds from ``build_scene``: the default ``SceneParams()`` (~31k
Gaussians) and a dense one (12 objects at 0.7 mm surfel spacing, ~1.08M Gaussians; below the
CLI's 1 mm floor, so its check is bypassed here), seen through view 0 at each of ``--sizes``
(``--quick``: 960x720 for the dense cloud, 160x120 for the small one). 320x240 is the working
resolution of supports (``--support-size 320``).

Each measurement is one ``contributions()`` call in a fresh subprocess: the old side imports
``trackref3d`` extracted from ``--ref`` by ``git archive``, the new side this tree. The two
alternate, ``--repeats`` times each; the table shows the best time, the largest peak RSS
(``ru_maxrss`` of the child, which includes the cloud itself), the entries, old/new ratios,
whether the two entry sets are identical (same CSR offsets and ids, hence the same order),
and the max abs differences of the weights and of the transmittance.
"""

from __future__ import annotations

import argparse
import json
import os
import pickle
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def child(package_root: str, scene_file: str, out_file: str, save: bool) -> None:
    """Load the scene, time one contributions() call, report JSON on stdout (and save the entries)."""
    import torch

    import trackref3d
    from trackref3d.render import contributions
    from trackref3d.scene.gaussians import GaussianCloud

    if not Path(trackref3d.__file__).resolve().is_relative_to(Path(package_root).resolve()):
        raise SystemExit(f"imported {trackref3d.__file__}, expected a package under {package_root}")
    with open(scene_file, "rb") as f:
        tensors, camera = pickle.load(f)
    cloud = GaussianCloud(*tensors)
    start = time.perf_counter()
    c = contributions(cloud, camera)
    seconds = time.perf_counter() - start
    if save:
        torch.save({"offsets": c.offsets, "ids": c.ids, "weights": c.weights, "transmittance": c.transmittance}, out_file)
    peak_kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    print(
        json.dumps({"seconds": seconds, "peak_kib": peak_kib, "entries": int(c.num_entries), "threads": torch.get_num_threads()})
    )


def build(name: str, width: int, height: int, scene_file: str) -> int:
    """Write ``(cloud tensors, camera 0)`` of scene ``name`` at ``width x height``; returns the Gaussian count."""
    from trackref3d.synth.generate import SceneParams, build_scene

    class DenseParams(SceneParams):
        def check(self) -> None:  # the CLI's spacing floor does not apply to a benchmark cloud
            pass

    params = DenseParams(objects=12, spacing=0.0007, views=8) if name == "1M" else SceneParams(views=8)
    built = build_scene(type(params)(**{**params.__dict__, "width": width, "height": height}))
    g = built.gaussians
    with open(scene_file, "wb") as f:
        pickle.dump(((g.means, g.quats, g.log_scales, g.opacity_logits, g.sh), built.cameras[0]), f)
    return len(g)


def run_side(package_root: str, scene_file: str, out_file: str, save: bool) -> dict:
    env = {**os.environ, "PYTHONPATH": package_root}
    cmd = [sys.executable, __file__, "--_child", package_root, scene_file, out_file, "1" if save else "0"]
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
    if done.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{done.stderr[-3000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def compare(old_file: str, new_file: str) -> tuple[bool, float, float]:
    import torch

    old, new = torch.load(old_file), torch.load(new_file)
    same = torch.equal(old["offsets"], new["offsets"]) and torch.equal(old["ids"], new["ids"])
    w_diff = float((old["weights"].double() - new["weights"].double()).abs().max()) if same and len(new["ids"]) else float("nan")
    t_diff = float((old["transmittance"].double() - new["transmittance"].double()).abs().max())
    return same, w_diff, t_diff


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--quick", action="store_true", help="960x720 on the dense cloud and 160x120 on the small one only")
    ap.add_argument("--ref", default="0bb2560", help="git ref of the old implementation")
    ap.add_argument("--sizes", default="160x120,320x240,480x360,960x720", help="image sizes, WxH, comma-separated")
    ap.add_argument("--_child", nargs=4, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args._child:
        package_root, scene_file, out_file, save = args._child
        child(package_root, scene_file, out_file, save == "1")
        return

    sys.path.insert(0, str(ROOT))
    sizes = [tuple(int(v) for v in size.split("x")) for size in args.sizes.split(",")]
    cases = [("1M", (960, 720)), ("33k", (160, 120))] if args.quick else [(n, s) for n in ("1M", "33k") for s in sizes]
    with tempfile.TemporaryDirectory(prefix="contributions-bench-") as tmp:
        old_root = Path(tmp) / "old"
        old_root.mkdir()
        archive = subprocess.run(["git", "-C", str(ROOT), "archive", args.ref, "trackref3d"], capture_output=True, check=True)
        subprocess.run(["tar", "-x", "-C", str(old_root)], input=archive.stdout, check=True)
        print(f"old: {args.ref} ({old_root}), new: {ROOT}; best of {args.repeats}, fresh subprocess per call\n")
        header = (
            f"{'scene':>5} {'gaussians':>9} {'size':>8} {'old s':>7} {'new s':>7} {'ratio':>6} {'old GB':>7} {'new GB':>7} "
            f"{'entries':>9} {'identical':>9} {'max|dw|':>8} {'max|dT|':>8}"
        )
        print(header, flush=True)
        for name, (w, h) in cases:
            scene_file = str(Path(tmp) / "scene.pkl")
            n = build(name, w, h, scene_file)
            files = {side: str(Path(tmp) / f"{side}.pt") for side in ("old", "new")}
            roots = {"old": str(old_root), "new": str(ROOT)}
            runs: dict[str, list[dict]] = {"old": [], "new": []}
            for r in range(args.repeats):
                for side in ("old", "new") if r % 2 == 0 else ("new", "old"):
                    runs[side].append(run_side(roots[side], scene_file, files[side], save=r == 0))
            same, w_diff, t_diff = compare(files["old"], files["new"])
            best = {side: min(x["seconds"] for x in runs[side]) for side in runs}
            peak = {side: max(x["peak_kib"] for x in runs[side]) / 2**20 for side in runs}
            print(
                f"{name:>5} {n:>9} {f'{w}x{h}':>8} {best['old']:>7.2f} {best['new']:>7.2f} {best['old'] / best['new']:>5.1f}x "
                f"{peak['old']:>7.2f} {peak['new']:>7.2f} {runs['new'][0]['entries']:>9} {str(same):>9} "
                f"{w_diff:>8.1e} {t_diff:>8.1e}",
                flush=True,
            )


if __name__ == "__main__":
    main()
