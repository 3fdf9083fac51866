//! The summary of a finished training, as the CLI prints it and the service answers it.

use dycot_envs::EnvDescriptor;
use serde::Serialize;

use super::{TrainFailure, TrainReport};

/// A finished training in numbers: what `dycot train --json` prints (with its output
/// directory) and what a `serve` training job answers.
#[derive(Debug, Serialize)]
pub struct TrainSummary {
    /// Env id.
    pub env: String,
    /// `builtin` or the snippet path.
    pub reward: String,
    /// Mean fitness of the saved policy (`policy.safetensors`), evaluated after the last
    /// update (or at the kept checkpoint with `keep_best`); `dycot eval` of the file with the
    /// same seeds reproduces it.
    pub final_fitness: Option<f64>,
    /// Success rate of the last evaluation.
    pub success_rate: Option<f64>,
    /// Best evaluation fitness.
    pub best_fitness: Option<f64>,
    /// First evaluated step whose mean fitness met the success threshold.
    pub steps_to_threshold: Option<u64>,
    /// Environment steps trained.
    pub steps: u64,
    /// Training steps of the saved policy (the best checkpoint's with `keep_best = true`).
    pub policy_steps: u64,
    /// Wall-clock seconds.
    pub wall_seconds: f64,
    /// Environment steps per second.
    pub steps_per_second: f64,
    /// The reward failure that stopped training early, if any.
    pub error: Option<TrainFailure>,
    /// Whether an interrupt (Ctrl-C) ended training early; the policy as last updated was
    /// evaluated and saved.
    pub interrupted: bool,
    /// Whether early stopping (`patience`) ended it before its budget.
    pub early_stopped: bool,
    /// The saved policy on the held-out test episodes (`test_episodes`), if any.
    pub test: Option<crate::HeldOut>,
}

impl TrainSummary {
    /// The summary of a finished training of `env` with the reward named `reward`.
    pub fn new(env: &EnvDescriptor, reward: String, report: &TrainReport) -> TrainSummary {
        let best =
            report.curve.iter().map(|p| p.fitness_mean).fold(None, |b: Option<f64>, f| Some(b.map_or(f, |b| b.max(f))));
        TrainSummary {
            env: dycot_envs::name_of(env),
            reward,
            final_fitness: report.final_fitness(),
            success_rate: report.curve.last().map(|p| p.success_rate),
            best_fitness: best,
            steps_to_threshold: report.steps_to_threshold,
            steps: report.steps,
            policy_steps: report.policy_steps,
            wall_seconds: report.wall_seconds,
            steps_per_second: report.steps_per_second,
            error: report.error.clone(),
            interrupted: report.interrupted,
            early_stopped: report.early_stopped,
            test: report.test.clone(),
        }
    }
}
