# Two commands on a fresh machine:  make demo   (installs, runs the quick benchmark)
#                                   make test   (installs, runs the test suite)
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin

.PHONY: install demo test bench-asv clean

$(BIN)/python:
	$(PY) -m venv $(VENV)

install: $(BIN)/python
	@# The CPU build of torch first: an unpinned torch would pull a multi-GB CUDA build.
	$(BIN)/python -c "import torch" 2>/dev/null || $(BIN)/pip install "torch==2.13.0"
	$(BIN)/pip install -e ".[test,ray]"

demo: install
	$(BIN)/python -m bench run --profile quick --report

test: install
	$(BIN)/python -m pytest -q

clean:
	rm -rf results reports .pytest_cache
