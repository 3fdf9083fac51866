//! Training throughput: environment steps per CPU-second of short PPO runs, one thread, on
//! the built-in reward (CartPole, BipedalWalker) and on a sandboxed reward (CartPole). Prints
//! one JSON object. Run two builds of it alternately to compare them on a noisy machine.
//!
//! `cargo run --release --example bench_train [-- STEPS]`

use dycot_engine::{Compiler, Limits, Sandbox, Snippet};
use dycot_ppo::{train, PpoConfig, RewardSource};

fn cpu_seconds() -> f64 {
    // SAFETY: getrusage writes into the struct we own.
    let mut u: libc::rusage = unsafe { std::mem::zeroed() };
    unsafe { libc::getrusage(libc::RUSAGE_SELF, &mut u) };
    let t = |v: libc::timeval| v.tv_sec as f64 + v.tv_usec as f64 * 1e-6;
    t(u.ru_utime) + t(u.ru_stime)
}

const SHAPED: &str = r#"fn compute_reward(t: &Transition, c: &mut Components) -> f32 {
    let upright = 1.0 - (t.pole_angle() / 0.21).abs();
    c.add("upright", upright);
    upright
}
"#;

fn main() {
    let steps: u64 = std::env::args().nth(1).and_then(|s| s.parse().ok()).unwrap_or(40_000);
    let cartpole = dycot_envs::descriptor("cartpole").unwrap();
    let walker = dycot_envs::descriptor("bipedal_walker").unwrap();
    let compiled =
        Compiler::default().compile(&Snippet::rust(SHAPED), cartpole).expect("the benchmark reward compiles");
    let module = Sandbox::new(Limits::default()).unwrap().load(&compiled, cartpole).unwrap();
    let mut out = serde_json::Map::new();
    for (name, env, reward, n_envs, total) in [
        ("cartpole_builtin", cartpole, RewardSource::Builtin, 1, steps),
        ("cartpole_module_8_envs", cartpole, RewardSource::Module(module), 8, steps),
        ("bipedal_walker_builtin", walker, RewardSource::Builtin, 1, steps / 4),
    ] {
        let cfg = PpoConfig {
            total_timesteps: total,
            n_envs,
            n_steps: 2048 / n_envs,
            eval_freq: 1 << 40,
            eval_episodes: 1,
            ..PpoConfig::default()
        };
        let cpu0 = cpu_seconds();
        let (report, _) = train(env, &reward, &cfg, &mut |_, _| {}).unwrap();
        out.insert(name.into(), serde_json::json!(report.steps as f64 / (cpu_seconds() - cpu0)));
    }
    println!("{}", serde_json::Value::Object(out));
}
