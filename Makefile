# Two commands on a fresh machine:  make demo   (installs, runs the quick benchmark and writes its report)
#                                   make test   (installs, runs the test suite)
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: install demo demo-all test test-slow clean

$(BIN)/python:
	$(PY) -m venv $(VENV)

# uv installs the dependencies about 5x faster than pip (docs/decisions.md, "A newcomer's first hour").
UV := $(BIN)/uv pip install -q --python $(BIN)/python

# Installed once per change of pyproject.toml: a repeated `make demo` starts at once.
$(STAMP): pyproject.toml | $(BIN)/python
	@# The CPU build of torch first, pinned and by pip, which finds it where pip.conf points: uv, or an
	@# unpinned torch, would pull a CUDA build of several GB. uv then keeps the torch it finds.
	$(BIN)/python -c "import torch" 2>/dev/null || $(BIN)/pip install -q "torch==2.13.0"
	$(BIN)/pip install -q uv
	$(UV) -e .
	touch $(STAMP)

# The test tools on top (pytest, pytest-xdist, asv, hypothesis); Ray, the optional cluster executor, is
# installed by CI.
$(STAMP)-test: $(STAMP)
	$(UV) -e ".[test]"
	touch $(STAMP)-test

install: $(STAMP)

# One method of each family on the quick Poiseuille dataset (64³ grid, binning 4) and its report: 2 min 36 s from a
# fresh clone on an idle machine, install included (benchmarks/newcomer.sh times it; README, "Quick start");
# `make demo-all` runs every method (TV, SIRT, Fourier and the joint methods too; not timed).
DEMO_METHODS := zsmear,backprojection,sart,mart,rld,cgls,osem,hash

demo: install
	$(BIN)/python -m bench run --profile quick --datasets poiseuille --methods $(DEMO_METHODS) --report

demo-all: install
	$(BIN)/python -m bench run --profile quick --datasets poiseuille --report

# The suite without the `slow` end-to-end cases; `make test-slow` runs those (CI runs both). One pytest-xdist
# worker per core, a test file per worker at a time (module fixtures are built once); tests/conftest.py splits the
# thread pools between the workers.
PYTEST := $(BIN)/python -m pytest -q -n auto --dist loadfile

test: $(STAMP)-test
	$(PYTEST) -m "not slow"

test-slow: $(STAMP)-test
	$(PYTEST) -m slow

clean:
	rm -rf results reports .pytest_cache
