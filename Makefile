# skylanes: two commands do all the set-up on a fresh clone (Python >= 3.11 and make).
#   make demo   - create .venv/ if missing, install skylanes, run the main job
#   make test   - same set-up plus test extras (and PostgreSQL and Chromium for the service
#                 tests, via scripts/ensure-test-deps), then lint, type check, the docs
#                 (mkdocs, strict) and pytest
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
PYTEST_ARGS ?=

.PHONY: demo test lint typecheck pytest docs bench clean clean-cache

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

$(VENV)/.installed: pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet -e .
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

# The docs and the API reference generated from the docstrings (mkdocs.yml); --strict
# turns every warning (a dead link, a reference to a missing object) into a failure.
docs: $(VENV)/.installed-test
	$(BIN)/mkdocs build --strict --quiet

test: lint typecheck docs pytest

bench: $(VENV)/.installed-test
	$(BIN)/python benchmarks/bench_graph.py

clean: clean-cache
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache site

# numba checks a cached kernel against its own file only (see src/skylanes/_numba.py)
clean-cache:
	find src -name '*.nbi' -delete -o -name '*.nbc' -delete
