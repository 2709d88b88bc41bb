"""Renderer benchmark: ratios measured side by side in one run (these machines are noisy).

    .venv/bin/python benchmarks/render_bench.py [--quick] [--repeats 3]

Prints, for the garden point cloud (real, non-uniform; replicated with jitter for 150k)
rendered as small anisotropic Gaussians through its own camera:
  (a) render_cached vs rasterize for a 1-channel feature (target: cached >= 20x faster),
      and what capping the lists at k contributors per pixel costs in accuracy,
  (b) rasterize vs a naive dense compositor (every pixel x every visible Gaussian, sorted by
      depth, cumulative product; chunked over pixels so it fits) (target: >= 10x at 30k),
  (c) Gaussian-pixel evaluations per second of rasterize on this CPU,
  and the peak memory of rasterize at 320x240 with 150k Gaussians, measured in a fresh
  process (target: < 4 GiB).
Times are the best of ``--repeats`` runs, alternating the two sides of each ratio.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from functools import partial
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from trackref3d.render import contributions, project_gaussians, rasterize, render_cached  # noqa: E402
from trackref3d.render.composite import composite  # noqa: E402
from trackref3d.scene.camera import Camera  # noqa: E402
from trackref3d.scene.gaussians import SH_C0, GaussianCloud  # noqa: E402

DATA = Path(os.environ.get("TRACKREF3D_TEST_DATA", ROOT.parent / "shared" / "data"))


def garden_scene(n: int, width: int, height: int, seed: int = 0) -> tuple[GaussianCloud, Camera]:
    z = np.load(DATA / "garden_points" / "test_garden.npz")
    means = torch.from_numpy(z["means3d"]).float()
    colors = torch.from_numpy(z["colors"]).float() / 255.0
    crop = (means.abs() <= 2).all(dim=1)
    means, colors = means[crop], colors[crop]
    g = torch.Generator().manual_seed(seed)
    if n <= len(means):
        pick = torch.randperm(len(means), generator=g)[:n]
    else:
        pick = torch.randint(0, len(means), (n,), generator=g)
        pick[: len(means)] = torch.arange(len(means))
    means = means[pick] + (torch.arange(n) >= len(means)).float()[:, None] * 0.01 * torch.randn(n, 3, generator=g)
    colors = colors[pick]
    # Fewer points need larger splats to cover the same surfaces.
    base = 0.01 * (111_785 / n) ** 0.5
    cloud = GaussianCloud(
        means=means,
        quats=torch.nn.functional.normalize(torch.randn(n, 4, generator=g), dim=-1),
        log_scales=torch.log(base * torch.exp(0.3 * torch.randn(n, 3, generator=g))),
        opacity_logits=1.0 + torch.randn(n, generator=g),
        sh=((colors - 0.5) / SH_C0)[:, None, :],
    )
    K = z["Ks"][0]
    sx, sy = width / float(z["width"]), height / float(z["height"])
    cam = Camera(K[0, 0] * sx, K[1, 1] * sx, K[0, 2] * sx, K[1, 2] * sy, width, height, z["viewmats"][0].astype(np.float64))
    return cloud, cam


@torch.no_grad()
def naive_dense(cloud: GaussianCloud, cam: Camera, values: torch.Tensor, pixel_chunk_elements: int = 1 << 25) -> torch.Tensor:
    """Every pixel x every visible Gaussian (no tiles): alpha matrix, depth order, cumprod."""
    proj = project_gaussians(cloud, cam)
    vis = torch.nonzero(proj.visible).squeeze(1)
    vis = vis[torch.argsort(proj.depths[vis], stable=True)]  # the data has duplicate points: ties by id, as the rasterizer
    m, con, o, v = proj.means2d[vis], proj.conics[vis], cloud.opacities[vis], values[vis].reshape(len(vis), -1)
    ys, xs = torch.meshgrid(torch.arange(cam.height), torch.arange(cam.width), indexing="ij")
    px, py = xs.reshape(-1).float() + 0.5, ys.reshape(-1).float() + 0.5
    out = torch.zeros(len(px), v.shape[1])
    step = max(1, pixel_chunk_elements // max(len(vis), 1))
    for s in range(0, len(px), step):
        dx = m[None, :, 0] - px[s : s + step, None]
        dy = m[None, :, 1] - py[s : s + step, None]
        sigma = 0.5 * (con[None, :, 0] * dx * dx + con[None, :, 2] * dy * dy) + con[None, :, 1] * dx * dy
        alpha = (o[None] * torch.exp(-sigma)).clamp(max=0.99)
        alpha = torch.where((sigma >= 0) & (alpha >= 1 / 255), alpha, 0.0)
        through = torch.cumprod(1 - alpha, dim=1)
        alpha = torch.where(through > 1e-4, alpha, 0.0)
        out[s : s + step] = (alpha * through / (1 - alpha)) @ v
    return out.reshape(cam.height, cam.width, -1)


def best_of(fns: list, repeats: int) -> list[float]:
    """Best wall time of each function, alternating between them ``repeats`` times."""
    best = [float("inf")] * len(fns)
    for _ in range(repeats):
        for i, fn in enumerate(fns):
            t = time.perf_counter()
            fn()
            best[i] = min(best[i], time.perf_counter() - t)
    return best


def _status_kib(field: str) -> int:
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    raise RuntimeError(f"{field} not in /proc/self/status")


def peak_memory_child(n: int, width: int, height: int) -> None:
    cloud, cam = garden_scene(n, width, height)
    feature = torch.rand(n, 1)
    # Reset the peak-RSS counter (VmHWM) so the scene's own set-up does not count.
    with open("/proc/self/clear_refs", "w") as fh:
        fh.write("5")
    base = _status_kib("VmRSS")
    rasterize(cloud, cam, features=feature)
    peak = _status_kib("VmHWM")
    print(json.dumps({"baseline_kib": base, "peak_kib": peak}))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--quick", action="store_true", help="smaller sizes only (a smoke run)")
    ap.add_argument("--_peak", nargs=3, type=int, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args._peak:
        peak_memory_child(*args._peak)
        return

    sizes = [(160, 120)] if args.quick else [(160, 120), (320, 240)]
    counts = [30_000] if args.quick else [30_000, 150_000]
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, garden_points scene\n")
    print("(a) render_cached vs rasterize, 1-channel feature")
    print(f"{'size':>9} {'gaussians':>9} {'visible':>8} {'entries/px':>10} {'rasterize':>10} {'cached':>9} {'ratio':>7}  cache")
    full_times = {}
    for n in counts:
        for w, h in sizes:
            cloud, cam = garden_scene(n, w, h)
            f = torch.rand(n, 1)
            c = contributions(cloud, cam)
            entries = composite(project_gaussians(cloud, cam), cloud.opacities, w, h)
            t_full, t_cached = best_of([partial(rasterize, cloud, cam, features=f), partial(render_cached, c, f)], args.repeats)
            full_times[(n, w, h)] = (t_full, entries.stats)
            ratio = t_full / t_cached
            size_mb = len(c.to_bytes()) / 2**20
            print(
                f"{w}x{h:<5} {n:>9} {entries.stats['visible']:>8} {c.num_entries / c.num_pixels:>10.1f} "
                f"{t_full * 1e3:>8.0f}ms {t_cached * 1e3:>7.1f}ms {ratio:>6.0f}x  {size_mb:.1f} MB  "
                f"{'ok' if ratio >= 20 else 'BELOW TARGET 20x'}"
            )

    print("\n(a') capped lists vs complete, 1-channel feature in [0, 1], 160x120, 30k Gaussians")
    print(f"{'k':>6} {'entries/px':>10} {'residual>=1e-3':>15} {'err>1e-4':>9} {'err>1e-3':>9} {'max err':>8}")
    cloud, cam = garden_scene(30_000, 160, 120)
    f = torch.rand(30_000, 1)
    full = rasterize(cloud, cam, features=f).features
    assert full is not None
    for k in (16, 32, 64, 128, None):
        c = contributions(cloud, cam, k=k)
        err = (render_cached(c, f) - full).abs().reshape(-1)
        print(
            f"{str(k):>6} {c.num_entries / c.num_pixels:>10.1f} {float((c.residual >= 1e-3).float().mean()):>15.1%} "
            f"{float((err > 1e-4).float().mean()):>9.1%} {float((err > 1e-3).float().mean()):>9.1%} {float(err.max()):>8.1e}"
        )

    print("\n(b) rasterize vs naive dense compositor (all pixels x all visible Gaussians)")
    print(f"{'size':>9} {'gaussians':>9} {'rasterize':>10} {'naive':>9} {'ratio':>7}  max |diff|")
    for w, h in sizes:
        n = 30_000
        cloud, cam = garden_scene(n, w, h)
        f = torch.rand(n, 1)
        ours = rasterize(cloud, cam, features=f).features
        assert ours is not None
        naive = naive_dense(cloud, cam, f)
        t_full, t_naive = best_of(
            [partial(rasterize, cloud, cam, features=f), partial(naive_dense, cloud, cam, f)], max(1, args.repeats - 1)
        )
        diff = float((ours - naive).abs().max())
        print(
            f"{w}x{h:<5} {n:>9} {t_full * 1e3:>8.0f}ms {t_naive * 1e3:>7.0f}ms {t_naive / t_full:>6.1f}x  {diff:.1e}  "
            f"{'ok' if t_naive / t_full >= 10 else 'BELOW TARGET 10x'}"
        )
    print("    150k Gaussians: not run naive (P x N = 2.9e9-1.2e10 evaluations, minutes per view)")

    print("\n(c) Gaussian-pixel evaluations per second of rasterize")
    for (n, w, h), (t, st) in full_times.items():
        print(
            f"{w}x{h:<5} {n:>7}: {st['evaluations'] / t / 1e6:7.1f} M/s listed (tile intersections x 256 px), "
            f"{st['evaluated'] / t / 1e6:7.1f} M/s computed incl. padding, {st['steps']} steps"
        )

    if not args.quick:
        out = subprocess.run(
            [sys.executable, __file__, "--_peak", "150000", "320", "240"], capture_output=True, text=True, check=True
        )
        mem = json.loads(out.stdout.strip().splitlines()[-1])
        peak_gib, delta_gib = mem["peak_kib"] / 2**20, (mem["peak_kib"] - mem["baseline_kib"]) / 2**20
        print(
            f"\npeak memory, rasterize 320x240, 150k Gaussians: process peak {peak_gib:.2f} GiB, "
            f"{delta_gib:.2f} GiB above the loaded scene and torch  {'ok' if peak_gib < 4 else 'ABOVE TARGET 4 GiB'}"
        )


if __name__ == "__main__":
    main()
