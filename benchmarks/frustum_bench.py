"""What frustum culling saves per view: the contributions of views that see part of a room, with the
Gaussians outside the frustum projected (as before) and not projected at all (as now).

    .venv/bin/python benchmarks/frustum_bench.py [--tier 1M] [--size 320x240] [--cameras 0,2,4,6] [--zoom 1,2,3]
                                                 [--repeats 3]

The room is the 12-object SynthRef room of ``benchmarks/scale_bench.py`` at a density tier (``1M``:
the ``large`` profile's 1.12M Gaussians; ``33k``, ``250k``), its orbit cameras scaled to ``--size``
(320x240 is the working resolution ``--support-size 320`` gives a 960x720 view). Each camera looks
at the room's centre; ``--zoom Z`` multiplies its focal lengths by Z (a narrower field of view, the
same image size: the frustum holds a smaller part of the room, as a close-up or handheld view does).

Per camera, in this process with one torch thread, alternating, best of ``--repeats``:

- ``all``: :func:`~trackref3d.render.project_gaussians` (every Gaussian projected) then
  :func:`~trackref3d.render.composite.composite`: the contributions without culling;
- ``culled``: :func:`~trackref3d.render.contributions` (Gaussians outside the frustum skipped,
  :func:`~trackref3d.render.rasterizer.project_in_view`);
- the projection alone both ways.

It checks that both give the same entries (ids, weights, offsets) and prints the share of Gaussians
that reach the frustum test's bounds, the seconds and the speed-up.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from scale_bench import _cloud_and_camera  # noqa: E402


def _best(fn, repeats: int) -> tuple[float, Any]:
    best, out = float("inf"), None
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return best, out


def _measure(g, cam, repeats: int) -> dict:
    """One camera's share of Gaussians reaching the frustum and the best seconds of each way."""
    import torch

    from trackref3d.render import contributions, project_gaussians
    from trackref3d.render.composite import composite
    from trackref3d.render.projection import camera_matrices, may_reach_image
    from trackref3d.render.rasterizer import project_in_view

    w, h = cam.width, cam.height
    viewmat, K = camera_matrices(cam)
    out = {"reach": float(may_reach_image(g.means, g.scales, viewmat, K, w, h).double().mean())}
    with torch.no_grad():
        out["project_all"], _ = _best(lambda: project_gaussians(g, cam), repeats)
        out["project_culled"], _ = _best(lambda: project_in_view(g, cam), repeats)
        out["all"] = out["culled"] = float("inf")
        for _ in range(repeats):  # alternating, so load on the machine hits both alike
            s, full = _best(lambda: composite(project_gaussians(g, cam), g.opacities, w, h), 1)
            out["all"] = min(out["all"], s)
            s, got = _best(lambda: contributions(g, cam), 1)
            out["culled"] = min(out["culled"], s)
    out["same"] = bool(
        torch.equal(got.offsets, full.offsets) and torch.equal(got.ids, full.ids) and torch.equal(got.weights, full.weights)
    )
    return out


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--tier", default="1M", choices=("33k", "250k", "1M"))
    ap.add_argument("--size", default="320x240", help="WxH of the views")
    ap.add_argument("--cameras", default="0,2,4,6", help="orbit camera indices (of 8)")
    ap.add_argument("--zoom", default="1,2,3", help="focal length factors")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args(argv)

    import torch

    from trackref3d.scene.camera import Camera

    torch.set_num_threads(1)
    width, height = (int(x) for x in args.size.split("x"))
    t = time.perf_counter()
    built, _ = _cloud_and_camera(args.tier, width, height)
    g = built.gaussians
    print(f"{args.tier}: {len(g)} Gaussians, {width}x{height}, built in {time.perf_counter() - t:.1f} s; one thread")
    print("| zoom | camera | reach the frustum | projection: all / culled | contributions: all / culled | speed-up |")
    print("|---:|---|---:|---:|---:|---:|")
    for zoom in (float(z) for z in args.zoom.split(",")):
        totals = [0.0, 0.0]
        for i in (int(c) for c in args.cameras.split(",")):
            c = built.cameras[i]
            cam = Camera(c.fx * zoom, c.fy * zoom, c.cx, c.cy, c.width, c.height, c.world_to_camera)
            m = _measure(g, cam, args.repeats)
            if not m["same"]:
                raise SystemExit(f"zoom {zoom:g}, camera {i}: the culled contributions differ from the full ones")
            totals[0] += m["all"]
            totals[1] += m["culled"]
            print(
                f"| {zoom:g} | {i} | {m['reach']:.0%} | {m['project_all']:.2f} / {m['project_culled']:.2f} s "
                f"| {m['all']:.2f} / {m['culled']:.2f} s | {m['all'] / m['culled']:.2f}x |"
            )
        print(f"zoom {zoom:g}: {totals[0]:.2f} s -> {totals[1]:.2f} s ({totals[0] / totals[1]:.2f}x), the same entries")


if __name__ == "__main__":
    main()
