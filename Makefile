# Two commands on a fresh machine:  make demo   (installs, runs the quick benchmark and writes its report)
#                                   make test   (installs, runs the test suite)
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: install demo test clean

$(BIN)/python:
	$(PY) -m venv $(VENV)

# Installed once per change of pyproject.toml: a repeated `make demo` starts at once.
$(STAMP): pyproject.toml | $(BIN)/python
	@# The CPU build of torch first: an unpinned torch would pull a multi-GB CUDA build.
	$(BIN)/python -c "import torch" 2>/dev/null || $(BIN)/pip install "torch==2.13.0"
	$(BIN)/pip install -e ".[test,ray]"
	touch $(STAMP)

install: $(STAMP)

# Every method on both quick datasets (64³ grids, binning 4): about 3 minutes on 2 cores, datasets included.
demo: install
	$(BIN)/python -m bench run --profile quick --datasets poiseuille,turbulent --report

test: install
	$(BIN)/python -m pytest -q

clean:
	rm -rf results reports .pytest_cache
