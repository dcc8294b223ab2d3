# Two entry points: `make demo` (the whole job on the built-in sample) and `make test` (the test suite).
# Both create .venv if missing and install the project with what it needs.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-stamp
EXTRAS ?= test

.PHONY: demo test lint bench clean setup web-deps viewer-bundle

setup: $(STAMP)

$(STAMP): pyproject.toml
	@$(PYTHON) -c 'import sys; sys.exit(0 if sys.version_info >= (3, 11) else "totalcapture needs Python >= 3.11, found " + sys.version.split()[0])'
	@bash .ci/system-deps.sh
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[$(EXTRAS)]'
	@touch $(STAMP)

# chromium (apt-get) and the npm packages gltf-validator + three in .cache/node/, for the export/viewer tests
web-deps:
	@bash .ci/web-deps.sh

# rebuild the vendored report viewer (three.js + viewer_src.js) with esbuild from npm
viewer-bundle:
	@bash .ci/web-deps.sh --build-viewer

demo: $(STAMP)
	$(VENV)/bin/totalcapture demo --work demo_work

test: $(STAMP)
	@$(PY) -m pytest -q -ra; rc=$$?; \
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

clean:
	rm -rf demo_work .pytest_cache .cache/node
