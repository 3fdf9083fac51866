//! The `ray` executor against the local one on the same machine: a 4-candidate iteration's
//! trainings (CartPole, the default run's budget of 20k PPO steps each, one compiled reward
//! module) on this process's threads and as 4 Ray jobs on a one-node head on loopback with
//! as many CPUs as the machine, alternating, `BENCH_ROUNDS` (default 3) times; and the per-job
//! overhead of one job alone (nothing queued beside it): submit → first evaluation seen by the
//! host, and submit → summary back minus the training's own time. Prints one JSON object.
//!
//! Needs Ray in the project's venv (`bash scripts/bootstrap.sh --tests`) or `RAY=path/to/ray`,
//! and the `dycot` binary beside the examples (`cargo build --release --bin dycot`).
//!
//! `cargo run --release --example bench_ray`

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use dycot::executor::ray::{ActiveJobs, RayExecutor, RemoteOutcome, RemoteTraining};
use dycot::executor::{ExecutorConfig, ExecutorKind};
use dycot::run::dir::RunDir;
use dycot_engine::{Compiler, Limits, Sandbox, Snippet};
use dycot_ppo::{PpoConfig, RewardSource, TrainJob};

const REWARD: &str = include_str!("rewards/cartpole_upright.rs");
const CANDIDATES: u32 = 4;
const STEPS: u64 = 20_000;

fn stats(xs: &[f64]) -> serde_json::Value {
    let mut v = xs.to_vec();
    v.sort_by(f64::total_cmp);
    serde_json::json!({"min": v[0], "median": v[v.len() / 2], "max": v[v.len() - 1]})
}

/// Trains `n` candidates as concurrent Ray jobs; per candidate: (index, final fitness,
/// seconds from submission to the first evaluation the host saw, seconds of the job's wall
/// time beyond the training's own).
fn ray_iteration(
    rt: &tokio::runtime::Runtime,
    ray_exec: &Arc<RayExecutor>,
    dir: &std::path::Path,
    n: u32,
    training: &dyn Fn(u32) -> RemoteTraining,
) -> Vec<(usize, f64, f64, f64)> {
    let dir = Arc::new(RunDir::open(dir).unwrap());
    rt.block_on(async {
        let mut tasks = tokio::task::JoinSet::new();
        for c in 0..n {
            let (ray_exec, dir, training) = (ray_exec.clone(), dir.clone(), training(c));
            tasks.spawn(async move {
                let submitted = Instant::now();
                let first = Arc::new(Mutex::new(None));
                let seen = first.clone();
                let progress = move |_: u64| {
                    seen.lock().unwrap().get_or_insert(submitted.elapsed().as_secs_f64());
                };
                let out = ray_exec.train(&dir, &training, &progress).await.unwrap();
                let wall = submitted.elapsed().as_secs_f64();
                let RemoteOutcome::Trained { summary, .. } = out else { panic!("the job did not train") };
                let first = first.lock().unwrap().unwrap_or(wall);
                (c as usize, summary.curve.last().unwrap().fitness_mean, first, wall - summary.wall_seconds)
            });
        }
        tasks.join_all().await
    })
}

fn main() {
    let rounds: usize = std::env::var("BENCH_ROUNDS").ok().and_then(|s| s.parse().ok()).unwrap_or(3);
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let ray = std::env::var_os("RAY").map_or_else(|| root.join(".venv/bin/ray"), Into::into);
    let exe = std::env::current_exe().unwrap();
    let dycot = exe.parent().and_then(|p| p.parent()).unwrap().join("dycot");
    assert!(dycot.is_file(), "no dycot binary at {}: cargo build --release --bin dycot", dycot.display());
    let cpus = std::thread::available_parallelism().map_or(2, |n| n.get()) as u32;

    let env = dycot_envs::descriptor("cartpole").unwrap();
    let compiled = Compiler::default().compile(&Snippet::rust(REWARD), env).expect("the reward compiles");
    let module = Sandbox::new(Limits::default()).unwrap().load(&compiled, env).unwrap();
    let config = PpoConfig { total_timesteps: STEPS, eval_freq: 5_000, ..PpoConfig::default() };

    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
    let head = rt.block_on(dycot_ray::local::LocalHead::start(&ray, cpus, Duration::from_secs(120))).unwrap();
    for (k, v) in head.env() {
        std::env::set_var(k, v);
    }
    let cfg = ExecutorConfig {
        kind: ExecutorKind::Ray,
        address: Some(head.address().to_string()),
        worker: dycot.display().to_string(),
        poll_seconds: 0.05,
        ..ExecutorConfig::default()
    };
    let ray_exec = Arc::new(rt.block_on(RayExecutor::connect(&cfg, ActiveJobs::default())).unwrap());
    let scratch = std::env::temp_dir().join(format!("dycot-bench-ray-{}", std::process::id()));

    let (mut local_s, mut ray_s, mut first_eval, mut overhead) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let training = |c: u32| RemoteTraining {
        k: 0,
        candidate: c,
        env: env.id.clone(),
        module: Some((compiled.wasm.clone(), compiled.components.clone())),
        config: config.clone(),
    };
    let mut fitness_equal = true;
    for round in 0..rounds {
        let t = Instant::now();
        let jobs: Vec<TrainJob> = (0..CANDIDATES)
            .map(|_| TrainJob { env, reward: RewardSource::Module(module.clone()), config: config.clone() })
            .collect();
        let local: Vec<f64> = dycot_ppo::train_many(jobs, Some(cpus as usize))
            .into_iter()
            .map(|r| r.unwrap().0.curve.last().unwrap().fitness_mean)
            .collect();
        local_s.push(t.elapsed().as_secs_f64());

        let t = Instant::now();
        let results = ray_iteration(&rt, &ray_exec, &scratch.join(format!("r{round}")), CANDIDATES, &training);
        ray_s.push(t.elapsed().as_secs_f64());
        for (i, f, ..) in &results {
            fitness_equal &= *f == local[*i];
        }
        // One job alone, nothing queued beside it: the executor's own overhead.
        let alone = ray_iteration(&rt, &ray_exec, &scratch.join(format!("alone{round}")), 1, &training);
        first_eval.push(alone[0].2);
        overhead.push(alone[0].3);
    }
    drop(head);
    let _ = std::fs::remove_dir_all(&scratch);
    let ratio: Vec<f64> = ray_s.iter().zip(&local_s).map(|(r, l)| r / l).collect();
    println!(
        "{}",
        serde_json::json!({
            "candidates": CANDIDATES,
            "train_steps": STEPS,
            "cpus": cpus,
            "iteration_local_s": stats(&local_s),
            "iteration_ray_s": stats(&ray_s),
            "ray_over_local": stats(&ratio),
            "job_first_eval_s": stats(&first_eval),
            "job_overhead_s": stats(&overhead),
            "fitness_equal": fitness_equal,
        })
    );
}
