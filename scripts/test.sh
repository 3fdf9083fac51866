#!/usr/bin/env bash
# The test command: bootstrap, then every test of the workspace.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/bootstrap.sh --tests
cargo test --workspace --locked "$@"
