# Two entry points: `make demo` (the whole job on the built-in sample) and `make test` (the test suite).
# Both create .venv if missing and install the project with what it needs; `.ci/run` runs exactly these (plus lint).
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
# test: pytest, ruff, hypothesis and the export libraries (pygltflib, ezc3d); detect: the built-in detector's runtime.
# Add `anny` (torch 2.13.0 CPU + anny) for the asset-rebuild tests:  make test EXTRAS=test,detect,anny
EXTRAS ?= test,detect
# mediapipe goes in without its declared deps: they would bring opencv-contrib-python over the headless cv2.
MEDIAPIPE := mediapipe==0.10.14
comma := ,
STAMP := $(VENV)/.installed-$(subst $(comma),-,$(EXTRAS))

.PHONY: demo test lint bench clean setup web-deps viewer-bundle

setup: $(STAMP)

$(STAMP): pyproject.toml Makefile
	@$(PYTHON) -c 'import sys; sys.exit(0 if sys.version_info >= (3, 11) else "totalcapture needs Python >= 3.11, found " + sys.version.split()[0])'
	@bash .ci/system-deps.sh
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[$(EXTRAS)]'
	$(if $(findstring detect,$(EXTRAS)),$(PY) -m pip install --quiet --no-deps $(MEDIAPIPE))
	@rm -f $(VENV)/.installed-*
	@touch $(STAMP)

# chromium (apt-get) and the npm packages gltf-validator + three in .cache/node/, for the export/viewer tests.
# `make test` runs it too; where it cannot install (no root, no network) those tests skip and say why.
web-deps:
	@bash .ci/web-deps.sh

# rebuild the vendored report viewer (three.js + viewer_src.js) with esbuild from npm
viewer-bundle:
	@bash .ci/web-deps.sh --build-viewer

demo: $(STAMP)
	$(VENV)/bin/totalcapture demo --work demo_work

# TOTALCAPTURE_MAKE_TEST tells tests/test_setup_contract.py that this set-up ran: what it installs must be importable.
test: $(STAMP)
	@bash .ci/web-deps.sh || echo "warning: chromium / node packages not installed; the viewer and glTF validator tests skip"
	@TOTALCAPTURE_MAKE_TEST='$(EXTRAS)' $(PY) -m pytest -q -ra; rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "pytest collected no tests: that is a failure"; exit 1; fi; exit $$rc

lint: $(STAMP)
	$(VENV)/bin/ruff check schemas tasks pipeline tests benchmarks __init__.py
	$(VENV)/bin/ruff format --check schemas tasks pipeline tests benchmarks __init__.py

bench: $(STAMP)
	$(PY) benchmarks/bench_triangulation.py
	$(PY) benchmarks/bench_models.py
	$(PY) benchmarks/bench_simulate.py
	$(PY) benchmarks/bench_fitting.py
	$(PY) benchmarks/readme_table.py --write
	$(PY) benchmarks/suite_table.py --write

clean:
	rm -rf demo_work .pytest_cache .cache/node
