//! Judging a policy by the task's true fitness: deterministic evaluation episodes, the
//! checkpoint hook training calls after each step, and random play as the baseline.

use std::time::Instant;

use dycot_envs::{EnvDescriptor, EnvError, VecEnv};
use nalgebra::DMatrix;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::policy::ActorCritic;
use super::{EvalPoint, Normalizer, PpoConfig, Progress};

/// What training reports between checkpoints: returns of finished training episodes under the
/// reward being trained on, and the per-step sums of each reward component.
struct SinceCheckpoint {
    finished_returns: Vec<f64>,
    component_sums: Vec<f64>,
    component_steps: u64,
}

/// The best checkpoint so far, for `keep_best`.
struct Best {
    fitness: f64,
    model: ActorCritic,
    norm: Normalizer,
    steps: u64,
}

/// Evaluation at fixed checkpoints (every `eval_freq` steps, and after the final update) and
/// keep-best, outside the rollout: training tells it about episodes and components as they
/// happen and calls [`Checkpoints::after_step`]; [`Checkpoints::finish`] takes the last one.
pub(super) struct Checkpoints<'a> {
    env: &'static EnvDescriptor,
    cfg: &'a PpoConfig,
    component_names: Vec<String>,
    start: Instant,
    next_eval: u64,
    since: SinceCheckpoint,
    best: Option<Best>,
    /// Best mean fitness so far and evaluations since it, for early stopping.
    plateau: (f64, u32),
    progress: Progress<'a>,
    /// The env episodes are evaluated in, made at the first checkpoint and kept (a worker
    /// process is started once per training, not once per checkpoint).
    eval_env: Option<VecEnv>,
    /// Checkpoints taken, in order.
    pub curve: Vec<EvalPoint>,
    /// First checkpoint step whose mean fitness met the success criterion.
    pub steps_to_threshold: Option<u64>,
}

/// The policy training returns: the last one, or the best checkpoint's with `keep_best`.
pub(super) struct Kept {
    pub model: ActorCritic,
    pub norm: Normalizer,
    pub steps: u64,
}

impl<'a> Checkpoints<'a> {
    pub fn new(
        env: &'static EnvDescriptor,
        cfg: &'a PpoConfig,
        component_names: Vec<String>,
        start: Instant,
        progress: Progress<'a>,
    ) -> Self {
        let since = SinceCheckpoint {
            finished_returns: Vec::new(),
            component_sums: vec![0.0; component_names.len()],
            component_steps: 0,
        };
        Checkpoints {
            env,
            cfg,
            component_names,
            start,
            next_eval: cfg.eval_freq,
            since,
            best: None,
            plateau: (f64::NEG_INFINITY, 0),
            progress,
            eval_env: None,
            curve: Vec::new(),
            steps_to_threshold: None,
        }
    }

    /// A training episode ended with this return under the trained reward.
    pub fn episode_finished(&mut self, shaped_return: f64) {
        self.since.finished_returns.push(shaped_return);
    }

    /// One env's step gave these component values (none for the built-in reward).
    pub fn components(&mut self, values: &[f32]) {
        for (s, v) in self.since.component_sums.iter_mut().zip(values) {
            *s += f64::from(*v);
        }
        self.since.component_steps += 1;
    }

    /// After each vectorised step: evaluates when a checkpoint is due, and says whether
    /// training should stop there ([`PpoConfig::patience`] evaluations without a new best).
    /// The last checkpoint is taken by [`Self::finish`], on the policy that is saved.
    pub fn after_step(&mut self, steps: u64, model: &ActorCritic, norm: &Normalizer) -> Result<bool, EnvError> {
        if steps < self.next_eval || steps >= self.cfg.total_timesteps {
            return Ok(false);
        }
        let point = self.take(steps, model, norm)?;
        if self.cfg.keep_best && self.best.as_ref().is_none_or(|b| point.fitness_mean > b.fitness) {
            self.best = Some(Best { fitness: point.fitness_mean, model: model.clone(), norm: norm.clone(), steps });
        }
        let (best, since) = &mut self.plateau;
        if point.fitness_mean > *best {
            (*best, *since) = (point.fitness_mean, 0);
        } else {
            *since += 1;
        }
        let stop = self.cfg.patience.is_some_and(|p| *since >= p);
        self.curve.push(point);
        while self.next_eval <= steps {
            self.next_eval += self.cfg.eval_freq;
        }
        Ok(stop)
    }

    /// The final checkpoint, and the policy to return.
    /// With `just_taken` (early stopping ended training at the checkpoint it had just taken,
    /// with no update since), that checkpoint is the final one and is not taken again.
    pub fn finish(
        mut self,
        steps: u64,
        model: ActorCritic,
        norm: Normalizer,
        just_taken: bool,
    ) -> Result<(Vec<EvalPoint>, Option<u64>, Kept), EnvError> {
        let point = match self.curve.pop() {
            Some(p) if just_taken && p.steps == steps => p,
            last => {
                self.curve.extend(last);
                self.take(steps, &model, &norm)?
            }
        };
        let last_is_best = self.best.as_ref().is_some_and(|b| point.fitness_mean > b.fitness);
        self.curve.push(point);
        let kept = match self.best.filter(|_| !last_is_best) {
            Some(b) => Kept { model: b.model, norm: b.norm, steps: b.steps },
            None => Kept { model, norm, steps },
        };
        Ok((self.curve, self.steps_to_threshold, kept))
    }

    fn take(&mut self, steps: u64, model: &ActorCritic, norm: &Normalizer) -> Result<EvalPoint, EnvError> {
        let (env, cfg) = (self.env, self.cfg);
        let seeds = cfg.eval_seed_list();
        let venv = match &mut self.eval_env {
            Some(v) => v,
            None => self.eval_env.insert(dycot_envs::vec_env(env, 1, seeds.first().copied().unwrap_or(0))?),
        };
        let judged = HeldOut::of(env, &episodes_in(venv, model, norm, &seeds)?);
        let since = &mut self.since;
        let finished = &since.finished_returns;
        let shaped = (!finished.is_empty()).then(|| finished.iter().sum::<f64>() / finished.len() as f64);
        since.finished_returns.clear();
        let per_step = since.component_steps.max(1) as f64;
        let components =
            self.component_names.iter().zip(&since.component_sums).map(|(n, s)| (n.clone(), s / per_step)).collect();
        since.component_sums.iter_mut().for_each(|s| *s = 0.0);
        since.component_steps = 0;
        let point = EvalPoint {
            steps,
            fitness_mean: judged.fitness_mean,
            fitness_std: judged.fitness_std,
            success_rate: judged.success_rate,
            shaped_return: shaped,
            components,
            wall_seconds: self.start.elapsed().as_secs_f64(),
        };
        if self.steps_to_threshold.is_none() && point.fitness_mean >= env.success.fitness_threshold {
            self.steps_to_threshold = Some(steps);
        }
        (self.progress)(&point, steps);
        Ok(point)
    }
}

/// A policy's fitness on held-out test episodes ([`crate::PpoConfig::test_episodes`]).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HeldOut {
    /// Episodes played.
    pub episodes: usize,
    /// Mean true fitness.
    pub fitness_mean: f64,
    /// Std of that fitness.
    pub fitness_std: f64,
    /// Share of the episodes meeting the descriptor's success criterion.
    pub success_rate: f64,
}

/// `model` judged on one deterministic episode per seed of `seeds`.
pub(super) fn held_out(
    env: &'static EnvDescriptor,
    model: &ActorCritic,
    norm: &Normalizer,
    seeds: &[u64],
) -> Result<HeldOut, EnvError> {
    Ok(HeldOut::of(env, &evaluate_seeds(env, model, norm, seeds)?))
}

impl HeldOut {
    /// The statistics of the episodes' fitness values `fit`.
    fn of(env: &EnvDescriptor, fit: &[f64]) -> HeldOut {
        let (fitness_mean, fitness_std) = crate::stats::mean_std(fit).unwrap_or((f64::NAN, f64::NAN));
        let met = fit.iter().filter(|f| **f >= env.success.fitness_threshold).count();
        HeldOut { episodes: fit.len(), fitness_mean, fitness_std, success_rate: met as f64 / fit.len().max(1) as f64 }
    }

    /// Whether these figures could come from a test ([`HeldOut::of`] at least one and at most
    /// [`crate::MAX_EVAL_EPISODES`] episodes): a record read back from a worker or a run
    /// directory is refused otherwise.
    pub fn is_plausible(&self) -> bool {
        (1..=crate::MAX_EVAL_EPISODES).contains(&self.episodes)
            && self.fitness_mean.is_finite()
            && self.fitness_std.is_finite()
            && self.fitness_std >= 0.0
            && (0.0..=1.0).contains(&self.success_rate)
    }
}

/// True fitness of `episodes` deterministic episodes with seeds `seed`, `seed + 1`, ….
pub fn evaluate(
    env: &'static EnvDescriptor,
    model: &ActorCritic,
    norm: &Normalizer,
    episodes: usize,
    seed: u64,
) -> Result<Vec<f64>, EnvError> {
    let seeds: Vec<u64> = (0..episodes as u64).map(|k| seed.wrapping_add(k)).collect();
    evaluate_seeds(env, model, norm, &seeds)
}

/// True fitness of one deterministic episode per seed of `seeds`, in order.
pub fn evaluate_seeds(
    env: &'static EnvDescriptor,
    model: &ActorCritic,
    norm: &Normalizer,
    seeds: &[u64],
) -> Result<Vec<f64>, EnvError> {
    let mut venv = dycot_envs::vec_env(env, 1, seeds.first().copied().unwrap_or(0))?;
    episodes_in(&mut venv, model, norm, seeds)
}

/// One deterministic episode of the policy per seed in env 0 of `venv`.
fn episodes_in(venv: &mut VecEnv, model: &ActorCritic, norm: &Normalizer, seeds: &[u64]) -> Result<Vec<f64>, EnvError> {
    let d = venv.descriptor();
    let od = d.obs_dim();
    let mut rng = ChaCha8Rng::seed_from_u64(seeds.first().copied().unwrap_or(0));
    episodes(venv, seeds, |obs, act| {
        let mut x = obs.to_vec();
        norm.obs(&mut x);
        let acted = model.act(&DMatrix::from_column_slice(od, 1, &x), true, &mut rng);
        model.env_action(acted.actions.as_slice(), act);
    })
}

/// One episode per seed in env 0 of `venv`, acting with `policy(obs, action)`; each episode's
/// fitness.
fn episodes(
    venv: &mut VecEnv,
    seeds: &[u64],
    mut policy: impl FnMut(&[f32], &mut [f32]),
) -> Result<Vec<f64>, EnvError> {
    let d = venv.descriptor();
    let (od, mut action) = (d.obs_dim(), vec![0f32; d.action_dim()]);
    let mut out = Vec::with_capacity(seeds.len());
    for &seed in seeds {
        venv.reset_env(0, Some(seed))?;
        loop {
            policy(&venv.obs[..od], &mut action);
            venv.step(&action)?;
            if let Some(&(_, fitness)) = venv.finished.first() {
                out.push(fitness);
                break;
            }
        }
    }
    Ok(out)
}

/// True fitness of `episodes` episodes of a uniformly random policy with seeds `seed`, `seed + 1`, …
/// (the baseline a trained policy must beat).
pub fn evaluate_random(env: &'static EnvDescriptor, episodes: usize, seed: u64) -> Result<Vec<f64>, EnvError> {
    let seeds: Vec<u64> = (0..episodes as u64).map(|k| seed.wrapping_add(k)).collect();
    evaluate_random_seeds(env, &seeds)
}

/// [`evaluate_random`] with one episode per seed of `seeds`, in order.
pub fn evaluate_random_seeds(env: &'static EnvDescriptor, seeds: &[u64]) -> Result<Vec<f64>, EnvError> {
    let mut venv = dycot_envs::vec_env(env, 1, seeds.first().copied().unwrap_or(0))?;
    let mut rng = ChaCha8Rng::seed_from_u64(seeds.first().copied().unwrap_or(0) ^ 0xa11ce);
    episodes(&mut venv, seeds, |_, act| env.action.sample(&mut rng, act))
}
