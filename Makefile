# Quick start: `make run` (main job, small CPU default) and `make test` (test suite).
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

$(STAMP): pyproject.toml requirements-cpu.txt
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -c requirements-cpu.txt -e ".[dev]"
	touch $(STAMP)

.PHONY: install run test test-all lint
install: $(STAMP)

run: $(STAMP)
	$(BIN)/python -m armhand_jax.demo --out runs/demo

test: $(STAMP)
	$(BIN)/python -m pytest -q -m "not slow and not gpu"

test-all: $(STAMP)
	$(BIN)/python -m pytest -q

lint: $(STAMP)
	$(BIN)/ruff check .
