#!/usr/bin/env bash
# Incremental rebuild + test time after a one-line change in src/search/ (issue: crates where a
# reader draws a line). Prints one JSON object: seconds to rebuild every test target of the
# workspace, seconds to then run the root crate's unit tests, and how many executables the change
# relinked; min/median/max over REPS runs. Leaves the tree as it found it.
set -euo pipefail
cd "$(dirname "$0")/.."
REPS=${REPS:-3}
FILE=src/search/mod.rs
cp "$FILE" /tmp/bench_rebuild.orig
trap 'cp /tmp/bench_rebuild.orig "$FILE"' EXIT
LOG=/tmp/bench_rebuild.log
build_tests() { cargo test --workspace --no-run -q >"$LOG" 2>&1 || { echo "bench_rebuild: the build failed (see $LOG):" >&2; tail -5 "$LOG" >&2; exit 1; }; }
build_tests
build=() test=() linked=()
for i in $(seq 1 "$REPS"); do
  cp /tmp/bench_rebuild.orig "$FILE"
  echo "const REBUILD_PROBE: u32 = $i; const _: u32 = REBUILD_PROBE;" >>"$FILE"
  touch /tmp/bench_rebuild.mark
  t0=$(date +%s.%N)
  build_tests
  t1=$(date +%s.%N)
  cargo test -p dycot --lib -q >/dev/null 2>&1
  t2=$(date +%s.%N)
  build+=("$(echo "$t1 - $t0" | bc)")
  test+=("$(echo "$t2 - $t1" | bc)")
  linked+=("$(find "${CARGO_TARGET_DIR:-target}/debug/deps" -maxdepth 1 -type f -perm -u+x -newer /tmp/bench_rebuild.mark | wc -l)")
done
stats() { printf '%s\n' "$@" | sort -g | awk '{a[NR]=$1} END {printf "{\"min\": %.1f, \"median\": %.1f, \"max\": %.1f}", a[1], a[int((NR+1)/2)], a[NR]}'; }
printf '{"change": "one line in %s", "reps": %s, "rebuild_all_tests_s": %s, "root_unit_tests_s": %s, "relinked_executables": %s, "cores": %s}\n' \
  "$FILE" "$REPS" "$(stats "${build[@]}")" "$(stats "${test[@]}")" "${linked[0]}" "$(nproc)"
