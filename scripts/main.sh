#!/usr/bin/env bash
# The main job: bootstrap, build, check the example CartPole reward in the sandbox.
# (Once the DyCoT search loop lands this becomes `dycot run --env cartpole`.)
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/bootstrap.sh
cargo build --release --locked --bin dycot
target="${CARGO_TARGET_DIR:-target}"
"$target/release/dycot" doctor
"$target/release/dycot" reward check examples/rewards/cartpole_upright.rs --env cartpole "$@"
