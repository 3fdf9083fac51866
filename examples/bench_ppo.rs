//! PPO quality and speed on CartPole-v1 with the paper's settings (appendix Table 3), one
//! thread: for each seed, the first 10-episode deterministic evaluation (every 10k steps) that
//! reaches 475, and env steps per CPU-second including updates. Prints one JSON object.
//!
//! Then SpaceMining with its built-in reward for `SM_STEPS` (default 1M) steps on `SM_SEEDS`
//! (default 3) seeds, against a uniformly random policy. The fitness of one episode varies a lot
//! (a random policy: sd ≈ 1700 around ≈ 3400), so every evaluation uses 50 episodes, and the
//! best checkpoint (SB3's `EvalCallback` best model, `keep_best`) — picked on the evaluation
//! seeds — is measured again on 100 held-out test seeds, where the pick cannot flatter it.
//!
//! Last, throughput on BipedalWalker and Ant (50k steps, paper settings, no evaluation).
//!
//! `cargo run --release --example bench_ppo [-- SEEDS STEPS SM_STEPS SM_SEEDS]`

use dycot_ppo::{evaluate_random, train, PpoConfig, RewardSource};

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
    let sm_seeds: u64 = args.get(4).and_then(|s| s.parse().ok()).unwrap_or(3);
    let spacemining = spacemining(sm_steps, sm_seeds);
    // The physics envs: paper settings without evaluation (one final 1-episode evaluation),
    // as SB3's throughput is usually quoted.
    let physics: Vec<serde_json::Value> = ["bipedal_walker", "ant"]
        .into_iter()
        .map(|id| {
            let env = dycot_envs::descriptor(id).unwrap();
            let cfg = PpoConfig { total_timesteps: 50_000, eval_freq: 1_000_000, eval_episodes: 1, ..PpoConfig::default() };
            let cpu0 = cpu_seconds();
            let (report, _) = train(env, &RewardSource::Builtin, &cfg, &mut |_, _| {}).unwrap();
            serde_json::json!({ "env": id, "steps": report.steps, "steps_per_cpu_second": report.steps as f64 / (cpu_seconds() - cpu0) })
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
            "physics_envs_without_evaluation": physics,
        }))
        .unwrap()
    );
}

/// Mean and standard error of the mean.
fn mean_se(v: &[f64]) -> serde_json::Value {
    let n = v.len() as f64;
    let m = v.iter().sum::<f64>() / n;
    let var = v.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / (n - 1.0).max(1.0);
    serde_json::json!({ "mean": m, "se": (var / n).sqrt(), "episodes": v.len() })
}

/// SpaceMining, built-in reward: VecNormalize (observation and reward normalisation), 8 envs ×
/// 256 steps per rollout (the same 2048-step rollouts as the paper's settings), other settings
/// the paper's; 50-episode evaluations every 50k steps.
fn spacemining(steps: u64, seeds: u64) -> serde_json::Value {
    use dycot_ppo::evaluate;
    let sm = dycot_envs::descriptor("spacemining").unwrap();
    let base = PpoConfig {
        total_timesteps: steps,
        normalize_obs: true,
        normalize_reward: true,
        n_envs: 8,
        n_steps: 256,
        eval_freq: 50_000,
        eval_episodes: 50,
        keep_best: true,
        ..PpoConfig::default()
    };
    let test_seed = 2_000_000;
    let random_eval = evaluate_random(sm, base.eval_episodes, base.eval_seed).expect("a built-in env");
    let random_test = evaluate_random(sm, 100, test_seed).expect("a built-in env");
    let runs: Vec<serde_json::Value> = (0..seeds)
        .map(|seed| {
            let cfg = PpoConfig { seed, ..base.clone() };
            let cpu0 = cpu_seconds();
            let (report, best) = train(sm, &RewardSource::Builtin, &cfg, &mut |_, _| {}).unwrap();
            let cpu = cpu_seconds() - cpu0;
            let best_point = report.curve.iter().find(|p| p.steps == report.policy_steps).unwrap();
            let test = evaluate(sm, &best.model, &best.norm, 100, test_seed).expect("a built-in env");
            serde_json::json!({
                "seed": seed,
                "final_fitness_eval_seeds": report.final_fitness(),
                "final_fitness_se": report.curve.last().map(|p| p.fitness_std / (cfg.eval_episodes as f64).sqrt()),
                "best_checkpoint_steps": report.policy_steps,
                "best_checkpoint_fitness_eval_seeds": best_point.fitness_mean,
                "best_checkpoint_fitness_test_seeds": mean_se(&test),
                "best_checkpoint_success_rate_eval_seeds": best_point.success_rate,
                "steps_per_cpu_second": report.steps as f64 / cpu,
                "curve_every_100k": report.curve.iter().filter(|p| p.steps % 100_000 == 0).map(|p| [p.steps as f64, p.fitness_mean.round()]).collect::<Vec<_>>(),
            })
        })
        .collect();
    serde_json::json!({
        "settings": "VecNormalize (obs + reward), 8 envs x 256 steps, otherwise appendix Table 3; eval 50 episodes every 50k; keep_best",
        "steps": steps,
        "random_policy_eval_seeds": mean_se(&random_eval),
        "random_policy_test_seeds": mean_se(&random_test),
        "runs": runs,
    })
}
