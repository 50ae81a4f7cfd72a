# Fresh machine: `make run` (set up + main job) and `make test` (set up + full test suite).
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-stamp

.PHONY: install run test lint bench examples clean check-build-log

# The build's warnings are errors: a Python warning printed by the build backend (setuptools'
# deprecations arrive as `file:line: BuildBackendWarning: ...`) fails the install the day it
# appears, not the day the feature is removed. setuptools' notice on every editable install
# and pip's own WARNING/notice lines are not Python warnings and pass.
BUILD_WARNING  := ^[[:space:]]*[^[:space:]]+:[0-9]+: [A-Za-z]*Warning:
BUILD_HARMLESS := Warning: Editable installation\.$$
INSTALL_LOG    := $(VENV)/install.log

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev,dashboard]' >$(INSTALL_LOG) 2>&1 \
	  || { cat $(INSTALL_LOG); exit 1; }
	@cat $(INSTALL_LOG)
	@$(MAKE) --no-print-directory check-build-log LOG=$(INSTALL_LOG)
	touch $(STAMP)

# Fails if the build output LOG holds a Python warning other than the harmless notices.
check-build-log:
	@if grep -E '$(BUILD_WARNING)' '$(LOG)' | grep -vE '$(BUILD_HARMLESS)'; then \
	  echo "make install: the build printed the warnings above; fix them (warnings are errors)" >&2; \
	  exit 1; \
	fi

install: $(STAMP)

# The main job writes into build/results (ignored by git), so the committed examples in
# results/ stay as committed; `make examples` regenerates those.
RUN_ROOT := build/results

run: $(STAMP)
	$(BIN)/ehstune tune studies/quickstart.toml --results $(RUN_ROOT)
	$(BIN)/ehstune limit studies/quickstart.toml --results $(RUN_ROOT)
	$(BIN)/ehstune sensitivity $(RUN_ROOT)/quickstart
	$(BIN)/ehstune worst $(RUN_ROOT)/quickstart
	$(BIN)/ehstune report $(RUN_ROOT)/quickstart

# Regenerate the committed example results and reports (results/quickstart, results/paper,
# results/paper_governor, and results/rig_example-identified from the rig example's logs):
# tune, limit, sensitivity, the worst case of each recommended point, report; then
# docs/findings.md from those results (tests/test_findings.py checks it against them).
examples: $(STAMP)
	for s in quickstart paper paper_governor; do \
	  rm -f results/$$s/study.db results/$$s/study.db-* results/$$s/study.db.lock; \
	  $(BIN)/ehstune tune studies/$$s.toml --quiet && \
	  $(BIN)/ehstune limit studies/$$s.toml && \
	  $(BIN)/ehstune sensitivity results/$$s && \
	  $(BIN)/ehstune worst results/$$s && \
	  $(BIN)/ehstune report results/$$s || exit 1; \
	done
	$(BIN)/python -m ehstune.report.findings results/quickstart results/paper results/paper_governor \
	  > docs/findings.md.tmp
	mv docs/findings.md.tmp docs/findings.md
	# identification from the (simulated) rig logs, then tuning and a report on the identified study
	rm -f results/rig_example-identified/study.db results/rig_example-identified/study.db-* \
	  results/rig_example-identified/study.db.lock
	$(BIN)/ehstune identify studies/rig_example/rig.toml studies/rig_example/logs/run1.parquet \
	  studies/rig_example/logs/run2.parquet --validate studies/rig_example/logs/run3.parquet \
	  --out results/rig_example-identification
	$(BIN)/ehstune tune results/rig_example-identification/identified.toml --quiet
	$(BIN)/ehstune report results/rig_example-identified

lint: $(STAMP)
	$(BIN)/ruff check ehstune tests
	$(BIN)/ruff format --check ehstune tests
	$(BIN)/mypy

# The whole suite on every core (pytest-xdist); an idle worker takes queued tests from a busy
# one. Parallel-safe tests: tests/README.md.
TEST_CMD := $(BIN)/pytest -q -n auto --dist worksteal --durations=30

test: lint
	$(TEST_CMD)

bench: $(STAMP)
	$(BIN)/ehstune bench

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache
