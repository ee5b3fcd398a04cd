# Two commands do everything on a fresh machine: `make repro` and `make test`.
# Both go through `make setup`, which creates .venv (and installs the one system library
# open3d needs when it is missing) and nothing else.
SHELL := /bin/bash
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: setup test repro bench clean-data

setup: $(STAMP)

$(STAMP): requirements/base.txt tools/opencv-shim/pyproject.toml pyproject.toml tools/install_system_deps.sh
	bash tools/install_system_deps.sh
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -r requirements/base.txt ./tools/opencv-shim
	$(BIN)/python -m pip install --quiet --no-deps --no-build-isolation -e .
	$(BIN)/python -m pip check
	$(BIN)/python tools/check_env.py
	touch $(STAMP)

test: setup
	$(BIN)/python -m pytest -q tests

repro: setup
	PATH="$(CURDIR)/$(BIN):$$PATH" $(BIN)/dvc repro

ICT_NPZ := ../shared/data/ict-facekit/ict_facekit_light.npz

bench: setup
	$(BIN)/python -m bench.frontend --out bench/results/frontend.json
	$(BIN)/python -m bench.registration --out bench/results/registration.json
	$(BIN)/python -m bench.identity_network --out bench/results/identity_network.json
	$(BIN)/python -m bench.marching --out bench/results/marching.json
	if [ -f $(ICT_NPZ) ]; then $(BIN)/python -m bench.frontend --source ict --out bench/results/frontend_ict.json; \
	else echo "ICT-FaceKit not found at $(ICT_NPZ): ICT benchmark skipped"; fi

clean-data:
	rm -rf data metrics previews dvclive
