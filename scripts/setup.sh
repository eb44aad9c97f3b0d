#!/usr/bin/env bash
# Create (or reuse) .venv and install acfnet with its dev extra.
# On a machine without an NVIDIA GPU the CPU build of torch is pinned (constraints/cpu.txt), so set-up never
# downloads a multi-GB CUDA build. Override with ACFNET_TORCH_CONSTRAINT=/path/to/constraints.txt.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${ACFNET_VENV:-.venv}
PY=${PYTHON:-python3}
if [ ! -x "$VENV/bin/python" ]; then
  "$PY" -m venv "$VENV"
fi
constraint=${ACFNET_TORCH_CONSTRAINT:-}
if [ -z "$constraint" ] && ! command -v nvidia-smi >/dev/null 2>&1; then
  constraint=constraints/cpu.txt
fi
stamp="$VENV/.acfnet-installed"
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ] || [ "${ACFNET_REINSTALL:-0}" = 1 ]; then
  args=(-q -e ".[dev]")
  [ -n "$constraint" ] && args+=(-c "$constraint")
  "$VENV/bin/python" -m pip install -q --upgrade pip >/dev/null
  "$VENV/bin/python" -m pip install "${args[@]}"
  touch "$stamp"
fi
