#!/usr/bin/env bash
# The main job: bootstrap, build, then search for a CartPole reward with DyCoT-RE on the
# embedded local model (Think -> Code -> sandbox checks -> Repair -> PPO -> Analysis, both
# controllers on), writing runs/main-cartpole/ with its report.html. Extra arguments go to
# `dycot run` (e.g. --llm ollama, --iterations 5). An interrupted run is resumed.
set -euo pipefail
cd "$(dirname "$0")/.."
# What the build needs first; the rest (wasm toolchain, asc, model) is fetched while it runs.
bash scripts/bootstrap.sh --build
cargo build --release --locked --bin dycot &
build=$!
trap 'kill "$build" 2>/dev/null || true' EXIT
bash scripts/bootstrap.sh
wait "$build"
trap - EXIT
dycot="${CARGO_TARGET_DIR:-target}/release/dycot"
"$dycot" doctor
out=runs/main-cartpole
if [ -f "$out/config.toml" ] && [ $# -eq 0 ]; then
    "$dycot" run --resume "$out"
else
    rm -rf "$out"
    "$dycot" run --env cartpole --out "$out" "$@"
fi
"$dycot" compare "$out"
