#!/bin/bash
# The core, dynamics, snapshot and identification benches of two revisions back to back on this machine (old first),
# e.g. `bash bench/compare_revisions.sh 6c6a522` (old = a git worktree of REV in /tmp, new = this checkout).
# Logs and JSON in $OUT (default /tmp/bench_out). The same scripts of each revision are run.
set -u
REV=${1:?usage: compare_revisions.sh OLD_REV}
OUT=${OUT:-/tmp/bench_out}; mkdir -p "$OUT"
NEW=$(cd "$(dirname "$0")/.." && pwd)
OLD=/tmp/softjax-$REV
[ -d "$OLD" ] || git -C "$NEW" worktree add -f "$OLD" "$REV" -q
export OPENBLAS_NUM_THREADS=1
PY="$NEW/.venv/bin/python"
run() {  # name tree args...
  local name=$1 tree=$2; shift 2
  echo "=== $name $(date -u +%H:%M:%S) load $(cut -d' ' -f1 /proc/loadavg)"
  ( cd "$tree" && PYTHONPATH="$tree" "$PY" "$@" ) > "$OUT/$name.log" 2>&1
  echo "    rc=$? $(date -u +%H:%M:%S)"
}
run core_old "$OLD" bench/bench_core.py --mesh paper --repeat 5 --skip-skfem --json "$OUT/core_old.json"
run core_new "$NEW" bench/bench_core.py --mesh paper --repeat 5 --skip-skfem --json "$OUT/core_new.json"
run dyn_old "$OLD" bench/bench_dynamics.py --mesh paper --only-rates --steps 200
run dyn_new "$NEW" bench/bench_dynamics.py --mesh paper --only-rates --steps 200
run snap_old "$OLD" bench/bench_snapshots.py --mode fast --schedules 192
run snap_new "$NEW" bench/bench_snapshots.py --mode fast --schedules 192
run id_old "$OLD" bench/bench_identification.py --mesh coarse --json "$OUT/id_old.json"
run id_new "$NEW" bench/bench_identification.py --mesh coarse --json "$OUT/id_new.json"
