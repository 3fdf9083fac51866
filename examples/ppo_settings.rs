//! Which PPO settings turn a search's CartPole rewards into policies that balance, at the
//! search's budget (`search.train_steps`, 20k steps): the built-in reward and the rewards
//! saved in `examples/rewards/searched/` (written by the embedded 135M model during searches),
//! each trained on seeds 0..N under each setting, every saved policy judged on 10 held-out
//! episodes (`ppo.test_episodes`). Prints one JSON object: per setting the held-out fitness
//! (min/median/max/mean over all trainings) and how many reached the success threshold.
//!
//! `cargo run --release --example ppo_settings [-- SEEDS]` (default 4; about 4 minutes per
//! setting on 2 cores).

use std::path::Path;

use dycot::run::{run_ppo_default, SearchConfig};
use dycot_engine::{Compiler, Limits, Sandbox, Snippet};
use dycot_ppo::{train_many, PpoConfig, RewardSource, TrainJob};

/// The appendix's PPO (evaluated every 5000 steps, with the held-out test), each lever the run
/// default adds on top of it, and the run default itself.
fn settings() -> Vec<(&'static str, PpoConfig)> {
    let appendix = PpoConfig { eval_freq: 5_000, test_episodes: 10, ..PpoConfig::default() };
    let norm = PpoConfig { normalize_obs: true, normalize_reward: true, ..appendix.clone() };
    vec![
        ("appendix", appendix.clone()),
        ("n_steps_512", PpoConfig { n_steps: 512, ..appendix }),
        ("normalised", norm.clone()),
        ("normalised_keep_best", PpoConfig { keep_best: true, ..norm.clone() }),
        ("normalised_n_steps_512", PpoConfig { n_steps: 512, ..norm }),
        ("run_default", run_ppo_default()),
    ]
}

fn main() {
    let seeds: u64 = std::env::args().nth(1).and_then(|s| s.parse().ok()).unwrap_or(4);
    let env = dycot_envs::descriptor("cartpole").unwrap();
    let sandbox = Sandbox::new(Limits::default()).unwrap();
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("examples/rewards/searched");
    let mut files: Vec<_> = std::fs::read_dir(&dir).unwrap().map(|e| e.unwrap().path()).collect();
    files.sort();
    let mut rewards = vec![("builtin".to_string(), RewardSource::Builtin)];
    for f in files.iter().filter(|f| f.extension().is_some_and(|e| e == "rs")) {
        let code = std::fs::read_to_string(f).unwrap();
        let compiled = Compiler::default().compile(&Snippet::rust(&code), env).expect("a searched reward compiles");
        let module = sandbox.load(&compiled, env).unwrap();
        rewards.push((f.file_stem().unwrap().to_string_lossy().into_owned(), RewardSource::Module(module)));
    }
    let steps = SearchConfig::default().train_steps;
    let mut out = serde_json::Map::new();
    for (name, setting) in settings() {
        let jobs: Vec<TrainJob> = rewards
            .iter()
            .flat_map(|(_, reward)| {
                (0..seeds).map(|seed| TrainJob {
                    env,
                    reward: reward.clone(),
                    config: PpoConfig { total_timesteps: steps, seed, ..setting.clone() },
                })
            })
            .collect();
        let held_out: Vec<f64> = train_many(jobs, None)
            .into_iter()
            .map(|r| r.expect("a training").0.test.expect("a held-out test").fitness_mean)
            .collect();
        let mut sorted = held_out.clone();
        sorted.sort_by(f64::total_cmp);
        let per_reward: serde_json::Map<_, _> = rewards
            .iter()
            .zip(held_out.chunks(seeds as usize))
            .map(|((r, _), v)| (r.clone(), serde_json::json!(v)))
            .collect();
        out.insert(
            name.into(),
            serde_json::json!({
                "held_out_min": sorted[0],
                "held_out_median": sorted[sorted.len() / 2],
                "held_out_max": sorted[sorted.len() - 1],
                "held_out_mean": held_out.iter().sum::<f64>() / held_out.len() as f64,
                "solved": held_out.iter().filter(|f| **f >= env.success.fitness_threshold).count(),
                "trainings": held_out.len(),
                "per_reward": per_reward,
            }),
        );
    }
    out.insert(
        "settings".into(),
        serde_json::json!(format!(
            "CartPole, {steps} steps per training, seeds 0 to {}, 10 held-out test episodes (seeds 2000000..)",
            seeds.saturating_sub(1)
        )),
    );
    println!("{}", serde_json::Value::Object(out));
}
