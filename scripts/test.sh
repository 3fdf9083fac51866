#!/usr/bin/env bash
# The test command: bootstrap, then every test of the workspace, in the release profile that
# `scripts/main.sh` builds `dycot` in (the workspace's crates with debug assertions and
# overflow checks; see Cargo.toml), so the two commands share one build.
set -euo pipefail
cd "$(dirname "$0")/.."
# The reference files (shared/golden) sit beside the checkout; a clone of a local checkout
# elsewhere finds them beside the checkout it was cloned from. DYCOT_SHARED overrides both.
if [ -z "${DYCOT_SHARED:-}" ] && [ ! -d ../shared/golden ]; then
    origin="$(git config --get remote.origin.url 2>/dev/null || true)"
    if [ -n "$origin" ] && [ -d "$origin/../shared/golden" ]; then
        DYCOT_SHARED="$(cd "$origin/../shared" && pwd)"
        export DYCOT_SHARED
    fi
fi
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
# The dashboard in headless Chromium: a package of its own outside the workspace (its WebDriver
# client's dependencies never change the workspace's builds), run against the `dycot` above.
cargo test --release --locked --manifest-path tests/browser/Cargo.toml
# The Python package: built by maturin into the project's venv (on top of the same release
# build), then its pytest suite against real compiles, the CLI and a served `dycot serve`.
bash scripts/python.sh test
