#!/usr/bin/env bash
# Share of candidates that compile and that train, per language and mode, with the embedded
# model on CartPole (the README's figures): `dycot run --env cartpole --iterations 1
# --candidates 12 --train-steps 4096` in Rust and AssemblyScript, structured and free-form
# (free-form without the structured fallback, so its share is free-form's own), then
# `dycot compare` of the four runs. Runs go to runs/shares-<lang>-<mode>/; an existing one is
# replaced. Extra arguments go to every `dycot run` (e.g. --seed 3).
set -euo pipefail
cd "$(dirname "$0")/.."
if [ -z "${DYCOT_BIN:-}" ]; then
    bash scripts/bootstrap.sh
    cargo build --release --locked --bin dycot
fi
dycot="${DYCOT_BIN:-${CARGO_TARGET_DIR:-target}/release/dycot}"
config="$(mktemp)"
trap 'rm -f "$config"' EXIT
printf '[search]\nfallback_structured = false\n' >"$config"
runs=()
for mode in structured free-form; do
    for lang in rust as; do
        out="runs/shares-$lang-$mode"
        rm -rf "$out"
        start=$(date +%s)
        "$dycot" run --env cartpole --config "$config" --lang "$lang" --mode "$mode" --iterations 1 \
            --candidates 12 --train-steps 4096 --out "$out" --quiet "$@"
        echo "$lang $mode: $(( $(date +%s) - start )) s" >>"runs/shares-times.txt"
        runs+=("$out")
    done
done
echo
"$dycot" compare "${runs[@]}"
