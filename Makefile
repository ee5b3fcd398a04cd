# Two commands do everything on a fresh machine: `make repro` and `make test`.
# Both go through `make setup`, which creates .venv (and installs the one system library
# open3d needs when it is missing) and builds the 3D viewer's JavaScript from npm (Node.js
# from the system's packages when it is missing); `make test` also installs Debian's
# chromium for the browser tests, which skip with the reason where it cannot.
SHELL := /bin/bash
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
VIEWER_BUNDLE := viewer/dist/viewer.js
PLOTS_TEMPLATE := viewer/dist/dvc_plots.html

.PHONY: setup lint test browser repro check-repro repro-ict ablations bench clean-data

setup: $(STAMP) $(VIEWER_BUNDLE) $(PLOTS_TEMPLATE)

# three.js and esbuild at the versions package-lock.json pins; node_modules/ and dist/ are
# build outputs (.gitignore), the bundle is inlined into every HTML page the pipeline writes.
$(VIEWER_BUNDLE): viewer/package.json viewer/package-lock.json viewer/src/viewer.js tools/install_system_deps.sh
	bash tools/install_system_deps.sh node
	npm ci --prefix viewer --no-audit --no-fund --loglevel=error
	npm run --prefix viewer --silent build

# `dvc plots show`'s page template (.dvc/config) with vega inlined, so the curves show offline.
$(PLOTS_TEMPLATE): viewer/plots/package.json viewer/plots/package-lock.json viewer/plots/build.mjs tools/install_system_deps.sh
	bash tools/install_system_deps.sh node
	npm ci --prefix viewer/plots --no-audit --no-fund --loglevel=error
	npm run --prefix viewer/plots --silent build

browser:
	bash tools/install_system_deps.sh chromium

$(STAMP): requirements/base.txt tools/opencv-shim/pyproject.toml pyproject.toml tools/install_system_deps.sh
	bash tools/install_system_deps.sh libusb
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -r requirements/base.txt ./tools/opencv-shim
	$(BIN)/python -m pip install --quiet --no-deps --no-build-isolation -e .
	$(BIN)/python -m pip check
	$(BIN)/python tools/check_env.py
	touch $(STAMP)

# Lint needs the venv only: no npm download, so it stays quick after a checkout.
lint: $(STAMP)
	$(BIN)/ruff check nphm_core stages tests bench tools

# Two workers: the suite is mostly one core's work (a single process used 102% of two
# cores); tests/conftest.py starts the two end-to-end DVC runs first, on different workers.
TEST_WORKERS ?= 2

test: setup lint browser
	$(BIN)/python -m pytest -q -n $(TEST_WORKERS) --maxschedchunk 1 tests

# Every result goes to the DVC remote `store` too (.dvc/config: ~/.cache/nphm-pipeline/dvc-store;
# point it elsewhere with `dvc remote modify --local store url DIR`), from which `dvc pull`
# restores it in another clone.
repro: setup
	PATH="$(CURDIR)/$(BIN):$$PATH" $(BIN)/dvc repro
	$(BIN)/dvc push --quiet

# The pipeline (all of it on a fresh clone), then every metric against the committed one
# within the tolerances of reproducibility.yaml.
check-repro: repro
	$(BIN)/python -m tools.check_repro

# The kit's file, as params.yaml names it (data.ict_path), for the benchmarks that need it.
ICT_NPZ := $(shell awk '$$1 == "ict_path:" {print $$2}' params.yaml)

# A folder of real scans (one person's neutral scan per file) to fit the shipped model to:
# `make bench REAL_SCANS=/my/scans`; none here by default (their licences are their owners').
REAL_SCANS ?=

# The realistic protocol (experiments/ict-protocol.yaml): ICT-FaceKit heads trained and
# evaluated end to end as a DVC experiment in a checkout of its own under
# .dvc/tmp/protocols/ (`dvc exp show` lists it; `dvc exp apply ict-protocol` brings it into
# the workspace); its params, metrics and report are then copied to reports/ict-protocol/.
# A killed run, started again, skips its finished stages and continues the killed one
# (training from its checkpoint, a per-scan stage after its finished scans); ICT_AT=<commit>
# finishes a protocol on the commit it started on while stage code moves on.
repro-ict: setup
	$(BIN)/python -m tools.experiments experiments/ict-protocol.yaml $(if $(ICT_AT),--at $(ICT_AT))
	$(BIN)/python -m tools.export_experiment ict-protocol --model models/nphm

# The paper's Table 4 ablations (experiments/ablations.yaml) as DVC experiments on the
# current params; `dvc exp show --only-changed` compares them.
ablations: setup
	$(BIN)/python -m tools.experiments experiments/ablations.yaml
	$(BIN)/python -m tools.ablation_report

bench: setup
	$(BIN)/python -m bench.frontend --out bench/results/frontend.json
	$(BIN)/python -m bench.registration --out bench/results/registration.json
	$(BIN)/python -m bench.identity_network --out bench/results/identity_network.json
	$(BIN)/python -m bench.marching --out bench/results/marching.json
	$(BIN)/python -m bench.viewer --out bench/results/viewer.json
	$(BIN)/python -m bench.fitting --out bench/results/fitting.json
	$(BIN)/python -m bench.head_model --out bench/results/head_model.json
	$(BIN)/python -m bench.identity_spread --out bench/results/identity_spread.json
	$(BIN)/python -m bench.own_scans --out bench/results/own_scans.json
	if [ -f $(ICT_NPZ) ]; then $(BIN)/python -m bench.frontend --source ict --out bench/results/frontend_ict.json && \
	$(BIN)/python -m bench.kit_landmarks --out bench/results/kit_landmarks.json && \
	$(BIN)/python -m bench.identity_spread --role held_out --sources ict --spreads 2 --seeds 2 3 4 5 6 7 8 9 \
	  --out bench/results/identity_spread_held_out.json; \
	else echo "ICT-FaceKit not found at $(ICT_NPZ): ICT benchmark skipped"; fi
	$(BIN)/python -m bench.scaleout --out bench/results/scaleout.json
	if [ -n "$(REAL_SCANS)" ]; then $(BIN)/python -m bench.real_scans --scans $(REAL_SCANS) \
	  --out bench/results/real_scans.json; else echo "REAL_SCANS not given: real-scan benchmark skipped"; fi
	$(BIN)/python tools/bench_tables.py

clean-data:
	rm -rf data metrics previews dvclive
