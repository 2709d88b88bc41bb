"""The SynthRef scenes the benchmarks share: the same options, and one published scene per seed,
generated into ``--workdir`` (or a temporary folder) and reused there on later runs."""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from trackref3d import storage
from trackref3d.synth.generate import SceneParams, make_scene


def add_scene_arguments(ap: argparse.ArgumentParser, *, seeds: int = 5, seeds_help: str = "scenes 0..N-1") -> None:
    """``--seeds --objects --views --size --workdir`` (6 objects, 48 views, 160x120 by default)."""
    ap.add_argument("--seeds", type=int, default=seeds, help=seeds_help)
    ap.add_argument("--objects", type=int, default=6)
    ap.add_argument("--views", type=int, default=48)
    ap.add_argument("--size", default="160x120", help="WxH")
    ap.add_argument("--workdir", help="keep the scenes here and reuse them on later runs")


def image_size(args: argparse.Namespace) -> tuple[int, int]:
    """``(width, height)`` of ``--size``."""
    width, height = (int(v) for v in args.size.lower().split("x"))
    return width, height


def scene_root(args: argparse.Namespace, prefix: str) -> Path:
    """``--workdir``, or a new temporary folder named after the benchmark."""
    return Path(args.workdir) if args.workdir else Path(tempfile.mkdtemp(prefix=prefix))


def published_scene(root: Path, seed: int, args: argparse.Namespace) -> tuple[str, float | None]:
    """``(uri, seconds)``: the scene of ``seed`` under ``root``, generated first when it is not published
    there (``seconds`` is the generation time, None when an earlier run's scene was reused)."""
    width, height = image_size(args)
    uri = str(root / f"s{seed}-o{args.objects}-v{args.views}-{width}x{height}")
    if storage.is_published(uri):
        return uri, None
    t = time.perf_counter()
    make_scene(uri, SceneParams(seed=seed, objects=args.objects, views=args.views, width=width, height=height))
    seconds = time.perf_counter() - t
    print(f"generated scene {seed} in {seconds:.1f} s: {uri}", flush=True)
    return uri, seconds
