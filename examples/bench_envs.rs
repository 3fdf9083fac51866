//! Environment throughput with random actions: one env stepped directly (steps per CPU-second
//! and per wall-second), and a `VecEnv` of 16 envs on 1 and on 2 threads (wall-clock steps per
//! second). Prints one JSON object.
//!
//! `cargo run --release --example bench_envs [-- STEPS]`

use std::time::Instant;

use dycot_envs::{EnvDescriptor, VecEnv};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

fn cpu_seconds() -> f64 {
    // SAFETY: getrusage writes into the struct we own.
    let mut u: libc::rusage = unsafe { std::mem::zeroed() };
    unsafe { libc::getrusage(libc::RUSAGE_SELF, &mut u) };
    let t = |v: libc::timeval| v.tv_sec as f64 + v.tv_usec as f64 * 1e-6;
    t(u.ru_utime) + t(u.ru_stime)
}

fn random_actions(d: &EnvDescriptor, n: usize, rng: &mut ChaCha8Rng, out: &mut Vec<f32>) {
    out.resize(n * d.action_dim(), 0.0);
    for a in out.chunks_mut(d.action_dim()) {
        d.action.sample(rng, a);
    }
}

/// Steps per wall-second (and per CPU-second) of `n` envs on `threads` threads.
fn vec_rate(d: &'static EnvDescriptor, n: usize, threads: usize, steps: usize) -> (f64, f64) {
    let mut v = VecEnv::new(n, 0, || dycot_envs::instantiate(d)).with_threads(threads);
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let mut actions = Vec::new();
    let rounds = steps / n;
    let (t0, c0) = (Instant::now(), cpu_seconds());
    for _ in 0..rounds {
        random_actions(d, n, &mut rng, &mut actions);
        v.step(&actions).expect("a built-in env");
    }
    let total = (rounds * n) as f64;
    (total / t0.elapsed().as_secs_f64(), total / (cpu_seconds() - c0))
}

fn main() {
    let steps: usize = std::env::args().nth(1).and_then(|s| s.parse().ok()).unwrap_or(400_000);
    let mut out = Vec::new();
    for d in dycot_envs::all() {
        let (single_wall, single_cpu) = vec_rate(d, 1, 1, steps);
        let (vec1, _) = vec_rate(d, 16, 1, steps);
        let (vec2, vec2_cpu) = vec_rate(d, 16, 2, steps);
        out.push(serde_json::json!({
            "env": d.id,
            "single_env_steps_per_cpu_second": single_cpu.round(),
            "single_env_steps_per_second": single_wall.round(),
            "vec16_1_thread_steps_per_second": vec1.round(),
            "vec16_2_threads_steps_per_second": vec2.round(),
            "vec16_2_threads_steps_per_cpu_second": vec2_cpu.round(),
        }));
    }
    println!("{}", serde_json::to_string_pretty(&serde_json::json!({"steps": steps, "envs": out})).unwrap());
}
