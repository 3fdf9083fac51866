#!/usr/bin/env bash
# The main job: bootstrap, build, then run what exists of the pipeline end to end on CartPole:
# check the example reward in the sandbox, train PPO on it (judged by the env's true fitness),
# and ask the embedded model one question. Once the DyCoT-RE search loop lands this becomes
# `dycot run --env cartpole`.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/bootstrap.sh
cargo build --release --locked --bin dycot
dycot="${CARGO_TARGET_DIR:-target}/release/dycot"
"$dycot" doctor
"$dycot" reward check examples/rewards/cartpole_upright.rs --env cartpole
"$dycot" train --env cartpole --reward examples/rewards/cartpole_upright.rs --steps 40000 --out runs/main-cartpole
"$dycot" llm ping
