"""The last step of deploy/Dockerfile: check that an image holds what its variant promises.

    python deploy/check_image.py --variant cpu|gpu --ray-version 2.61.0

Fails (exit 1, one line per problem) when Ray is not the pinned version, when torch is a CUDA
build in the cpu image or a CPU build in the gpu image, when the gpu image lacks gsplat or a
CUDA compiler of torch's CUDA major version (gsplat compiles its kernels with it on first use),
or when the trackref3d command does not start. Needs no GPU.
"""

from __future__ import annotations

import argparse
import re
import shutil
import subprocess
import sys


def problems(variant: str, ray_version: str) -> list[str]:
    import ray
    import torch

    import trackref3d

    found = []
    print(f"trackref3d {trackref3d.__version__}, ray {ray.__version__}, torch {torch.__version__} ({variant} image)")
    if ray.__version__ != ray_version:
        found.append(f"ray {ray.__version__} is installed, the image is for ray {ray_version}")
    cuda = torch.version.cuda
    if variant == "cpu" and cuda is not None:
        found.append(f"torch {torch.__version__} is a CUDA {cuda} build in the cpu image")
    if variant == "gpu":
        if cuda is None:
            found.append(f"torch {torch.__version__} is a CPU build in the gpu image")
        try:
            import gsplat  # noqa: F401
        except ImportError as exc:
            found.append(f"gsplat does not import in the gpu image: {exc}")
        nvcc = shutil.which("nvcc") or shutil.which("/usr/local/cuda/bin/nvcc")
        if nvcc is None:
            found.append(
                "no nvcc in the gpu image: gsplat cannot compile its kernels (the base image must be a CUDA devel image)"
            )
        elif cuda is not None:
            out = subprocess.run([nvcc, "--version"], capture_output=True, text=True, check=True).stdout
            m = re.search(r"release (\d+)\.", out)
            if m is None or m.group(1) != cuda.split(".")[0]:
                found.append(f"nvcc is CUDA {m.group(1) if m else '?'} but torch was built for CUDA {cuda}")
    cli = shutil.which("trackref3d")
    if cli is None:
        found.append("the trackref3d command is not on PATH")
    else:
        r = subprocess.run([cli, "--help"], capture_output=True, text=True)
        if r.returncode != 0:
            found.append(f"trackref3d --help exited {r.returncode}: {r.stderr.strip()[-500:]}")
    return found


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--variant", choices=("cpu", "gpu"), required=True)
    parser.add_argument("--ray-version", required=True)
    args = parser.parse_args(argv)
    found = problems(args.variant, args.ray_version)
    for line in found:
        print(f"error: {line}", file=sys.stderr)
    return 1 if found else 0


if __name__ == "__main__":
    sys.exit(main())
