#!/usr/bin/env bash
# bench model and bench losses on two commits in one sitting, interleaved old, new, new, old, so that a drift of
# the machine shows up as a difference between the two runs of the same code (docs/performance.md records such
# sittings). Usage, from the repository root:
#   scripts/bench_ab.sh OLD_REV NEW_REV [OUT_DIR]
# Each commit is a `git archive` copy under OUT_DIR (default ./bench-ab) run with this checkout's Python
# ($PYTHON, default .venv/bin/python). $MODEL_ARGS and $LOSSES_ARGS override the cases (defaults below: the
# four 256x512 model cases and the batch-1, one-thread losses, about ten minutes in all on a 2-core CPU).
set -uo pipefail
OLD="${1:?usage: scripts/bench_ab.sh OLD_REV NEW_REV [OUT_DIR]}"
NEW="${2:?usage: scripts/bench_ab.sh OLD_REV NEW_REV [OUT_DIR]}"
OUT="$(realpath -m "${3:-./bench-ab}")"
PY="${PYTHON:-.venv/bin/python}"; PY="$(cd "$(dirname "$PY")" && pwd)/$(basename "$PY")"  # absolute, links kept (a venv)
MODEL_ARGS="${MODEL_ARGS:---cases baseline:fp32:infer,adaptive:fp32:infer,baseline:bf16:train1,adaptive:bf16:train1 --sizes 256x512 256x512 --repeat 3 --warmup 1 --no-flops}"
LOSSES_ARGS="${LOSSES_ARGS:---batches 1 --threads 1 --repeat 3}"
mkdir -p "$OUT/old" "$OUT/new"
git archive "$OLD" | tar -x -C "$OUT/old" || exit 1
git archive "$NEW" | tar -x -C "$OUT/new" || exit 1
echo "old $(git rev-parse --short "$OLD"), new $(git rev-parse --short "$NEW"), $(lscpu | sed -n 's/^Model name: *//p')"
run() {  # tag tree bench args
  echo "=== $1 $(date -u +%T) load $(cut -d' ' -f1-3 /proc/loadavg)"
  # shellcheck disable=SC2086
  (cd "$OUT/$2" && PYTHONPATH="$OUT/$2" "$PY" -m acfnet.bench "$3" $4 --json "$OUT/$1.json" > "$OUT/$1.txt" 2>&1)
  echo "    rc=$?, $OUT/$1.txt"
}
for bench in model losses; do
  args=$MODEL_ARGS; [ "$bench" = losses ] && args=$LOSSES_ARGS
  run "${bench}_old1" old "$bench" "$args"
  run "${bench}_new1" new "$bench" "$args"
  run "${bench}_new2" new "$bench" "$args"
  run "${bench}_old2" old "$bench" "$args"
done
echo "=== end $(date -u +%T)"
