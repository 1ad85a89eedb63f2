# skylanes: two commands do all the set-up on a fresh clone (Python >= 3.11 and make).
#   make demo   - create .venv/ if missing, install skylanes with every extra (.[all]: the
#                 service and the Dask sweeps), run the main job
#   make test   - same set-up plus the test tools (.[test], which includes .[all]; and
#                 PostgreSQL and Chromium for the service tests, via
#                 scripts/ensure-test-deps), then lint, type check and pytest
# `pip install skylanes` alone is the core (graph, airspace, planners, verify, simulator).
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
PYTEST_ARGS ?=

.PHONY: demo test lint typecheck pytest bench clean clean-cache

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

$(VENV)/.installed: pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet -e ".[all]"
	touch $@

$(VENV)/.installed-test: pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet -e ".[test]"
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
	SKYLANES_REQUIRE_POSTGRES=1 SKYLANES_REQUIRE_BROWSER=1 $(BIN)/python -m pytest $(PYTEST_ARGS)

test: lint typecheck pytest

bench: $(VENV)/.installed-test
	$(BIN)/python benchmarks/bench_graph.py

clean: clean-cache
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache

# numba checks a cached kernel against its own file only (see src/skylanes/_numba.py)
clean-cache:
	find src -name '*.nbi' -delete -o -name '*.nbc' -delete
