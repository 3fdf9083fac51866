//! `dycot-ppo`: the trainer that judges a reward. PPO as Stable-Baselines3 implements it,
//! with rewards from the env or from a sandboxed wasm module, judged by the env's true fitness.
//!
//! [`train`] reads top to bottom like CleanRL's single-file PPO: storage, rollout ("action
//! logic", reward source, truncation bootstrap), GAE, then the clipped-loss epochs, then
//! evaluation at fixed checkpoints. [`nn`] holds the networks and Adam, [`policy`] the
//! actor-critic and the loss, [`checkpoint`] the safetensors format, [`reward`] where rewards
//! come from during training, [`smoke`] the pre-training check of a reward module on random
//! play and adversarial inputs, [`render`] episode frames, [`stats`] summary statistics.
//!
//! It owns training, evaluation and checkpoints. It does not compile or sandbox reward code
//! (`dycot-engine` does; this crate runs the modules it is given), has no environments of its
//! own (`dycot-envs`), and knows nothing of LLMs, searches or HTTP: the search (`dycot`) and
//! the service (`dycot-serve`) call it.

#![warn(missing_docs)]
// `!(x > 0.0)` is how settings refuse NaN along with non-positive values.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

pub mod checkpoint;
mod evaluation;
pub mod logger;
pub mod nn;
pub mod policy;
pub mod render;
pub mod reward;
mod rollout;
pub mod smoke;
pub mod stats;
mod summary;

pub use logger::UpdateLog;
pub use summary::TrainSummary;

use std::time::Instant;

use dycot_engine::RewardError;
use dycot_envs::{ActionSpace, EnvDescriptor};
use nalgebra::DMatrix;
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

pub use crate::reward::RewardSource;
use evaluation::Checkpoints;
pub use evaluation::{evaluate, evaluate_random, evaluate_random_seeds, evaluate_seeds, HeldOut};
use nn::{flatten, unflatten, Adam};
use policy::{ActionHead, ActorCritic, LossCoefs, LossStats};
use rollout::RolloutBuffer;

/// PPO settings. Defaults are the paper's (appendix Table 3) on SB3's PPO defaults.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PpoConfig {
    /// Total environment steps to train for (summed over all envs).
    pub total_timesteps: u64,
    /// Number of parallel envs in the rollout.
    pub n_envs: usize,
    /// Steps per env per rollout (SB3 `n_steps`).
    pub n_steps: usize,
    /// Minibatch size.
    pub batch_size: usize,
    /// Optimisation epochs over each rollout.
    pub n_epochs: usize,
    /// Initial learning rate of Adam.
    pub learning_rate: f32,
    /// Decay the learning rate linearly to 0 over training (SB3's linear schedule).
    pub linear_lr_decay: bool,
    /// Discount factor γ.
    pub gamma: f32,
    /// λ of generalised advantage estimation.
    pub gae_lambda: f32,
    /// ε of the clipped surrogate.
    pub clip_range: f32,
    /// Clip of the value prediction around the old value; `None` leaves it unclipped.
    pub clip_range_vf: Option<f32>,
    /// Normalise advantages within each minibatch.
    pub normalize_advantage: bool,
    /// Entropy bonus coefficient.
    pub ent_coef: f32,
    /// Value loss coefficient.
    pub vf_coef: f32,
    /// Clip gradients to this global L2 norm.
    pub max_grad_norm: f32,
    /// Hidden layer widths of both the policy and the value network.
    pub hidden: Vec<usize>,
    /// Normalise observations with running statistics (as SB3's VecNormalize).
    pub normalize_obs: bool,
    /// Scale rewards by the running std of the discounted return (as VecNormalize).
    pub normalize_reward: bool,
    /// Evaluate every this many environment steps.
    pub eval_freq: u64,
    /// Deterministic evaluation episodes per checkpoint.
    pub eval_episodes: usize,
    /// Seed of the first evaluation episode (episode k uses `eval_seed + k`), unless
    /// `eval_seeds` lists them.
    pub eval_seed: u64,
    /// The evaluation episodes' seeds, repeated in turn over the `eval_episodes` episodes
    /// (the appendix's fixed `[5, 10, 15, 20, 25]`); empty: `eval_seed + k`.
    pub eval_seeds: Vec<u64>,
    /// Seed of networks, sampling and training envs.
    pub seed: u64,
    /// Return the policy of the best evaluation checkpoint instead of the last one, as SB3's
    /// `EvalCallback(best_model_save_path=…)` keeps it; `TrainReport::policy_steps` says which.
    pub keep_best: bool,
    /// Episodes of one more evaluation of the returned policy after training, on seeds
    /// `test_seed`, `test_seed + 1`, … that no checkpoint was judged on
    /// ([`TrainReport::test`]): with `keep_best`, the kept checkpoint won its place on the
    /// evaluation seeds, so only these episodes measure it without that selection's bias.
    /// 0: none.
    pub test_episodes: usize,
    /// Seed of the first held-out test episode; the test seeds must not meet the evaluation
    /// seeds.
    pub test_seed: u64,
    /// Stop once this many evaluations in a row brought no new best mean fitness (the
    /// appendix's early stopping; SB3's `StopTrainingOnNoModelImprovement`, which stops one
    /// evaluation later). `None` trains the whole budget.
    pub patience: Option<u32>,
}

impl Default for PpoConfig {
    fn default() -> Self {
        PpoConfig {
            total_timesteps: 100_000,
            n_envs: 1,
            n_steps: 2048,
            batch_size: 64,
            n_epochs: 10,
            learning_rate: 3e-4,
            linear_lr_decay: true,
            gamma: 0.999,
            gae_lambda: 0.95,
            clip_range: 0.2,
            clip_range_vf: None,
            normalize_advantage: true,
            ent_coef: 0.01,
            vf_coef: 0.5,
            max_grad_norm: 0.5,
            hidden: vec![64, 64],
            normalize_obs: false,
            normalize_reward: false,
            eval_freq: 10_000,
            eval_episodes: 10,
            eval_seed: 1_000_000,
            eval_seeds: Vec::new(),
            seed: 0,
            keep_best: false,
            test_episodes: 0,
            test_seed: 2_000_000,
            patience: None,
        }
    }
}

/// Most transitions one rollout may hold (`n_envs × n_steps`): the rollout buffers are sized
/// from it, and sizes past this overflow or exhaust memory.
pub const MAX_ROLLOUT: usize = 1 << 24;
/// Most weights between the hidden layers of one network (about 64 MiB of `f32` per copy).
pub const MAX_HIDDEN_WEIGHTS: u64 = 1 << 24;
/// Most passes over one rollout.
pub const MAX_EPOCHS: usize = 1_000;
/// Most episodes of one evaluation.
pub const MAX_EVAL_EPISODES: usize = 10_000;
/// Widest hidden layer (a 16384 × 16384 layer is already 1 GiB of weights).
pub const MAX_HIDDEN: usize = 1 << 14;
/// Most hidden layers.
pub const MAX_LAYERS: usize = 64;

impl PpoConfig {
    /// The seed of each evaluation episode: `eval_seeds` in turn, or `eval_seed + k`.
    pub fn eval_seed_list(&self) -> Vec<u64> {
        (0..self.eval_episodes)
            .map(|k| match self.eval_seeds.as_slice() {
                [] => self.eval_seed.wrapping_add(k as u64),
                seeds => seeds[k % seeds.len()],
            })
            .collect()
    }

    /// The seeds of the held-out test episodes: `test_seed + k` for each of `test_episodes`.
    pub fn test_seeds(&self) -> std::ops::Range<u64> {
        self.test_seed..self.test_seed.saturating_add(self.test_episodes as u64)
    }

    /// Checks the settings make sense; returns what is wrong.
    pub fn validate(&self) -> Result<(), dycot_interface::InvalidSettings> {
        let mut bad = Vec::new();
        if self.n_envs == 0 || self.n_steps == 0 || self.batch_size == 0 || self.n_epochs == 0 {
            bad.push("n_envs, n_steps, batch_size and n_epochs must be at least 1".to_string());
        }
        if self.hidden.is_empty() || self.hidden.contains(&0) {
            bad.push("hidden must list at least one non-zero width".into());
        }
        if self.hidden.len() > MAX_LAYERS {
            bad.push(format!("hidden lists {} layers; at most {MAX_LAYERS}", self.hidden.len()));
        }
        if !(0.0..=1.0).contains(&self.gamma) || !(0.0..=1.0).contains(&self.gae_lambda) {
            bad.push("gamma and gae_lambda must lie in [0, 1]".into());
        }
        if !(self.learning_rate > 0.0) || !(self.clip_range > 0.0) || !(self.max_grad_norm > 0.0) {
            bad.push("learning_rate, clip_range and max_grad_norm must be positive".into());
        }
        if let Some(eps) = self.clip_range_vf {
            if eps.is_nan() || eps <= 0.0 {
                bad.push(format!(
                    "clip_range_vf must be positive (leave it out for an unclipped value loss), got {eps}"
                ));
            }
        }
        for (key, v) in [("learning_rate", self.learning_rate), ("ent_coef", self.ent_coef), ("vf_coef", self.vf_coef)]
        {
            if !v.is_finite() {
                bad.push(format!("{key} must be a finite number, got {v}"));
            }
        }
        match self.n_envs.checked_mul(self.n_steps) {
            Some(t) if t <= MAX_ROLLOUT => {}
            _ => bad.push(format!(
                "a rollout of n_envs × n_steps = {} × {} transitions is over the limit of {MAX_ROLLOUT}",
                self.n_envs, self.n_steps
            )),
        }
        if let Some(w) = self.hidden.iter().find(|w| **w > MAX_HIDDEN) {
            bad.push(format!("hidden widths must be at most {MAX_HIDDEN}, got {w}"));
        }
        if self.eval_seeds.len() > MAX_EVAL_EPISODES {
            bad.push(format!("eval_seeds lists {} seeds; at most {MAX_EVAL_EPISODES}", self.eval_seeds.len()));
        }
        if self.patience == Some(0) {
            bad.push("patience must be at least 1 evaluation (leave it out to train the whole budget)".into());
        }
        if self.eval_freq == 0 || self.eval_episodes == 0 {
            bad.push("eval_freq and eval_episodes must be at least 1".into());
        }
        let weights = self.hidden.windows(2).fold(0u64, |n, w| n.saturating_add(w[0] as u64 * w[1] as u64));
        if weights > MAX_HIDDEN_WEIGHTS {
            bad.push(format!(
                "hidden layers of {:?} hold {weights} weights between them; at most {MAX_HIDDEN_WEIGHTS}",
                &self.hidden[..self.hidden.len().min(8)]
            ));
        }
        if self.n_epochs > MAX_EPOCHS {
            bad.push(format!("n_epochs must be at most {MAX_EPOCHS}, got {}", self.n_epochs));
        }
        if self.eval_episodes > MAX_EVAL_EPISODES {
            bad.push(format!("eval_episodes must be at most {MAX_EVAL_EPISODES}, got {}", self.eval_episodes));
        }
        if self.test_episodes > MAX_EVAL_EPISODES {
            bad.push(format!("test_episodes must be at most {MAX_EVAL_EPISODES}, got {}", self.test_episodes));
        } else if self.test_seed.checked_add(self.test_episodes as u64).is_none() {
            bad.push(format!(
                "test_seed {} leaves no room for {} test episodes' seeds below 2^64",
                self.test_seed, self.test_episodes
            ));
        } else if let Some(s) = self.eval_seed_list().into_iter().find(|s| self.test_seeds().contains(s)) {
            bad.push(format!(
                "the held-out test seeds {:?} include evaluation seed {s}; move test_seed",
                self.test_seeds()
            ));
        }
        dycot_interface::InvalidSettings::check(bad)
    }
}

/// Running mean and variance (Chan et al. parallel update), as SB3's `RunningMeanStd`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunningMeanStd {
    /// Mean per dimension.
    pub mean: Vec<f64>,
    /// Variance per dimension.
    pub var: Vec<f64>,
    /// Number of samples seen (starts at 1e-4 like SB3).
    pub count: f64,
}

impl RunningMeanStd {
    /// Statistics for `dim` values.
    pub fn new(dim: usize) -> Self {
        RunningMeanStd { mean: vec![0.0; dim], var: vec![1.0; dim], count: 1e-4 }
    }

    /// Adds a batch of rows (`n × dim`, row-major).
    pub fn update(&mut self, rows: &[f32]) {
        let dim = self.mean.len();
        let n = (rows.len() / dim) as f64;
        if n == 0.0 {
            return;
        }
        for d in 0..dim {
            let col = rows.iter().skip(d).step_by(dim).map(|v| f64::from(*v));
            let bmean = col.clone().sum::<f64>() / n;
            let bvar = col.map(|v| (v - bmean) * (v - bmean)).sum::<f64>() / n;
            let delta = bmean - self.mean[d];
            let total = self.count + n;
            self.mean[d] += delta * n / total;
            let m2 = self.var[d] * self.count + bvar * n + delta * delta * self.count * n / total;
            self.var[d] = m2 / total;
        }
        self.count += n;
    }
}

/// Observation and reward normalisation state, saved with the policy.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Normalizer {
    /// Observation statistics, when observations are normalised.
    pub obs: Option<RunningMeanStd>,
    /// Discounted-return statistics, when rewards are normalised.
    pub ret: Option<RunningMeanStd>,
}

const NORM_EPS: f64 = 1e-8;
const NORM_CLIP: f64 = 10.0;

impl Normalizer {
    /// Normalises observation rows in place (no-op when off).
    pub fn obs(&self, rows: &mut [f32]) {
        if let Some(s) = &self.obs {
            let dim = s.mean.len();
            for (i, v) in rows.iter_mut().enumerate() {
                let d = i % dim;
                *v = ((f64::from(*v) - s.mean[d]) / (s.var[d] + NORM_EPS).sqrt()).clamp(-NORM_CLIP, NORM_CLIP) as f32;
            }
        }
    }

    fn reward(&self, r: f32) -> f32 {
        match &self.ret {
            Some(s) => (f64::from(r) / (s.var[0] + NORM_EPS).sqrt()).clamp(-NORM_CLIP, NORM_CLIP) as f32,
            None => r,
        }
    }
}

/// One evaluation checkpoint of a training run.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct EvalPoint {
    /// Environment steps trained so far.
    pub steps: u64,
    /// Mean true fitness over the evaluation episodes (deterministic policy, fixed seeds).
    pub fitness_mean: f64,
    /// Std of that fitness.
    pub fitness_std: f64,
    /// Share of evaluation episodes meeting the descriptor's success criterion.
    pub success_rate: f64,
    /// Mean return of the training episodes finished since the last checkpoint, under the
    /// reward being trained on (`None` when no episode finished).
    pub shaped_return: Option<f64>,
    /// Mean per-step value of each reward component since the last checkpoint.
    pub components: Vec<(String, f64)>,
    /// Seconds since training started.
    pub wall_seconds: f64,
}

/// The reward failure that stopped a training early, and the step it happened at.
/// Serialised as the error's JSON ([`RewardError::to_json`]) with `step` added.
#[derive(Debug, Clone, PartialEq)]
pub struct TrainFailure {
    /// Environment steps taken when the reward failed.
    pub step: u64,
    /// The failure.
    pub error: RewardError,
}

impl Serialize for TrainFailure {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        let mut v = self.error.to_json();
        v["step"] = self.step.into();
        v.serialize(s)
    }
}

impl std::fmt::Display for TrainFailure {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "stopped at step {}: {}", self.step, self.error)
    }
}

/// The result of one training run.
#[derive(Debug, Clone, Serialize)]
pub struct TrainReport {
    /// Env id.
    pub env: String,
    /// `builtin` or the module's component list.
    pub reward: String,
    /// Evaluation checkpoints, in order.
    pub curve: Vec<EvalPoint>,
    /// Environment steps taken.
    pub steps: u64,
    /// Wall-clock seconds of the run.
    pub wall_seconds: f64,
    /// Environment steps per second, updates and evaluation included.
    pub steps_per_second: f64,
    /// First step whose 10-episode evaluation met the success criterion for all episodes'
    /// mean fitness (sample efficiency), if any.
    pub steps_to_threshold: Option<u64>,
    /// The reward module failure that stopped training, with the step it happened at.
    pub error: Option<TrainFailure>,
    /// Training steps of the returned policy: the last step, or the best checkpoint's with
    /// `keep_best`.
    #[serde(default)]
    pub policy_steps: u64,
    /// Whether [`Watch::stop`] ended training before its budget.
    pub interrupted: bool,
    /// Whether [`PpoConfig::patience`] ended training before its budget.
    #[serde(default)]
    pub early_stopped: bool,
    /// The returned policy on the held-out test episodes ([`PpoConfig::test_episodes`]).
    #[serde(default)]
    pub test: Option<HeldOut>,
    /// Last loss statistics.
    #[serde(skip)]
    pub last_loss: LossStats,
}

impl TrainReport {
    /// The fitness of the saved policy: the checkpoint at [`TrainReport::policy_steps`] (the
    /// last one, evaluated after the final update, unless `keep_best` kept an earlier one).
    pub fn final_fitness(&self) -> Option<f64> {
        self.kept_point().map(|p| p.fitness_mean)
    }

    /// The checkpoint of the returned policy (at [`TrainReport::policy_steps`], else the last).
    pub fn kept_point(&self) -> Option<&EvalPoint> {
        kept_point(&self.curve, self.policy_steps)
    }
}

/// The checkpoint of `curve` at `policy_steps` (the returned policy's), else the last one.
pub fn kept_point(curve: &[EvalPoint], policy_steps: u64) -> Option<&EvalPoint> {
    curve.iter().rev().find(|p| p.steps == policy_steps).or(curve.last())
}

/// A trained policy with its normalisation, ready to act or to save.
#[derive(Debug, Clone)]
pub struct TrainedPolicy {
    /// The networks.
    pub model: ActorCritic,
    /// Frozen normalisation statistics.
    pub norm: Normalizer,
    /// The config it was trained with.
    pub config: PpoConfig,
    /// Env id.
    pub env: String,
}

/// Why a training could not run (a reward failure during training is not this: it ends the
/// training early and is reported in [`TrainReport::error`]).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CannotTrain {
    /// The config cannot be used.
    #[error(transparent)]
    Settings(#[from] dycot_interface::InvalidSettings),
    /// The reward module cannot be instantiated.
    #[error("reward module: {0}")]
    Reward(#[from] RewardError),
    /// The env could not be made, reset or stepped (an env worker that died, hung or answered
    /// in the wrong shape): the training ends there.
    #[error("env: {0}")]
    Env(#[from] dycot_envs::EnvError),
    /// A training thread panicked (a bug of the host, reported rather than spread).
    #[error("training panicked")]
    Panicked,
}

/// A training's report and policy, or why it could not run.
pub type Trained = Result<(TrainReport, TrainedPolicy), CannotTrain>;

/// Called at each evaluation checkpoint (for progress display and early stopping).
pub type Progress<'a> = &'a mut dyn FnMut(&EvalPoint, u64);

/// What a caller sees of a training run as it goes, and how it ends one early.
pub struct Watch<'a> {
    /// Called at each evaluation checkpoint.
    pub on_eval: Progress<'a>,
    /// Called after each PPO update with the logger's record of it.
    pub on_update: &'a mut dyn FnMut(&UpdateLog),
    /// Once set, training stops at the next environment step: the partial rollout is
    /// dropped, the policy as last updated is evaluated and returned, and the report says
    /// [`TrainReport::interrupted`].
    pub stop: Option<&'a std::sync::atomic::AtomicBool>,
}

/// The action head for an env.
pub fn head_for(d: &EnvDescriptor) -> ActionHead {
    match &d.action {
        ActionSpace::Discrete { n, .. } => ActionHead::Categorical { n: *n },
        ActionSpace::Continuous { dims } => ActionHead::Gaussian {
            low: dims.iter().map(|f| f.range.map_or(-1.0, |r| r.0 as f32)).collect(),
            high: dims.iter().map(|f| f.range.map_or(1.0, |r| r.1 as f32)).collect(),
        },
    }
}

/// Trains PPO on env `env` with `reward`, returning the report and the final policy.
pub fn train(env: &'static EnvDescriptor, reward: &RewardSource, cfg: &PpoConfig, progress: Progress<'_>) -> Trained {
    train_watched(env, reward, cfg, Watch { on_eval: progress, on_update: &mut |_: &UpdateLog| {}, stop: None })
}

/// [`train`], reporting each update and stoppable from another thread (or a signal handler).
pub fn train_watched(env: &'static EnvDescriptor, reward: &RewardSource, cfg: &PpoConfig, watch: Watch<'_>) -> Trained {
    let Watch { on_eval, on_update, stop } = watch;
    let stopped = || stop.is_some_and(|s| s.load(std::sync::atomic::Ordering::Relaxed));
    cfg.validate()?;
    let start = Instant::now();
    let (n, t_max) = (cfg.n_envs, cfg.n_steps);
    let (od, ad) = (env.obs_dim(), env.action_dim());
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    let mut model = ActorCritic::new(od, head_for(env), &cfg.hidden, &mut rng);
    let mut params = flatten(&model);
    let mut adam = Adam::new(params.len(), 1e-5);
    let mut norm = Normalizer {
        obs: cfg.normalize_obs.then(|| RunningMeanStd::new(od)),
        ret: cfg.normalize_reward.then(|| RunningMeanStd::new(1)),
    };
    let coefs = LossCoefs {
        clip_range: cfg.clip_range,
        clip_range_vf: cfg.clip_range_vf,
        ent_coef: cfg.ent_coef,
        vf_coef: cfg.vf_coef,
        normalize_advantage: cfg.normalize_advantage,
    };
    let mut rewarder = reward.rewarder()?;
    let component_names = reward.components().to_vec();
    let reward_name = match reward {
        RewardSource::Builtin => "builtin".to_string(),
        RewardSource::Module(_) => component_names.join("+"),
    };

    let mut buffer = RolloutBuffer::new(t_max, n, od, ad);
    let mut venv = dycot_envs::vec_env(env, n, cfg.seed.wrapping_mul(7919).wrapping_add(1))?;
    let mut episode_starts = vec![1f32; n];
    let mut shaped_ep_return = vec![0f64; n];
    let mut ep_len = vec![0u64; n];
    let mut episodes = logger::EpisodeWindow::default();
    let mut n_updates = 0u64;
    let mut discounted_ret = vec![0f64; n];
    let mut env_actions = vec![0f32; n * ad];
    let mut rewards = vec![0f32; n];
    let mut checkpoints = Checkpoints::new(env, cfg, component_names, start, on_eval);
    let (mut error, mut interrupted, mut early_stopped, mut last_loss) = (None, false, false, LossStats::default());
    let mut global_step = 0u64;

    'training: while global_step < cfg.total_timesteps {
        // Learning rate: SB3's linear schedule on the remaining progress.
        let progress_remaining = 1.0 - global_step as f32 / cfg.total_timesteps as f32;
        let lr = if cfg.linear_lr_decay { cfg.learning_rate * progress_remaining } else { cfg.learning_rate };

        // ---- rollout ----
        buffer.reset();
        for t in 0..t_max {
            if stopped() {
                // The partial rollout trains nothing: the policy is the one of the last update.
                interrupted = true;
                break 'training;
            }
            let obs = buffer.begin_step(&venv.obs, &episode_starts, &mut norm);

            // ALGO LOGIC: action logic
            let acted = model.act(&DMatrix::from_column_slice(od, n, obs), false, &mut rng);
            for (raw, env_action) in acted.actions.as_slice().chunks(ad).zip(env_actions.chunks_mut(ad)) {
                model.env_action(raw, env_action);
            }
            buffer.record_policy(acted.actions.as_slice(), &acted.log_prob, &acted.values);

            venv.step(&env_actions)?;
            global_step += n as u64;

            // Reward: the env's own, or the sandboxed module's, one call over all envs.
            let scored = rewarder.score(&venv, &env_actions, |i, r, components| {
                rewards[i] = r;
                checkpoints.components(components);
            });
            if let Err(e) = scored {
                error = Some(TrainFailure { step: global_step, error: e });
                break 'training;
            }

            for i in 0..n {
                let flags = venv.flags[i];
                shaped_ep_return[i] += f64::from(rewards[i]);
                ep_len[i] += 1;
                let mut r = rewards[i];
                if let Some(s) = norm.ret.as_mut() {
                    discounted_ret[i] = discounted_ret[i] * f64::from(cfg.gamma) + f64::from(r);
                    s.update(&[discounted_ret[i] as f32]);
                }
                r = norm.reward(r);
                // Bootstrap truncated episodes from the value of their real final observation.
                if flags.truncated && !flags.terminated {
                    let mut last = venv.next_obs[i * od..(i + 1) * od].to_vec();
                    norm.obs(&mut last);
                    r += cfg.gamma * model.values(&DMatrix::from_column_slice(od, 1, &last))[0];
                }
                buffer.set_reward(i, r);
                let done = flags.terminated || flags.truncated;
                episode_starts[i] = if done { 1.0 } else { 0.0 };
                if done {
                    checkpoints.episode_finished(shaped_ep_return[i]);
                    episodes.push(shaped_ep_return[i], ep_len[i]);
                    shaped_ep_return[i] = 0.0;
                    ep_len[i] = 0;
                    discounted_ret[i] = 0.0;
                }
            }

            if checkpoints.after_step(global_step, &model, &norm)? {
                // No new best for `patience` evaluations: the partial rollout trains nothing.
                early_stopped = true;
                break 'training;
            }
            if global_step >= cfg.total_timesteps && t + 1 < t_max {
                // The budget ends mid-rollout: train on what was collected.
                break;
            }
        }

        // ---- bootstrap value if not done; GAE(λ) ----
        let mut last_obs = venv.obs.clone();
        norm.obs(&mut last_obs);
        let last_values = model.values(&DMatrix::from_column_slice(od, n, &last_obs));
        buffer.compute_returns_and_advantage(&last_values, &episode_starts, cfg.gamma, cfg.gae_lambda);

        // ---- optimise the policy and value networks ----
        let mut order: Vec<usize> = (0..buffer.transitions()).collect();
        let mut means = logger::LossMeans::default();
        'update: for _epoch in 0..cfg.n_epochs {
            order.shuffle(&mut rng);
            for chunk in order.chunks(cfg.batch_size) {
                // A stop request ends the update too (a long one could take minutes); the
                // rollout loop then stops at its next step.
                if stopped() {
                    break 'update;
                }
                let (stats, grad) = model.loss_and_grad(&buffer.minibatch(chunk), &coefs);
                let mut g = flatten(&grad);
                let norm2 = g.iter().map(|x| x * x).sum::<f32>().sqrt();
                if norm2 > cfg.max_grad_norm {
                    let scale = cfg.max_grad_norm / (norm2 + 1e-6);
                    g.iter_mut().for_each(|x| *x *= scale);
                }
                adam.step(&mut params, &g, lr);
                unflatten(&mut model, &params);
                means.add(&stats);
                last_loss = stats;
            }
        }
        n_updates += 1;
        let (ep_rew_mean, ep_len_mean) = episodes.means();
        let [approx_kl, clip_fraction, entropy_loss, policy_gradient_loss, value_loss, loss] = means.means();
        let (values, returns) = buffer.values_and_returns();
        on_update(&UpdateLog {
            steps: global_step,
            n_updates,
            ep_rew_mean,
            ep_len_mean,
            approx_kl,
            clip_fraction,
            entropy_loss,
            policy_gradient_loss,
            value_loss,
            loss,
            explained_variance: logger::explained_variance(values, returns),
            learning_rate: f64::from(lr),
            clip_range: f64::from(cfg.clip_range),
            fps: global_step as f64 / start.elapsed().as_secs_f64().max(1e-9),
        });
        if buffer.len() < t_max {
            break;
        }
    }

    // The final checkpoint evaluates the policy after its last update, the one that is saved.
    let (curve, steps_to_threshold, kept) = checkpoints.finish(global_step, model, norm, early_stopped)?;
    let test = match cfg.test_episodes {
        0 => None,
        _ => Some(evaluation::held_out(env, &kept.model, &kept.norm, &cfg.test_seeds().collect::<Vec<_>>())?),
    };
    let wall_seconds = start.elapsed().as_secs_f64();
    let report = TrainReport {
        env: dycot_envs::name_of(env),
        reward: reward_name,
        curve,
        steps: global_step,
        wall_seconds,
        steps_per_second: global_step as f64 / wall_seconds.max(1e-9),
        steps_to_threshold,
        error,
        policy_steps: kept.steps,
        interrupted,
        early_stopped,
        test,
        last_loss,
    };
    let policy =
        TrainedPolicy { model: kept.model, norm: kept.norm, config: cfg.clone(), env: dycot_envs::name_of(env) };
    Ok((report, policy))
}

/// One training job for [`train_many`].
#[derive(Clone)]
pub struct TrainJob {
    /// The env.
    pub env: &'static EnvDescriptor,
    /// The reward to train on.
    pub reward: RewardSource,
    /// Settings, including the budget (`total_timesteps`) and the seed.
    pub config: PpoConfig,
}

/// Runs `jobs` concurrently on `threads` worker threads (default: the machine's parallelism),
/// returning their results in job order. Each job is independent; one failing job does not
/// affect the others.
pub fn train_many(jobs: Vec<TrainJob>, threads: Option<usize>) -> Vec<Trained> {
    train_many_watched(jobs, threads, &|_, _: TrainEvent<'_>| {})
}

/// What [`train_many_watched`] reports of one job as it trains.
#[derive(Debug, Clone, Copy)]
pub enum TrainEvent<'a> {
    /// A PPO update finished.
    Update(&'a UpdateLog),
    /// An evaluation checkpoint was taken.
    Eval(&'a EvalPoint),
}

/// [`train_many`], calling `on_event(job, event)` after each update and at each evaluation
/// checkpoint of each job (from the job's worker thread).
pub fn train_many_watched(
    jobs: Vec<TrainJob>,
    threads: Option<usize>,
    on_event: &(dyn Fn(usize, TrainEvent<'_>) + Sync),
) -> Vec<Trained> {
    let workers = threads
        .unwrap_or_else(|| std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1))
        .clamp(1, jobs.len().max(1));
    let next = std::sync::atomic::AtomicUsize::new(0);
    let results: Vec<std::sync::Mutex<Option<Trained>>> = jobs.iter().map(|_| std::sync::Mutex::new(None)).collect();
    std::thread::scope(|s| {
        for _ in 0..workers {
            s.spawn(|| loop {
                let i = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                let Some(job) = jobs.get(i) else { break };
                let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                    let watch = Watch {
                        on_eval: &mut |p, _| on_event(i, TrainEvent::Eval(p)),
                        on_update: &mut |u| on_event(i, TrainEvent::Update(u)),
                        stop: None,
                    };
                    train_watched(job.env, &job.reward, &job.config, watch)
                }))
                .unwrap_or(Err(CannotTrain::Panicked));
                *results[i].lock().expect("result slot") = Some(r);
            });
        }
    });
    results.into_iter().map(|m| m.into_inner().expect("result slot").expect("every job ran")).collect()
}
