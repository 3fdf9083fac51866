//! The env worker's cost: gymnasium's CartPole-v1 with 16 envs and random actions, stepped by
//! the Rust host through the worker (`python -m dycot.envworker`, one binary frame per batched
//! step) and by the same envs in a plain Python loop (step, reset at an episode's end) in one
//! interpreter. Rounds alternate the two; prints one JSON object with each side's env steps per
//! second (min / median / max over the rounds) and the bridge's cost, 1 - bridge / Python, of
//! the medians.
//!
//! Needs the project's venv with the package (`bash scripts/python.sh develop`).
//! `cargo run --release --example bench_bridge [-- BATCHED_STEPS [ROUNDS]]` (default 3000, 5);
//! `DYCOT_PYTHON` picks another interpreter.

use std::process::Command;
use std::time::Instant;

use dycot_envs::{EnvDescriptor, GymEnv};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

const ENVS: usize = 16;

/// The plain Python loop: prints its steps per second.
const PYTHON_ALONE: &str = r#"
import sys, time
import gymnasium as gym
import numpy as np
n, steps = int(sys.argv[1]), int(sys.argv[2])
envs = [gym.make("CartPole-v1") for _ in range(n)]
for i, e in enumerate(envs):
    e.reset(seed=i)
rng = np.random.default_rng(0)
t = time.perf_counter()
for _ in range(steps):
    actions = rng.integers(0, 2, n)
    for i, e in enumerate(envs):
        obs, r, terminated, truncated, info = e.step(int(actions[i]))
        if terminated or truncated:
            e.reset()
print(n * steps / (time.perf_counter() - t))
"#;

fn python() -> String {
    std::env::var("DYCOT_PYTHON").unwrap_or_else(|_| ".venv/bin/python".into())
}

/// CartPole-v1 as gymnasium has it: the built-in env's interface without its quantities.
fn descriptor() -> EnvDescriptor {
    let mut d = dycot_envs::descriptor("cartpole").expect("built in").clone();
    d.id = "cartpole_gymnasium".into();
    d.quantities.clear();
    d
}

fn python_alone(steps: usize) -> f64 {
    let out = Command::new(python())
        .args(["-c", PYTHON_ALONE, &ENVS.to_string(), &steps.to_string()])
        .output()
        .expect("the venv's python runs");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8_lossy(&out.stdout).trim().parse().expect("a rate")
}

fn bridge(d: &'static EnvDescriptor, steps: usize) -> f64 {
    let mut v = dycot_envs::vec_env(d, ENVS, 0).expect("the worker starts");
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let mut actions = vec![0f32; ENVS];
    let t = Instant::now();
    for _ in 0..steps {
        for a in actions.chunks_mut(1) {
            d.action.sample(&mut rng, a);
        }
        v.step(&actions).expect("the worker steps");
    }
    (ENVS * steps) as f64 / t.elapsed().as_secs_f64()
}

fn spread(mut v: Vec<f64>) -> serde_json::Value {
    v.sort_by(f64::total_cmp);
    serde_json::json!({"min": v[0].round(), "median": v[v.len() / 2].round(), "max": v[v.len() - 1].round()})
}

fn main() {
    let mut args = std::env::args().skip(1);
    let steps: usize = args.next().and_then(|s| s.parse().ok()).unwrap_or(3000);
    let rounds: usize = args.next().and_then(|s| s.parse().ok()).unwrap_or(5).max(1);
    let d = dycot_envs::worker::register(GymEnv::new("CartPole-v1", descriptor(), python())).expect("registers");
    let (mut alone, mut bridged) = (Vec::new(), Vec::new());
    for _ in 0..rounds {
        alone.push(python_alone(steps));
        bridged.push(bridge(d, steps));
    }
    let median = |v: &[f64]| {
        let mut s = v.to_vec();
        s.sort_by(f64::total_cmp);
        s[s.len() / 2]
    };
    let (a, b) = (median(&alone), median(&bridged));
    println!(
        "{}",
        serde_json::to_string_pretty(&serde_json::json!({
            "env": "CartPole-v1",
            "envs": ENVS,
            "batched_steps_per_round": steps,
            "rounds": rounds,
            "python_alone_steps_per_second": a.round(),
            "bridge_steps_per_second": b.round(),
            "bridge_cost": ((1.0 - b / a) * 1000.0).round() / 1000.0,
            "python_alone": spread(alone),
            "bridge": spread(bridged),
        }))
        .unwrap()
    );
}
