# The two commands a new user needs. Each sets itself up from a fresh clone:
#   make demo   create .venv if missing, install, run the main job
#   make test   create .venv if missing, install .[test,service] (and Debian's chromium when
#               missing and this is root), run `make lint`, then the test suite
#   make lint   ruff (lint and format check) and mypy over the tree; `make format` applies ruff's format
# Both install Debian's WordNet 3.0 (the lexicon's database, /usr/share/wordnet) when missing and root.
#
# The install is redone only when pyproject.toml changes (stamp files in .venv).

PYTHON ?= python3.11
VENV   ?= .venv
DATA   ?= ../shared/data
BIN     = $(VENV)/bin
# Ray listens on 127.0.0.1 only (this workplace's network is loopback-only).
export RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER = 0
export HF_HUB_OFFLINE = 1
export TRANSFORMERS_OFFLINE = 1

.PHONY: demo test lint format docs browser wordnet

# The main job on one generated SynthRef scene: label, train, query, evaluate, report
# (about 5 minutes on 2 CPU cores). DEMO_ARGS passes options, e.g. DEMO_ARGS="--seed 3".
DEMO_OUT ?= demo-out
demo: $(VENV)/.installed wordnet
	$(BIN)/trackref3d demo --out $(DEMO_OUT) $(DEMO_ARGS)

test: lint browser wordnet
	$(BIN)/python -m pytest $(PYTEST_ARGS)

lint: $(VENV)/.installed-test
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy

format: $(VENV)/.installed-test
	$(BIN)/ruff check --fix .
	$(BIN)/ruff format .

# Regenerate the reference docs from the code: docs/cli.md (the typer app), docs/api.md and
# docs/openapi.json (the service's OpenAPI spec). tests/test_reference_docs.py fails when they are stale.
docs: $(VENV)/.installed-test
	$(BIN)/python docs/generate_reference.py

# The dashboard test drives Debian's Chromium (headless). Installed here when missing, if this is
# root with apt-get; otherwise that test is skipped (with CI=true it fails instead).
browser:
	@command -v chromium >/dev/null 2>&1 || { \
	  if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then \
	    echo "installing Debian's chromium for the dashboard test ..."; \
	    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null; \
	  else echo "note: chromium is not installed; the dashboard test will be skipped"; fi; }

# The lexicon reads WordNet 3.0 (Debian's wordnet-base); without it label runs need --lexicon none and
# the lexicon tests are skipped (with CI=true they fail instead).
wordnet:
	@test -f /usr/share/wordnet/data.noun || { \
	  if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then \
	    echo "installing Debian's WordNet 3.0 for the lexicon ..."; \
	    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq wordnet-base wordnet-sense-index >/dev/null; \
	  else echo "note: WordNet is not installed (apt-get install wordnet-base); label with --lexicon none"; fi; }

# uv installs the dependencies (pip took minutes of a fresh clone's test run resolving and unpacking
# them). uv does not read pip's configuration, so torch comes first, through pip, which finds this
# machine's CPU wheel where pip's configuration says (a plain `torch` would resolve to a CUDA build of
# several GB); uv then finds it installed. Both compile the bytecode at install: where
# PYTHONDONTWRITEBYTECODE is set (as on these machines) an import never caches it, and every process
# would compile torch's sources again (about 14 s against 6 s for `import torch, transformers`).
TORCH_PIN := $(shell grep -o '"torch==[^"]*"' pyproject.toml | tr -d '"')

$(VENV)/bin/python:
	@command -v $(PYTHON) >/dev/null 2>&1 || { echo "error: $(PYTHON) not found (trackref3d needs Python 3.11; set PYTHON=...)"; exit 2; }
	$(PYTHON) -m venv $(VENV)

$(BIN)/uv: | $(VENV)/bin/python
	$(BIN)/python -m pip install --quiet --progress-bar off "$(TORCH_PIN)" uv==0.13.15

$(VENV)/.installed: pyproject.toml | $(BIN)/uv
	$(BIN)/uv pip install --quiet --compile-bytecode --python $(BIN)/python -e .
	@touch $@

$(VENV)/.installed-test: pyproject.toml | $(BIN)/uv
	$(BIN)/uv pip install --quiet --compile-bytecode --python $(BIN)/python -e ".[test,service]"
	@touch $@ $(VENV)/.installed
