# The two commands of the README: `make demo` and `make test`.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
export DVC_NO_ANALYTICS := 1
export PREFECT_SERVER_ANALYTICS_ENABLED := false
export DO_NOT_TRACK := 1
export PATH := $(abspath $(BIN)):$(PATH)

.PHONY: setup demo test test-fast bench clean-results lock

setup: $(VENV)/.installed

# requirements.lock pins every package's version: a rerun on another machine installs what this
# one did (a fresh install once resolved a newer numpy whose OpenBLAS moved modal.json's last bits)
$(VENV)/.installed: pyproject.toml requirements.lock
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -c requirements.lock -e ".[test]"
	touch $@

# After changing pyproject.toml's dependencies: a fresh venv without the old pins, then pin what came.
lock:
	rm -rf $(VENV)
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e ".[test]"
	@{ sed -n '1,3p' requirements.lock; $(BIN)/pip freeze --exclude-editable; } > requirements.lock.tmp
	mv requirements.lock.tmp requirements.lock
	touch $(VENV)/.installed

# Simulate the demo campaign, run the pipeline, evaluate against truth; print where results are.
demo: setup
	$(BIN)/python -m flows.one_server $(BIN)/dvc repro evaluate
	@echo
	@echo "demo results: $(abspath data/results/demo) (metrics.json, displacement.parquet, detections/)"

# one worker per core, each test file on one worker (its module and session fixtures, the simulated
# campaigns, are made once per worker that needs them): 6.8 min instead of 10.7 on 2 cores
test: setup
	$(BIN)/pytest -q -n auto --dist loadfile

# the quick suite, without the end-to-end tests
test-fast: setup
	$(BIN)/pytest -q -m "not slow"

bench: setup
	$(BIN)/python bench/bench_detect.py
	$(BIN)/python bench/bench_demo.py

clean-results:
	rm -rf data/results
