"""GPU check of the renderer: the torch backend on CUDA against gsplat's CUDA rasterizer.

    python benchmarks/render_gpu_check.py [--data ../shared/data] [--out DIR]

Needs a CUDA device, a CUDA build of torch and gsplat 1.5.3 with its kernels compiled
(``pip install '.[gpu]'``; the first gsplat call compiles them with ninja, several minutes,
so export ``TORCH_CUDA_ARCH_LIST`` for the card, e.g. ``9.0`` for an H100). Renders the same
scenes with both backends and prints the max abs difference of rgb and of a 4-channel
feature (target < 1e-3) and both timings. gsplat clamps alpha at 0.999 in its kernels, so
the torch backend is run with ``alpha_max=0.999`` for the comparison (its default is 3DGS's
0.99). A JSON summary goes to ``--out`` when given.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from trackref3d.render import rasterize  # noqa: E402
from trackref3d.scene.camera import Camera  # noqa: E402
from trackref3d.scene.gaussians import GaussianCloud  # noqa: E402

from render_reference import orbit_cameras, random_camera, random_cloud  # noqa: E402


def scenes(data: Path):
    yield "random-20k", random_cloud(20_000, seed=0, spread=1.0, log_scale=(-4.0, -2.0)), random_camera(0, width=320, height=240)
    dog = data / "plush_dog" / "gaussians.ply"
    if dog.exists():
        from trackref3d.scene import read_ply

        cloud = read_ply(str(dog))
        means = cloud.means.numpy().astype(np.float64)
        yield "plush_dog", cloud, orbit_cameras(means.mean(0), 0.6, 1, up=(0.0, -1.0, 0.0), width=640, height=480)[0]
    garden = data / "garden_points" / "test_garden.npz"
    if garden.exists():
        z = np.load(garden)
        m = torch.from_numpy(z["means3d"]).float()
        n = len(m)
        g = torch.Generator().manual_seed(0)
        cloud = GaussianCloud(
            m,
            torch.nn.functional.normalize(torch.randn(n, 4, generator=g), dim=-1),
            torch.log(0.01 * torch.exp(0.3 * torch.randn(n, 3, generator=g))),
            1.0 + torch.randn(n, generator=g),
            ((torch.from_numpy(z["colors"]).float() / 255 - 0.5) / 0.28209479177387814)[:, None],
        )
        K = z["Ks"][0]
        yield (
            "garden",
            cloud,
            Camera(K[0, 0], K[1, 1], K[0, 2], K[1, 2], int(z["width"]), int(z["height"]), z["viewmats"][0].astype(np.float64)),
        )


def timed(fn, repeats=5):
    fn()
    torch.cuda.synchronize()
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        torch.cuda.synchronize()
        best = min(best, time.perf_counter() - t)
    return out, best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data")
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    if not torch.cuda.is_available():
        sys.exit("error: no CUDA device; this check compares the CUDA backends")
    print(f"torch {torch.__version__}, {torch.cuda.get_device_name()}")
    results = []
    for name, cloud, cam in scenes(args.data):
        cloud = cloud.to("cuda")
        feats = torch.rand(len(cloud), 4, device="cuda", generator=torch.Generator("cuda").manual_seed(0))
        t0 = time.perf_counter()
        ref, t_gsplat = timed(lambda: rasterize(cloud, cam, features=feats, backend="gsplat"))  # noqa: B023
        first = time.perf_counter() - t0
        ours, t_torch = timed(lambda: rasterize(cloud, cam, features=feats, backend="torch", alpha_max=0.999))  # noqa: B023
        row = {
            "scene": name,
            "gaussians": len(cloud),
            "size": f"{cam.width}x{cam.height}",
            "rgb_max_abs": float((ours.rgb - ref.rgb).abs().max()),
            "features_max_abs": float((ours.features - ref.features).abs().max()),
            "alpha_max_abs": float((ours.alpha - ref.alpha).abs().max()),
            "torch_ms": t_torch * 1e3,
            "gsplat_ms": t_gsplat * 1e3,
            "gsplat_first_call_s": first,
        }
        ok = row["rgb_max_abs"] < 1e-3 and row["features_max_abs"] < 1e-3
        print(
            f"{name:11s} {row['size']:>8} N={row['gaussians']:>7}  |rgb| {row['rgb_max_abs']:.1e}  |feat| {row['features_max_abs']:.1e}"
            f"  torch {row['torch_ms']:7.1f} ms  gsplat {row['gsplat_ms']:6.2f} ms  ({row['torch_ms'] / row['gsplat_ms']:.0f}x)"
            f"  {'ok' if ok else 'ABOVE 1e-3'}"
        )
        results.append(row)
    if args.out:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "render_gpu_check.json").write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
