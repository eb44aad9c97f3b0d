#!/usr/bin/env bash
# The GPU checks that the CPU development machine cannot do, as one short run (issues "model" and
# "cheap ACF heads"; figures go to docs/performance.md with the card's name).
#
# Runs from the repository root with the machine's own Python (torch with CUDA, numpy, opencv, pyyaml,
# pytest, hypothesis: the core package and these checks import neither Ray nor MLflow). Writes everything
# under $OUT (default ./device-check):
#   nvidia-smi.txt, pytest-cuda.txt      the CUDA-only tests (FastDeconvUpsample on CUDA; a bf16 training step vs fp32)
#   bench-model.{txt,json}               python -m acfnet.bench model --device cuda (all 18 cases + cost volume)
#   bench-losses.{txt,json}              python -m acfnet.bench losses --devices cuda
# Takes a few minutes on an H100; every step has its own timeout so that one hang cannot eat the lease.
set -uo pipefail
OUT="${OUT:-./device-check}"
PY="${PYTHON:-python3}"
mkdir -p "$OUT"
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}" PYTHONUNBUFFERED=1
status=0
nvidia-smi > "$OUT/nvidia-smi.txt" 2>&1 || status=1
timeout 180 "$PY" -m pytest -q -p no:cacheprovider tests/models/test_upsample.py tests/models/test_stereo.py -k cuda 2>&1 \
    | tee "$OUT/pytest-cuda.txt" || status=1
timeout 420 "$PY" -m acfnet.bench model --device cuda --repeat 5 --warmup 2 --json "$OUT/bench-model.json" 2>&1 \
    | tee "$OUT/bench-model.txt" || status=1
timeout 180 "$PY" -m acfnet.bench losses --devices cuda --json "$OUT/bench-losses.json" 2>&1 \
    | tee "$OUT/bench-losses.txt" || status=1
exit "$status"
