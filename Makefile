# Quick start: `make run` (main job: small chapter 4 tuning + MuJoCo validation on a CPU) and `make test` (test suite).
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

$(STAMP): pyproject.toml requirements-cpu.txt
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -c requirements-cpu.txt -e ".[dev]"
	touch $(STAMP)

.PHONY: install run demo test test-all lint
install: $(STAMP)

run: $(STAMP)
	$(BIN)/python -m armhand_jax.quickstart --out runs/quickstart

demo: $(STAMP)
	$(BIN)/python -m armhand_jax.demo --out runs/demo

# -n auto --dist loadfile: one worker per core, each test module (and its compiled fixtures)
# kept on one worker; the suite is dominated by single-threaded XLA compilation.
test: $(STAMP)
	$(BIN)/python -m pytest -q -n auto --dist loadfile -m "not slow and not gpu"

test-all: $(STAMP)
	$(BIN)/python -m pytest -q

lint: $(STAMP)
	$(BIN)/ruff check .
