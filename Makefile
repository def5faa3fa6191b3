# Set-up, demo and tests. `make demo` and `make test` work on a fresh clone (set-up included) and are idempotent.
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.scflow-installed
SYSPKGS := libegl1 libgl1-mesa-dri libegl-mesa0

.PHONY: setup sysdeps demo test bench clean

setup: $(STAMP)

# System libraries for headless EGL rendering (Mesa). Skipped when already present.
sysdeps:
	@if command -v dpkg >/dev/null 2>&1 && ! dpkg -s $(SYSPKGS) >/dev/null 2>&1; then \
	  SUDO=$$( [ "$$(id -u)" = 0 ] || echo sudo ); \
	  $$SUDO apt-get update -qq && $$SUDO apt-get install -y -qq $(SYSPKGS); \
	fi

# CPU torch wheel first (a plain `torch` requirement would pull a multi-GB CUDA build here);
# GPU users: install your CUDA torch into the venv first, the `torch>=2.3` range keeps it.
$(STAMP): pyproject.toml | sysdeps
	@test -x $(PY) || python3 -m venv $(VENV)
	@$(PY) -c "import torch" 2>/dev/null || $(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e '.[dev]'
	@touch $(STAMP)

demo: setup
	$(VENV)/bin/scflow demo

# Lint and format check first (ruff, pinned in the dev extras so formatting is the same everywhere), then the tests.
test: setup
	$(PY) -m ruff check src tests benchmarks
	$(PY) -m ruff format --check src tests benchmarks
	$(PY) -m pytest -n 2 tests

bench: setup
	$(PY) benchmarks/render_speed.py

clean:
	rm -rf $(VENV) build src/*.egg-info
