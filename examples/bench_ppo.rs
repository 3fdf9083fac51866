//! PPO quality and speed on CartPole-v1 with the paper's settings (appendix Table 3), one
//! thread: for each seed, the first 10-episode deterministic evaluation (every 10k steps) that
//! reaches 475, and env steps per CPU-second including updates. Prints one JSON object.
//!
//! Then SpaceMining with its built-in reward for `SM_STEPS` (default 1M) steps, with the paper's
//! settings and with observation/reward normalisation (SB3's VecNormalize), against a uniformly
//! random policy on the same 10 evaluation seeds.
//!
//! `cargo run --release --example bench_ppo [-- SEEDS STEPS SM_STEPS]`

use dycot::ppo::{evaluate_random, train, PpoConfig, RewardSource};

fn cpu_seconds() -> f64 {
    // SAFETY: getrusage writes into the struct we own.
    let mut u: libc::rusage = unsafe { std::mem::zeroed() };
    unsafe { libc::getrusage(libc::RUSAGE_SELF, &mut u) };
    let t = |v: libc::timeval| v.tv_sec as f64 + v.tv_usec as f64 * 1e-6;
    t(u.ru_utime) + t(u.ru_stime)
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let seeds: u64 = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(5);
    let steps: u64 = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(50_000);
    let env = dycot_envs::descriptor("cartpole").unwrap();
    let mut runs = Vec::new();
    let mut reached = 0;
    for seed in 0..seeds {
        let cfg = PpoConfig { total_timesteps: steps, seed, ..PpoConfig::default() };
        let cpu0 = cpu_seconds();
        let (report, _) = train(env, &RewardSource::Builtin, &cfg, &mut |_, _| {}).unwrap();
        let cpu = cpu_seconds() - cpu0;
        let first = report.curve.iter().find(|p| p.fitness_mean >= 475.0).map(|p| p.steps);
        if first.is_some_and(|s| s <= 40_000) {
            reached += 1;
        }
        runs.push(serde_json::json!({
            "seed": seed,
            "first_eval_at_or_above_475": first,
            "curve": report.curve.iter().map(|p| [p.steps as f64, p.fitness_mean]).collect::<Vec<_>>(),
            "steps_per_cpu_second": report.steps as f64 / cpu,
            "steps_per_wall_second": report.steps_per_second,
        }));
    }
    let sm_steps: u64 = args.get(3).and_then(|s| s.parse().ok()).unwrap_or(1_000_000);
    let sm = dycot_envs::descriptor("spacemining").unwrap();
    let base = PpoConfig { total_timesteps: sm_steps, ..PpoConfig::default() };
    let random = evaluate_random(sm, base.eval_episodes, base.eval_seed);
    let random_mean = random.iter().sum::<f64>() / random.len() as f64;
    // Paper settings as they are, and with SB3's VecNormalize (observation and reward
    // normalisation with running statistics).
    let spacemining: Vec<serde_json::Value> = [("paper_settings", base.clone()), ("with_vecnormalize", PpoConfig { normalize_obs: true, normalize_reward: true, ..base.clone() })]
        .into_iter()
        .map(|(name, cfg)| {
            let cpu0 = cpu_seconds();
            let (sm_report, _) = train(sm, &RewardSource::Builtin, &cfg, &mut |_, _| {}).unwrap();
            let sm_cpu = cpu_seconds() - cpu0;
            let last5: Vec<f64> = sm_report.curve.iter().rev().take(5).map(|p| p.fitness_mean).collect();
            serde_json::json!({
                "settings": name,
                "steps": sm_report.steps,
                "random_policy_fitness_mean": random_mean,
                "trained_final_fitness": sm_report.final_fitness(),
                "trained_last5_mean_fitness": last5.iter().sum::<f64>() / last5.len() as f64,
                "trained_best_fitness": sm_report.curve.iter().map(|p| p.fitness_mean).fold(f64::MIN, f64::max),
                "trained_final_success_rate": sm_report.curve.last().map(|p| p.success_rate),
                "steps_per_cpu_second": sm_report.steps as f64 / sm_cpu,
                "curve_every_100k": sm_report.curve.iter().filter(|p| p.steps % 100_000 == 0).map(|p| [p.steps as f64, p.fitness_mean]).collect::<Vec<_>>(),
            })
        })
        .collect();
    let mean_rate = runs.iter().map(|r| r["steps_per_cpu_second"].as_f64().unwrap()).sum::<f64>() / runs.len() as f64;
    println!(
        "{}",
        serde_json::to_string_pretty(&serde_json::json!({
            "benchmark": "ppo",
            "env": "cartpole",
            "settings": "appendix Table 3: n_steps 2048, batch 64, 10 epochs, lr 3e-4 linear, gamma 0.999, GAE 0.95, clip 0.2, ent 0.01, vf 0.5, [64, 64] tanh; 1 env; eval 10 episodes every 10k",
            "seeds_reaching_475_within_40k": reached,
            "seeds": seeds,
            "mean_steps_per_cpu_second": mean_rate,
            "runs": runs,
            "spacemining_builtin": spacemining,
        }))
        .unwrap()
    );
}
