# syntax=docker/dockerfile:1
#
# trackref3d on Ray: one recipe, two images. deploy/images.json lists them with their build
# arguments; deploy/build_images.py builds (and pushes) them. The build context is the
# repository root:
#
#   docker build -f deploy/Dockerfile --build-arg VARIANT=cpu -t ghcr.io/trackref3d/trackref3d:0.1.0 .
#   docker build -f deploy/Dockerfile --build-arg VARIANT=gpu -t ghcr.io/trackref3d/trackref3d:0.1.0-gpu .
#
# VARIANT=cpu starts from Ray's CPU image and installs the CPU torch wheel; VARIANT=gpu starts
# from Ray's CUDA image (a CUDA *devel* image, so gsplat can compile its kernels) and installs
# the CUDA torch wheel of the same CUDA version (CUDA, e.g. cu128) plus the [gpu] extra.
#
# No model weights are in the image and nothing is downloaded at run time: mount the weights
# (a PVC or host volume at /models) and name them in the backend specs, e.g.
# --detector florence2:/models/Florence-2-large (deploy/README.md).

# Must equal the ray pin in pyproject.toml.
ARG RAY_VERSION=2.61.0
ARG VARIANT=cpu

# The CUDA build of the gpu variant: both Ray's base image (rayproject/ray:X-py311-cu128) and the
# torch wheel (https://download.pytorch.org/whl/cu128) are taken for it, so that the toolkit gsplat
# compiles its kernels with matches the CUDA torch was built with.
ARG CUDA=cu128

FROM rayproject/ray:${RAY_VERSION}-py311 AS base-cpu
FROM rayproject/ray:${RAY_VERSION}-py311-${CUDA} AS base-gpu

FROM base-${VARIANT}
ARG RAY_VERSION
ARG VARIANT
ARG CUDA

ENV HF_HUB_OFFLINE=1 \
    TRANSFORMERS_OFFLINE=1 \
    HF_HUB_DISABLE_PROGRESS_BARS=1 \
    PYTHONUNBUFFERED=1

# Ray's images run as the user "ray" (uid 1000, group users); /app and /models belong to it.
USER root
RUN mkdir -p /app /models && chown ray:users /app /models
USER ray
WORKDIR /app

# torch first, from the index of the chosen variant, at the version pyproject.toml pins: the
# `pip install .` below then finds torch==X satisfied by X+cpu / X+cuNNN and leaves it alone.
COPY --chown=ray:users pyproject.toml /app/pyproject.toml
RUN set -eu; \
    case "${VARIANT}" in \
      cpu) index="https://download.pytorch.org/whl/cpu" ;; \
      gpu) index="https://download.pytorch.org/whl/${CUDA}" ;; \
      *) echo "VARIANT must be cpu or gpu, got '${VARIANT}'" >&2; exit 2 ;; \
    esac; \
    torch_pin="$(python -c 'import tomllib; d = tomllib.load(open("pyproject.toml", "rb")); print(next(r for r in d["project"]["dependencies"] if r.startswith("torch==")))')"; \
    pip install --no-cache-dir --index-url "${index}" "${torch_pin}"

# The project, from the repository copied to /app (jobs/ included: /app/jobs/label_scenes.py, /app/jobs/train_fields.py).
COPY --chown=ray:users . /app
RUN set -eu; \
    extras="[service]"; if [ "${VARIANT}" = gpu ]; then extras="[gpu,service]"; fi; \
    pip install --no-cache-dir ".${extras}"; \
    python deploy/check_image.py --variant "${VARIANT}" --ray-version "${RAY_VERSION}"
