#!/usr/bin/env bash
# Regenerates the benchmark figures the README quotes. Each bench (`examples/bench_NAME.rs`)
# runs ROUNDS times; every run's JSON goes to OUT/NAME.rK.json, and OUT/NAME.md says what the
# machine was and what else it was doing before each run (load average, the busiest other
# processes), then tables each numeric figure's min / median / max over the rounds.
#
#   bash scripts/bench.sh                       # every bench, 3 rounds, into docs/bench
#   BENCHES="sandbox fuzz" ROUNDS=5 bash scripts/bench.sh
#
# BENCHES: any of sandbox fuzz serve ppo envs ray bridge (default: all; ray starts a one-node
# Ray head on loopback from the project's venv; bridge steps gymnasium's CartPole-v1 through the
# env worker, with the package built into that venv). Each bench's own knobs pass
# through (e.g. SM_STEPS / SM_SEEDS for ppo). Benches run one after another, never beside
# each other or beside a build; the release profile is the one `scripts/main.sh` builds.
set -euo pipefail
cd "$(dirname "$0")/.."
BENCHES=${BENCHES:-"sandbox fuzz serve ppo envs ray bridge"}
ROUNDS=${ROUNDS:-3}
OUT=${OUT:-docs/bench}
case "$ROUNDS" in '' | *[!0-9]* | 0) echo "ROUNDS must be a positive whole number, not '$ROUNDS'" >&2; exit 2 ;; esac
for b in $BENCHES; do
    [ -f "examples/bench_$b.rs" ] || { echo "no bench '$b' (examples/bench_$b.rs); choose from: sandbox fuzz serve ppo envs ray bridge" >&2; exit 2; }
done

# The wasm toolchain and asc the sandbox benches compile with; Ray's venv for bench_ray.
case " $BENCHES " in *" ray "* | *" bridge "*) bash scripts/bootstrap.sh --tests ;; *) bash scripts/bootstrap.sh ;; esac
case " $BENCHES " in *" bridge "*) bash scripts/python.sh develop ;; esac
examples=()
for b in $BENCHES; do examples+=(--example "bench_$b"); done
cargo build --release --locked --bin dycot "${examples[@]}"
target=$(cargo metadata --format-version 1 --no-deps | python3 -c 'import json,sys; print(json.load(sys.stdin)["target_directory"])')

mkdir -p "$OUT"
machine() {
    echo "- date: $(date -u +%Y-%m-%dT%H:%M:%SZ); commit $(git rev-parse --short HEAD)$(git diff --quiet HEAD -- . ':!docs/bench' || echo ' (with uncommitted changes)')"
    echo "- CPU: $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2- | sed 's/^ *//'), $(nproc) cores; memory $(free -g | awk '/Mem:/{print $2}') GiB"
    echo "- build: release profile (the workspace's crates keep debug assertions and overflow checks, see Cargo.toml)"
    echo
    echo "| round | load average (1/5/15 min) before | busiest other processes before (% CPU over their lifetime) |"
    echo "| --- | --- | --- |"
}

busy() {
    ps -eo pcpu=,comm= --sort=-pcpu | awk '$1 > 1.0 && $2 != "ps" { printf "%s %s%%, ", $2, $1 }' | head -c 300 | sed 's/, $//'
}

for b in $BENCHES; do
    machine >"$OUT/$b.machine.part"
    for k in $(seq 1 "$ROUNDS"); do
        echo "bench_$b: round $k of $ROUNDS" >&2
        echo "| $k | $(cut -d' ' -f1-3 /proc/loadavg) | $(busy) |" >>"$OUT/$b.machine.part"
        "$target/release/examples/bench_$b" >"$OUT/$b.r$k.json.part"
        mv "$OUT/$b.r$k.json.part" "$OUT/$b.r$k.json"
    done
    python3 scripts/bench_summary.py "$b" "$OUT" "$ROUNDS" "$OUT/$b.machine.part" >"$OUT/$b.md"
    rm "$OUT/$b.machine.part"
    echo "wrote $OUT/$b.md" >&2
done
