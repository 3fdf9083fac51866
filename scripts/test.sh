#!/usr/bin/env bash
# The test command: bootstrap, then every test of the workspace, in the release profile that
# `scripts/main.sh` builds `dycot` in (the workspace's crates with debug assertions and
# overflow checks; see Cargo.toml), so the two commands share one build.
set -euo pipefail
cd "$(dirname "$0")/.."
# What the build needs first; the rest (wasm toolchain, asc, model, the tests' services) is
# fetched while the tests build.
bash scripts/bootstrap.sh --build
cargo test --workspace --release --locked --no-run &
build=$!
trap 'kill "$build" 2>/dev/null || true' EXIT
bash scripts/bootstrap.sh --tests
wait "$build"
trap - EXIT
cargo test --workspace --release --locked "$@"
