# One command each: `make sim` (set up, then run on the simulated plant) and `make test`.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: sim test lint bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[test,dev]'
	touch $(STAMP)

sim: $(STAMP)
	$(BIN)/rtctl sim --amplitude-um 20 --freq-rad-s 2500 --seconds 0.1

test: $(STAMP)
	$(BIN)/python -m pytest -q

lint: $(STAMP)
	$(BIN)/ruff check rtctl drivers tests bench
	$(BIN)/ruff format --check rtctl drivers tests bench
	$(BIN)/mypy

bench: $(STAMP)
	$(BIN)/python bench/tracking.py
	$(BIN)/python bench/kernels.py

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .mypy_cache .ruff_cache
