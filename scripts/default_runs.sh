#!/usr/bin/env bash
# The default search on each of the four envs with the embedded model, at a small size:
# `dycot run --env E --iterations 1 --candidates 2 --train-steps 4096`, then `dycot compare`
# of the four runs: usable candidates, best fitness, random play (the README's figures).
# Runs go to runs/default-<env>/; an existing one is replaced. Extra arguments go to every
# `dycot run` (e.g. --seed 3).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/bootstrap.sh
cargo build --release --locked --bin dycot
dycot="${DYCOT_BIN:-${CARGO_TARGET_DIR:-target}/release/dycot}"
for env in cartpole spacemining bipedal_walker ant; do
    out="runs/default-$env"
    rm -rf "$out"
    start=$(date +%s)
    "$dycot" run --env "$env" --iterations 1 --candidates 2 --train-steps 4096 --out "$out" --quiet "$@"
    echo "$env: $(( $(date +%s) - start )) s" >>"runs/default-times.txt"
done
echo
"$dycot" compare runs/default-cartpole runs/default-spacemining runs/default-bipedal_walker runs/default-ant
