# The two quickstart commands: `make smoke` (the main job) and `make test` (the test suite).
VENV ?= .venv
PY := $(VENV)/bin/python

.PHONY: setup smoke test test-fast lint bench mutants

setup:
	bash scripts/setup.sh

smoke: setup
	$(PY) -m orchestrate.sweep sweeps/sigma.yaml --smoke

test: setup
	$(PY) -m pytest -q -p no:cacheprovider

test-fast: setup
	$(PY) -m pytest -q -m "not slow"

lint: setup
	$(VENV)/bin/ruff check .

bench: setup
	$(PY) -m acfnet.bench losses
	$(PY) -m acfnet.bench model

# Mutation testing of the numerical core, heads, evaluation, I/O, checkpoints and sweep bookkeeping
# (about 15 minutes on 2 cores; docs/testing.md, "Mutation testing").
mutants: setup
	$(PY) scripts/mutants.py
