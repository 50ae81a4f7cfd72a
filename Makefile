# Fresh machine: `make run` (set up + main job) and `make test` (set up + full test suite).
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-stamp

.PHONY: install run test lint bench examples clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

install: $(STAMP)

run: $(STAMP)
	$(BIN)/ehstune tune studies/quickstart.toml
	$(BIN)/ehstune report results/quickstart

lint: $(STAMP)
	$(BIN)/ruff check ehstune tests
	$(BIN)/ruff format --check ehstune tests
	$(BIN)/mypy

test: lint
	$(BIN)/pytest -q

bench: $(STAMP)
	$(BIN)/ehstune bench

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache
