# The two quickstart commands: `make smoke` (the main job) and `make test` (the test suite).
VENV ?= .venv
PY := $(VENV)/bin/python

.PHONY: setup smoke study test test-fast lint bench mutants

setup:
	bash scripts/setup.sh

smoke: setup
	$(PY) -m orchestrate.sweep sweeps/sigma.yaml --smoke

# The paper's ablation at CPU scale (docs/results.md): 9 trials, then every trial evaluated on the held-out
# synthetic split and zero-shot on Middlebury Motorcycle (about 90 minutes on 2 cores; runs/cpu_study/).
study: setup
	$(PY) -m orchestrate.sweep sweeps/cpu_study.yaml
	$(PY) -m orchestrate.evaluate sweeps/cpu_study.yaml --dataset motorcycle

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
