# Two commands on a fresh machine: `make demo` and `make test` (each creates .venv and installs what it needs).
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-stamp

.PHONY: demo test lint bench setup render-check clean

setup: $(STAMP) render-check

# Reinstall only when the project's dependencies change.
$(STAMP): pyproject.toml
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev,onnx]'
	@touch $(STAMP)

# Headless MuJoCo rendering: EGL when an NVIDIA GPU is present, OSMesa otherwise (installed here when missing).
render-check: $(STAMP)
	@bash scripts/ensure_render.sh $(BIN)/python

demo: setup
	$(BIN)/fame-train demo --out demo_out

test: setup
	$(BIN)/python -m pytest

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

bench: setup
	$(BIN)/python benchmarks/train_throughput.py

clean:
	rm -rf demo_out .pytest_cache .ruff_cache
