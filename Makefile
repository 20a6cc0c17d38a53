# Two commands on a fresh machine:  make demo   (installs, runs the quick benchmark and writes its report)
#                                   make test   (installs, runs the test suite)
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: install demo test test-slow clean

$(BIN)/python:
	$(PY) -m venv $(VENV)

# Installed once per change of pyproject.toml: a repeated `make demo` starts at once.
$(STAMP): pyproject.toml | $(BIN)/python
	@# The CPU build of torch first: an unpinned torch would pull a multi-GB CUDA build.
	$(BIN)/python -c "import torch" 2>/dev/null || $(BIN)/pip install -q "torch==2.13.0"
	$(BIN)/pip install -q -e .
	touch $(STAMP)

# The test tools on top (pytest, asv, hypothesis); Ray, the optional cluster executor, is installed by CI.
$(STAMP)-test: $(STAMP)
	$(BIN)/pip install -q -e ".[test]"
	touch $(STAMP)-test

install: $(STAMP)

# Every method on the quick Poiseuille dataset (64³ grid, binning 4) and its report: benchmarks/newcomer.sh
# times it on a fresh clone (README, "Quick start").
demo: install
	$(BIN)/python -m bench run --profile quick --datasets poiseuille --report

# The suite without the `slow` end-to-end cases; `make test-slow` runs those (CI runs both).
test: $(STAMP)-test
	$(BIN)/python -m pytest -q -m "not slow"

test-slow: $(STAMP)-test
	$(BIN)/python -m pytest -q -m slow

clean:
	rm -rf results reports .pytest_cache
