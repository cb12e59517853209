# Two commands do all the set-up on a fresh machine: `make reproduce` and `make test`.
# Each creates .venv and installs the project into it when missing (a stamp file makes the
# second run quick).
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-stamp
BENCH_STAMP := $(VENV)/.bench-stamp

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[dev]'
	touch $(STAMP)

$(BENCH_STAMP): $(STAMP)
	$(PY) -m pip install -q -e '.[dev,bench]'
	touch $(BENCH_STAMP)

.PHONY: install test test-slow reproduce reproduce-paper bench lint
install: $(STAMP)

# Two worker processes, so the suite uses both cores of the CI machine; loadgroup keeps the
# tests that share a module's fitted model on one worker and hands every other test to
# whichever worker is free (tests/conftest.py); TEST_WORKERS=0 runs it in this process.
TEST_WORKERS ?= 2
test: $(STAMP)
	$(PY) -m ruff check .
	$(PY) -m pytest -n $(TEST_WORKERS) --dist loadgroup

# Long statistical checks (full Geweke / SBC runs, coverage studies at full size).
test-slow: $(STAMP)
	$(PY) -m pytest -n $(TEST_WORKERS) --dist loadgroup -m slow

reproduce: $(STAMP)
	$(PY) -m experiments.reproduce
	$(PY) -m experiments.readme_results

reproduce-paper: $(STAMP)
	$(PY) -m experiments.reproduce --paper-scale

# Every benchmark (as modules, so that they import this checkout and each other), each writing
# benchmarks/results/<name>.json, then the README's benchmark table rewritten from those files.
bench: $(BENCH_STAMP)
	for b in benchmarks/bench_*.py; do $(PY) -m benchmarks.$$(basename $$b .py) || exit 1; done
	$(PY) -m benchmarks.readme_table

lint: $(STAMP)
	$(PY) -m ruff check .
