"""Build (and push) the images that deploy/images.json lists, from the repository root.

    python deploy/build_images.py                 # build every image
    python deploy/build_images.py --variant gpu   # only the GPU image
    python deploy/build_images.py --push          # build, then docker push each tag
    python deploy/build_images.py --print         # print the docker commands, run nothing

deploy/images.json is the one list of images: the Kubernetes manifests and the cluster-launcher
YAML may name only its tags (tests/test_deploy.py checks that).
"""

from __future__ import annotations

import argparse
import json
import shlex
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
IMAGES = ROOT / "deploy" / "images.json"


def load_images(path: Path = IMAGES) -> dict:
    return json.loads(path.read_text())


def build_commands(images: dict, variant: str | None = None, push: bool = False) -> list[list[str]]:
    """The docker commands that build (and push) the listed images, in order."""
    commands = []
    for image in images["images"]:
        if variant is not None and image["variant"] != variant:
            continue
        cmd = ["docker", "build", "-f", image["dockerfile"]]
        for key, value in image.get("build_args", {}).items():
            cmd += ["--build-arg", f"{key}={value}"]
        cmd += ["-t", image["tag"], images.get("context", ".")]
        commands.append(cmd)
        if push:
            commands.append(["docker", "push", image["tag"]])
    return commands


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--variant", choices=("cpu", "gpu"), help="only the image of this variant")
    parser.add_argument("--push", action="store_true", help="docker push each tag after building it")
    parser.add_argument("--print", dest="dry_run", action="store_true", help="print the commands, run nothing")
    args = parser.parse_args(argv)
    for cmd in build_commands(load_images(), args.variant, args.push):
        print("+", shlex.join(cmd), flush=True)
        if not args.dry_run:
            r = subprocess.run(cmd, cwd=ROOT)
            if r.returncode != 0:
                return r.returncode
    return 0


if __name__ == "__main__":
    sys.exit(main())
