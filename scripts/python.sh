#!/usr/bin/env bash
# The Python package `dycot` (python/): `develop` builds it with maturin into the project's
# venv (.venv, made by `bash scripts/bootstrap.sh --tests`); `test` also runs its pytest suite;
# `wheel` builds an abi3 wheel into python/dist/. The build shares the release build of
# the README's commands ($CARGO_TARGET_DIR).
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
cd "$root"
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/dycot/target}"
venv="$root/.venv"
if [ ! -x "$venv/bin/maturin" ]; then
  bash scripts/bootstrap.sh --tests
fi
export VIRTUAL_ENV="$venv" PATH="$venv/bin:$PATH"
case "${1:-develop}" in
  develop) maturin develop --release --locked -m python/Cargo.toml ;;
  test)
    maturin develop --release --locked -m python/Cargo.toml
    python -m pytest -q python/tests -p no:cacheprovider
    ;;
  wheel) maturin build --release --locked -m python/Cargo.toml -o python/dist ;;
  *) echo "usage: scripts/python.sh [develop|test|wheel]" >&2; exit 2 ;;
esac
