//! What a training reports as it goes, under the names Stable-Baselines3's logger gives the
//! same quantities (`rollout/ep_rew_mean`, `train/approx_kl`, …), so the curves a user opens
//! in TensorBoard read like an SB3 run's.

use std::collections::VecDeque;

use serde::{Deserialize, Serialize};

use crate::policy::LossStats;
use crate::EvalPoint;

/// Training episodes the `rollout/*` means are taken over (SB3's `stats_window_size`).
pub const EPISODE_WINDOW: usize = 100;

/// JSON's `null` (how serde_json writes NaN and the infinities) read back as NaN: a diverged
/// update's record, or a training that could not run, still reads.
pub fn null_is_nan<'de, D: serde::Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
}

/// The logger's record after one PPO update: means over the update's minibatches, as SB3's
/// `PPO.train` logs them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct UpdateLog {
    /// Environment steps so far.
    pub steps: u64,
    /// Updates so far.
    pub n_updates: u64,
    /// Mean return of the last [`EPISODE_WINDOW`] finished training episodes, under the
    /// reward being trained on (`None` before the first episode ends).
    pub ep_rew_mean: Option<f64>,
    /// Mean length of the same episodes.
    pub ep_len_mean: Option<f64>,
    /// Mean of SB3's `mean((r - 1) - log r)` over the minibatches.
    #[serde(deserialize_with = "null_is_nan")]
    pub approx_kl: f64,
    /// Mean share of samples whose ratio was clipped.
    #[serde(deserialize_with = "null_is_nan")]
    pub clip_fraction: f64,
    /// Minus the mean entropy (SB3's sign).
    #[serde(deserialize_with = "null_is_nan")]
    pub entropy_loss: f64,
    /// Mean clipped surrogate loss.
    #[serde(deserialize_with = "null_is_nan")]
    pub policy_gradient_loss: f64,
    /// Mean value loss (before `vf_coef`).
    #[serde(deserialize_with = "null_is_nan")]
    pub value_loss: f64,
    /// Mean total loss.
    #[serde(deserialize_with = "null_is_nan")]
    pub loss: f64,
    /// `1 - Var(returns - values) / Var(returns)` over the rollout (NaN when the returns do not
    /// vary).
    #[serde(deserialize_with = "null_is_nan")]
    pub explained_variance: f64,
    /// The learning rate of this update.
    #[serde(deserialize_with = "null_is_nan")]
    pub learning_rate: f64,
    /// ε of the clipped surrogate.
    #[serde(deserialize_with = "null_is_nan")]
    pub clip_range: f64,
    /// Environment steps per second since training started.
    #[serde(deserialize_with = "null_is_nan")]
    pub fps: f64,
}

impl UpdateLog {
    /// `(tag, value)` under SB3's names; `rollout/*` only once an episode has finished.
    pub fn scalars(&self) -> Vec<(&'static str, f64)> {
        let mut out = Vec::with_capacity(13);
        if let Some(r) = self.ep_rew_mean {
            out.push(("rollout/ep_rew_mean", r));
        }
        if let Some(l) = self.ep_len_mean {
            out.push(("rollout/ep_len_mean", l));
        }
        out.extend([
            ("train/approx_kl", self.approx_kl),
            ("train/clip_fraction", self.clip_fraction),
            ("train/entropy_loss", self.entropy_loss),
            ("train/policy_gradient_loss", self.policy_gradient_loss),
            ("train/value_loss", self.value_loss),
            ("train/loss", self.loss),
            ("train/explained_variance", self.explained_variance),
            ("train/learning_rate", self.learning_rate),
            ("train/clip_range", self.clip_range),
            ("train/n_updates", self.n_updates as f64),
            ("time/fps", self.fps),
        ]);
        out
    }
}

impl EvalPoint {
    /// `(tag, value)` of an evaluation: `eval/mean_reward` is the mean true fitness (SB3's
    /// `EvalCallback` logs the env's own return there), `eval/success_rate`, and each reward
    /// component's mean per-step value since the last checkpoint as `reward/<name>`.
    pub fn scalars(&self) -> Vec<(String, f64)> {
        let mut out = vec![
            ("eval/mean_reward".to_string(), self.fitness_mean),
            ("eval/std_reward".to_string(), self.fitness_std),
            ("eval/success_rate".to_string(), self.success_rate),
        ];
        if let Some(r) = self.shaped_return {
            out.push(("eval/shaped_return".to_string(), r));
        }
        out.extend(self.components.iter().map(|(name, v)| (format!("reward/{name}"), *v)));
        out
    }
}

/// The last [`EPISODE_WINDOW`] finished training episodes.
#[derive(Debug, Default)]
pub(crate) struct EpisodeWindow {
    episodes: VecDeque<(f64, u64)>,
}

impl EpisodeWindow {
    pub fn push(&mut self, shaped_return: f64, length: u64) {
        if self.episodes.len() == EPISODE_WINDOW {
            self.episodes.pop_front();
        }
        self.episodes.push_back((shaped_return, length));
    }

    /// Mean return and mean length, once an episode has finished.
    pub fn means(&self) -> (Option<f64>, Option<f64>) {
        if self.episodes.is_empty() {
            return (None, None);
        }
        let n = self.episodes.len() as f64;
        let r = self.episodes.iter().map(|e| e.0).sum::<f64>() / n;
        let l = self.episodes.iter().map(|e| e.1 as f64).sum::<f64>() / n;
        (Some(r), Some(l))
    }
}

/// Sums of one update's minibatch statistics.
#[derive(Debug, Default)]
pub(crate) struct LossMeans {
    sum: [f64; 6],
    n: u64,
}

impl LossMeans {
    pub fn add(&mut self, s: &LossStats) {
        let v = [s.approx_kl, s.clip_fraction, -s.entropy, s.policy_loss, s.value_loss, s.loss];
        for (acc, x) in self.sum.iter_mut().zip(v) {
            *acc += f64::from(x);
        }
        self.n += 1;
    }

    /// `[approx_kl, clip_fraction, entropy_loss, policy_gradient_loss, value_loss, loss]`.
    pub fn means(&self) -> [f64; 6] {
        let n = self.n.max(1) as f64;
        self.sum.map(|s| s / n)
    }
}

/// `1 - Var(y - ŷ) / Var(y)`; NaN when `y` does not vary (as SB3's `explained_variance`).
pub(crate) fn explained_variance(predicted: &[f32], actual: &[f32]) -> f64 {
    let var = |v: &mut dyn Iterator<Item = f64>| {
        let xs: Vec<f64> = v.collect();
        let n = xs.len().max(1) as f64;
        let mean = xs.iter().sum::<f64>() / n;
        xs.iter().map(|x| (x - mean) * (x - mean)).sum::<f64>() / n
    };
    let var_y = var(&mut actual.iter().map(|y| f64::from(*y)));
    if var_y == 0.0 {
        return f64::NAN;
    }
    let var_diff = var(&mut actual.iter().zip(predicted).map(|(y, p)| f64::from(*y) - f64::from(*p)));
    1.0 - var_diff / var_y
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn explained_variance_as_sb3_defines_it() {
        assert_eq!(explained_variance(&[1.0, 2.0, 3.0], &[1.0, 2.0, 3.0]), 1.0);
        assert!(explained_variance(&[0.0; 3], &[2.0; 3]).is_nan());
        // Predicting the mean explains nothing.
        assert!(explained_variance(&[2.0; 3], &[1.0, 2.0, 3.0]).abs() < 1e-12);
    }

    #[test]
    fn the_episode_window_keeps_the_last_hundred() {
        let mut w = EpisodeWindow::default();
        assert_eq!(w.means(), (None, None));
        for i in 0..150 {
            w.push(i as f64, 10);
        }
        // Episodes 50..150.
        assert_eq!(w.means(), (Some(99.5), Some(10.0)));
    }
}
