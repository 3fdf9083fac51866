//! The rollout buffer: one rollout of `T` steps × `N` envs, then GAE(λ) over it.
//!
//! Storage is step-major (`index = t * N + env`), as SB3's `RolloutBuffer` keeps it, so a
//! step's values for all envs are one contiguous slice.

use nalgebra::DMatrix;

use super::policy::MiniBatch;
use super::Normalizer;

/// Observations, actions and what the policy said about them, for one rollout.
pub struct RolloutBuffer {
    n_envs: usize,
    obs_dim: usize,
    act_dim: usize,
    /// Steps stored so far (at most the capacity given to [`RolloutBuffer::new`]).
    len: usize,
    observations: Vec<f32>,
    actions: Vec<f32>,
    log_probs: Vec<f32>,
    values: Vec<f32>,
    rewards: Vec<f32>,
    /// 1 where the observation is the first of an episode.
    episode_starts: Vec<f32>,
    advantages: Vec<f32>,
    returns: Vec<f32>,
}

impl RolloutBuffer {
    /// A buffer for `t_max` steps of `n_envs` envs.
    pub fn new(t_max: usize, n_envs: usize, obs_dim: usize, act_dim: usize) -> Self {
        let per_step = |d: usize| vec![0f32; t_max * n_envs * d];
        RolloutBuffer {
            n_envs,
            obs_dim,
            act_dim,
            len: 0,
            observations: per_step(obs_dim),
            actions: per_step(act_dim),
            log_probs: per_step(1),
            values: per_step(1),
            rewards: per_step(1),
            episode_starts: per_step(1),
            advantages: per_step(1),
            returns: per_step(1),
        }
    }

    /// Steps stored.
    pub fn len(&self) -> usize {
        self.len
    }

    /// Forgets the stored steps (the next rollout overwrites them).
    pub fn reset(&mut self) {
        self.len = 0;
    }

    /// Starts step `t` (= [`Self::len`]): stores the envs' observations, updating the
    /// running observation statistics from the raw values and then normalising them, and the
    /// episode-start flags. Returns the normalised observations (`N × obs_dim`, the policy's
    /// input).
    pub fn begin_step(&mut self, raw_obs: &[f32], episode_starts: &[f32], norm: &mut Normalizer) -> &[f32] {
        let (t, n, od) = (self.len, self.n_envs, self.obs_dim);
        let obs = &mut self.observations[t * n * od..(t + 1) * n * od];
        obs.copy_from_slice(raw_obs);
        if let Some(s) = norm.obs.as_mut() {
            s.update(obs);
        }
        norm.obs(obs);
        self.episode_starts[t * n..(t + 1) * n].copy_from_slice(episode_starts);
        self.len += 1;
        obs
    }

    /// Stores what the policy did at the current step: the raw (unclipped) actions, their
    /// log-probabilities and the value estimates.
    pub fn record_policy(&mut self, actions: &[f32], log_probs: &[f32], values: &[f32]) {
        let (t, n, ad) = (self.len - 1, self.n_envs, self.act_dim);
        self.actions[t * n * ad..(t + 1) * n * ad].copy_from_slice(actions);
        self.log_probs[t * n..(t + 1) * n].copy_from_slice(log_probs);
        self.values[t * n..(t + 1) * n].copy_from_slice(values);
    }

    /// Stores the (normalised, bootstrapped) reward of env `i` at the current step.
    pub fn set_reward(&mut self, i: usize, reward: f32) {
        self.rewards[(self.len - 1) * self.n_envs + i] = reward;
    }

    /// GAE(λ) advantages and returns, bootstrapping from `last_values` of the observations
    /// after the last step unless those start a new episode (`last_episode_starts`).
    pub fn compute_returns_and_advantage(
        &mut self,
        last_values: &[f32],
        last_episode_starts: &[f32],
        gamma: f32,
        gae_lambda: f32,
    ) {
        let (n, t_len) = (self.n_envs, self.len);
        for i in 0..n {
            let mut last_gae = 0f32;
            for t in (0..t_len).rev() {
                let (next_non_terminal, next_value) = if t == t_len - 1 {
                    (1.0 - last_episode_starts[i], last_values[i])
                } else {
                    (1.0 - self.episode_starts[(t + 1) * n + i], self.values[(t + 1) * n + i])
                };
                let delta = self.rewards[t * n + i] + gamma * next_value * next_non_terminal - self.values[t * n + i];
                last_gae = delta + gamma * gae_lambda * next_non_terminal * last_gae;
                self.advantages[t * n + i] = last_gae;
                self.returns[t * n + i] = last_gae + self.values[t * n + i];
            }
        }
    }

    /// Transitions stored (`len × N`).
    pub fn transitions(&self) -> usize {
        self.len * self.n_envs
    }

    /// The value estimates and the GAE returns of the stored transitions.
    pub fn values_and_returns(&self) -> (&[f32], &[f32]) {
        let t = self.transitions();
        (&self.values[..t], &self.returns[..t])
    }

    /// The minibatch of the stored transitions at `idx` (each `< transitions()`).
    pub fn minibatch(&self, idx: &[usize]) -> MiniBatch {
        let (od, ad, b) = (self.obs_dim, self.act_dim, idx.len());
        let mut obs = DMatrix::zeros(od, b);
        let mut actions = DMatrix::zeros(ad, b);
        for (c, &k) in idx.iter().enumerate() {
            obs.column_mut(c).copy_from_slice(&self.observations[k * od..(k + 1) * od]);
            actions.column_mut(c).copy_from_slice(&self.actions[k * ad..(k + 1) * ad]);
        }
        let pick = |v: &[f32]| idx.iter().map(|&k| v[k]).collect::<Vec<_>>();
        MiniBatch {
            obs,
            actions,
            old_log_prob: pick(&self.log_probs),
            old_values: pick(&self.values),
            advantages: pick(&self.advantages),
            returns: pick(&self.returns),
        }
    }
}
