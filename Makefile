# One command each: `make serve` (set up, then run the daemon on the simulated plant) and
# `make test` (set up, then run the tests). `make sim`: the offline simulation.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: serve sim test lint bench clean

# System packages the rig backend and its emulator need: comedilib (libcomedi.so.0, the
# library the binding loads) and its headers plus gcc (the comedilib emulator is compiled
# against the real comedilib.h at test time). Installed with apt when missing.
SYSDEPS := /usr/include/comedilib.h
$(SYSDEPS):
	@command -v apt-get >/dev/null || { echo "install comedilib (libcomedi0, libcomedi-dev) and gcc"; exit 1; }
	@SUDO=$$( [ "$$(id -u)" = 0 ] || echo sudo ); \
	  $$SUDO apt-get update -qq && $$SUDO apt-get install -y -qq libcomedi0 libcomedi-dev gcc >/dev/null

$(STAMP): pyproject.toml | $(SYSDEPS)
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[test,dev,plot,hdf5]'
	touch $(STAMP)

serve: $(STAMP)
	$(BIN)/rtctl serve --config examples/sim-service.toml

sim: $(STAMP)
	$(BIN)/rtctl sim --amplitude-um 20 --freq-rad-s 2500 --seconds 0.1

test: $(STAMP)
	$(BIN)/python -m pytest -q

lint: $(STAMP)
	$(BIN)/ruff check rtctl drivers tests bench
	$(BIN)/ruff format --check rtctl drivers tests bench
	$(BIN)/mypy
	$(BIN)/lint-imports

bench: $(STAMP)
	$(BIN)/python bench/tracking.py
	$(BIN)/python bench/kernels.py

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .mypy_cache .ruff_cache
