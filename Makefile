# skylanes: two commands do all the set-up on a fresh clone (Python >= 3.11 and make).
#   make demo   - create .venv/ if missing, install skylanes with every extra (.[all]: the
#                 service and the Dask sweeps) and compile its numba kernels, run the main
#                 job
#   make test   - same set-up plus the test tools (.[test], which includes .[all]; and
#                 PostgreSQL and Chromium for the service tests, via
#                 scripts/ensure-test-deps), then lint, type check, the docs (mkdocs,
#                 strict), pytest, and the kernels' property tests once more as plain
#                 Python (test-nojit)
# `pip install skylanes` alone is the core (graph, airspace, planners, verify, simulator).
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
PYTEST_ARGS ?=
# one worker per core, each test file on one worker (its module fixtures built once);
# `make test PYTEST_XDIST=` runs them in one process
PYTEST_XDIST ?= -n auto --dist loadfile

.PHONY: demo test lint typecheck pytest test-nojit docs bench clean clean-cache

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

# after installing, `skylanes compile` compiles the numba kernels into their cache, once,
# so that the first run after an install compiles nothing
$(VENV)/.installed: pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet -e ".[all]"
	$(BIN)/skylanes compile
	touch $@

$(VENV)/.installed-test: pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet -e ".[test]"
	$(BIN)/skylanes compile
	touch $(VENV)/.installed $@

demo: $(VENV)/.installed
	$(BIN)/skylanes demo

lint: $(VENV)/.installed-test
	$(BIN)/ruff check src tests benchmarks
	$(BIN)/ruff format --check src tests benchmarks

typecheck: $(VENV)/.installed-test
	$(BIN)/mypy

# The service tests run against SQLite and a real PostgreSQL server that they start
# themselves, and render /docs in headless Chromium; scripts/ensure-test-deps installs
# PostgreSQL and Chromium first if they are missing.
pytest: $(VENV)/.installed-test
	scripts/ensure-test-deps
	SKYLANES_REQUIRE_POSTGRES=1 SKYLANES_REQUIRE_BROWSER=1 $(BIN)/python -m pytest $(PYTEST_XDIST) $(PYTEST_ARGS)

# The kernels' small property tests once more with NUMBA_DISABLE_JIT=1: every kernel runs as
# the plain Python it is written as (what a debugger steps through; see docs/kernels.md),
# with fewer examples each (tests/nojit.py)
test-nojit: $(VENV)/.installed-test
	NUMBA_DISABLE_JIT=1 $(BIN)/python -m pytest $(PYTEST_XDIST) -m nojit -p no:cacheprovider tests

# The docs and the API reference generated from the docstrings (mkdocs.yml); --strict
# turns every warning (a dead link, a reference to a missing object) into a failure.
docs: $(VENV)/.installed-test
	$(BIN)/mkdocs build --strict --quiet

test: lint typecheck docs pytest test-nojit

bench: $(VENV)/.installed-test
	$(BIN)/python benchmarks/bench_graph.py

clean: clean-cache
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache site

# Reclaims the disk space of numba's cache; never needed for correctness, since a cached
# kernel is stamped with every kernel module's source (see src/skylanes/_numba.py)
clean-cache:
	find src -name '*.nbi' -delete -o -name '*.nbc' -delete
