# The two commands of the README: `make demo` and `make test`.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
export DVC_NO_ANALYTICS := 1
export PREFECT_SERVER_ANALYTICS_ENABLED := false
export DO_NOT_TRACK := 1
export PATH := $(abspath $(BIN)):$(PATH)

.PHONY: setup demo test test-fast bench clean-results

setup: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e ".[test]"
	touch $@

# Simulate the demo campaign, run the pipeline, evaluate against truth; print where results are.
demo: setup
	$(BIN)/dvc repro evaluate
	@echo
	@echo "demo results: $(abspath data/results/demo) (metrics.json, displacement.parquet, detections/)"

test: setup
	$(BIN)/pytest -q

# the quick suite, without the end-to-end tests
test-fast: setup
	$(BIN)/pytest -q -m "not slow"

bench: setup
	$(BIN)/python bench/bench_detect.py
	$(BIN)/python bench/bench_demo.py

clean-results:
	rm -rf data/results
