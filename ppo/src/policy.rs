//! The actor-critic of SB3's `MlpPolicy`: separate policy and value MLPs, a categorical head
//! for discrete actions or a diagonal Gaussian with state-independent `log_std` for continuous
//! ones, and the PPO loss with its gradient.

use nalgebra::{DMatrix, DVector};
use rand::Rng;
use rand_distr::StandardNormal;

use super::nn::{Mlp, MlpGrad, Params};

const LN_2PI: f32 = 1.837_877_1;

/// The action head.
#[derive(Debug, Clone, PartialEq)]
pub enum ActionHead {
    /// Categorical over `n` actions.
    Categorical {
        /// Number of actions.
        n: usize,
    },
    /// Diagonal Gaussian; samples are clipped to `[low, high]` for the env only.
    Gaussian {
        /// Lower bounds per dimension.
        low: Vec<f32>,
        /// Upper bounds per dimension.
        high: Vec<f32>,
    },
}

impl ActionHead {
    /// Values per action stored in buffers (1 for a categorical index).
    pub fn action_dim(&self) -> usize {
        match self {
            ActionHead::Categorical { .. } => 1,
            ActionHead::Gaussian { low, .. } => low.len(),
        }
    }

    /// Width of the policy network's output.
    pub fn logits_dim(&self) -> usize {
        match self {
            ActionHead::Categorical { n } => *n,
            ActionHead::Gaussian { low, .. } => low.len(),
        }
    }
}

/// Policy and value networks plus the Gaussian's `log_std`.
#[derive(Debug, Clone, PartialEq)]
pub struct ActorCritic {
    /// Policy network: observation → logits or mean.
    pub pi: Mlp,
    /// Value network: observation → V(s).
    pub vf: Mlp,
    /// State-independent log standard deviation (empty for a categorical head).
    pub log_std: DVector<f32>,
    /// The action head.
    pub head: ActionHead,
}

/// Gradients of an [`ActorCritic`].
#[derive(Debug, Clone, PartialEq)]
pub struct ActorCriticGrad {
    /// Policy network gradients.
    pub pi: MlpGrad,
    /// Value network gradients.
    pub vf: MlpGrad,
    /// `log_std` gradient.
    pub log_std: DVector<f32>,
}

macro_rules! actor_critic_params {
    ($t:ty) => {
        impl Params for $t {
            fn visit(&self, f: &mut dyn FnMut(&[f32])) {
                self.pi.visit(f);
                self.vf.visit(f);
                f(self.log_std.as_slice());
            }
            fn visit_mut(&mut self, f: &mut dyn FnMut(&mut [f32])) {
                self.pi.visit_mut(f);
                self.vf.visit_mut(f);
                f(self.log_std.as_mut_slice());
            }
        }
    };
}
actor_critic_params!(ActorCritic);
actor_critic_params!(ActorCriticGrad);

/// One minibatch for the loss: columns are samples.
#[derive(Debug, Clone)]
pub struct MiniBatch {
    /// Observations, `obs_dim × B`.
    pub obs: DMatrix<f32>,
    /// Raw (unclipped) actions, `action_dim × B`; categorical indices as `f32`.
    pub actions: DMatrix<f32>,
    /// Log-probabilities under the policy that collected the data.
    pub old_log_prob: Vec<f32>,
    /// Value estimates when the data was collected.
    pub old_values: Vec<f32>,
    /// GAE advantages (normalised inside the loss when asked).
    pub advantages: Vec<f32>,
    /// Returns (advantages + values).
    pub returns: Vec<f32>,
}

/// Coefficients of the PPO loss.
#[derive(Debug, Clone, Copy)]
pub struct LossCoefs {
    /// ε of the clipped surrogate.
    pub clip_range: f32,
    /// Clip of the value prediction around the old value; `None` = unclipped.
    pub clip_range_vf: Option<f32>,
    /// Entropy bonus coefficient.
    pub ent_coef: f32,
    /// Value loss coefficient.
    pub vf_coef: f32,
    /// Normalise advantages within the minibatch.
    pub normalize_advantage: bool,
}

/// What one loss evaluation reports (SB3's logged quantities).
#[derive(Debug, Clone, Copy, Default)]
pub struct LossStats {
    /// Total loss.
    pub loss: f32,
    /// Clipped surrogate loss.
    pub policy_loss: f32,
    /// Value loss (MSE, before `vf_coef`).
    pub value_loss: f32,
    /// Mean entropy.
    pub entropy: f32,
    /// SB3's estimate `mean((r - 1) - log r)`.
    pub approx_kl: f32,
    /// Share of samples whose ratio was clipped.
    pub clip_fraction: f32,
}

/// Sampled actions with their log-probabilities and the value estimates.
#[derive(Debug, Clone)]
pub struct Acted {
    /// Raw actions, `action_dim × N` (categorical indices as `f32`).
    pub actions: DMatrix<f32>,
    /// Log-probabilities of the raw actions.
    pub log_prob: Vec<f32>,
    /// V(s) per observation.
    pub values: Vec<f32>,
}

impl ActorCritic {
    /// SB3's initialisation: hidden gain √2, policy head 0.01, value head 1, log_std 0.
    pub fn new(obs_dim: usize, head: ActionHead, hidden: &[usize], rng: &mut impl Rng) -> Self {
        let pi = Mlp::new(obs_dim, hidden, head.logits_dim(), 0.01, rng);
        let vf = Mlp::new(obs_dim, hidden, 1, 1.0, rng);
        let log_std = match &head {
            ActionHead::Categorical { .. } => DVector::zeros(0),
            ActionHead::Gaussian { low, .. } => DVector::zeros(low.len()),
        };
        ActorCritic { pi, vf, log_std, head }
    }

    /// V(s) for each column of `obs`.
    pub fn values(&self, obs: &DMatrix<f32>) -> Vec<f32> {
        self.vf.predict(obs).iter().copied().collect()
    }

    /// Samples (or, if `deterministic`, picks the mode of) an action per column of `obs`.
    pub fn act(&self, obs: &DMatrix<f32>, deterministic: bool, rng: &mut impl Rng) -> Acted {
        let out = self.pi.predict(obs);
        let n = obs.ncols();
        let values = self.values(obs);
        match &self.head {
            ActionHead::Categorical { .. } => {
                let mut actions = DMatrix::zeros(1, n);
                let mut log_prob = Vec::with_capacity(n);
                for (i, col) in out.column_iter().enumerate() {
                    let lse = log_sum_exp(col.as_slice());
                    let a = if deterministic {
                        argmax(col.as_slice())
                    } else {
                        let u: f32 = rng.random();
                        let mut acc = 0.0;
                        let mut pick = col.len() - 1;
                        for (j, l) in col.iter().enumerate() {
                            acc += (l - lse).exp();
                            if u < acc {
                                pick = j;
                                break;
                            }
                        }
                        pick
                    };
                    actions[(0, i)] = a as f32;
                    log_prob.push(col[a] - lse);
                }
                Acted { actions, log_prob, values }
            }
            ActionHead::Gaussian { .. } => {
                let d = out.nrows();
                let std: Vec<f32> = self.log_std.iter().map(|s| s.exp()).collect();
                let mut actions = out.clone();
                let mut log_prob = vec![0.0; n];
                for i in 0..n {
                    for k in 0..d {
                        let z: f32 = if deterministic { 0.0 } else { rng.sample(StandardNormal) };
                        actions[(k, i)] = out[(k, i)] + std[k] * z;
                        log_prob[i] += -0.5 * z * z - self.log_std[k] - 0.5 * LN_2PI;
                    }
                }
                Acted { actions, log_prob, values }
            }
        }
    }

    /// Actions as the env receives them: categorical indices as they are, Gaussian samples
    /// clipped to the bounds.
    pub fn env_action(&self, raw: &[f32], out: &mut [f32]) {
        match &self.head {
            ActionHead::Categorical { .. } => out.copy_from_slice(raw),
            ActionHead::Gaussian { low, high } => {
                for (k, (o, r)) in out.iter_mut().zip(raw).enumerate() {
                    *o = r.clamp(low[k], high[k]);
                }
            }
        }
    }

    /// The PPO loss on `batch` and its gradient with respect to every parameter.
    pub fn loss_and_grad(&self, batch: &MiniBatch, c: &LossCoefs) -> (LossStats, ActorCriticGrad) {
        let b = batch.obs.ncols();
        let bf = b as f32;
        let (out, pi_tape) = self.pi.forward(&batch.obs);
        let (vout, vf_tape) = self.vf.forward(&batch.obs);

        let mut adv = batch.advantages.clone();
        if c.normalize_advantage && b > 1 {
            let mean = adv.iter().sum::<f32>() / bf;
            // torch's std is the unbiased one.
            let var = adv.iter().map(|a| (a - mean) * (a - mean)).sum::<f32>() / (bf - 1.0);
            let std = var.sqrt();
            for a in &mut adv {
                *a = (*a - mean) / (std + 1e-8);
            }
        }

        // Log-probabilities and entropies of the batch's actions under the current policy.
        let mut log_prob = vec![0.0f32; b];
        let mut entropy = vec![0.0f32; b];
        let mut softmax = DMatrix::<f32>::zeros(0, 0);
        let mut z = DMatrix::<f32>::zeros(0, 0);
        match &self.head {
            ActionHead::Categorical { .. } => {
                softmax = out.clone();
                for (i, mut col) in softmax.column_iter_mut().enumerate() {
                    let lse = log_sum_exp(col.as_slice());
                    let a = batch.actions[(0, i)] as usize;
                    log_prob[i] = col[a] - lse;
                    let mut h = 0.0;
                    for v in col.iter_mut() {
                        let lp = *v - lse;
                        *v = lp.exp();
                        h -= *v * lp;
                    }
                    entropy[i] = h;
                }
            }
            ActionHead::Gaussian { .. } => {
                let d = out.nrows();
                let h: f32 = self.log_std.iter().map(|s| 0.5 + 0.5 * LN_2PI + s).sum();
                z = DMatrix::zeros(d, b);
                for i in 0..b {
                    for k in 0..d {
                        let zz = (batch.actions[(k, i)] - out[(k, i)]) / self.log_std[k].exp();
                        z[(k, i)] = zz;
                        log_prob[i] += -0.5 * zz * zz - self.log_std[k] - 0.5 * LN_2PI;
                    }
                    entropy[i] = h;
                }
            }
        }

        // Clipped surrogate: L = -mean(min(A r, A clip(r, 1-ε, 1+ε))).
        let mut stats = LossStats::default();
        let mut g_logp = vec![0.0f32; b];
        for i in 0..b {
            let ratio = (log_prob[i] - batch.old_log_prob[i]).exp();
            let clipped = ratio.clamp(1.0 - c.clip_range, 1.0 + c.clip_range);
            let (s1, s2) = (adv[i] * ratio, adv[i] * clipped);
            stats.policy_loss -= s1.min(s2) / bf;
            let inside = (1.0 - c.clip_range..=1.0 + c.clip_range).contains(&ratio);
            // d min(s1, s2)/d logp: the unclipped branch carries A r; the clipped one only
            // while the ratio is inside the clip range.
            let d = if s1 <= s2 || inside { adv[i] * ratio } else { 0.0 };
            g_logp[i] = -d / bf;
            stats.approx_kl += ((ratio - 1.0) - (log_prob[i] - batch.old_log_prob[i])) / bf;
            stats.clip_fraction += f32::from(u8::from((ratio - 1.0).abs() > c.clip_range)) / bf;
            stats.entropy += entropy[i] / bf;
        }
        let g_entropy = -c.ent_coef / bf;

        // Value loss: vf_coef * mean((R - V)^2), V optionally clipped around the old value.
        let mut dv = DMatrix::<f32>::zeros(1, b);
        for i in 0..b {
            let v = vout[(0, i)];
            let (pred, pass) = match c.clip_range_vf {
                Some(eps) => {
                    let delta = v - batch.old_values[i];
                    let inside = (-eps..=eps).contains(&delta);
                    (batch.old_values[i] + delta.clamp(-eps, eps), inside)
                }
                None => (v, true),
            };
            let err = pred - batch.returns[i];
            stats.value_loss += err * err / bf;
            if pass {
                dv[(0, i)] = c.vf_coef * 2.0 * err / bf;
            }
        }
        stats.loss = stats.policy_loss - c.ent_coef * stats.entropy + c.vf_coef * stats.value_loss;

        // Back through the head to the policy network's output.
        let mut dout = DMatrix::<f32>::zeros(out.nrows(), b);
        let mut g_log_std = DVector::<f32>::zeros(self.log_std.len());
        match &self.head {
            ActionHead::Categorical { .. } => {
                for i in 0..b {
                    let a = batch.actions[(0, i)] as usize;
                    for j in 0..out.nrows() {
                        let p = softmax[(j, i)];
                        let onehot = if j == a { 1.0 } else { 0.0 };
                        // dlogp/dlogit = 1[j=a] - p;  dH/dlogit = -p (log p + H).
                        let dh = if p > 0.0 { -p * (p.ln() + entropy[i]) } else { 0.0 };
                        dout[(j, i)] = g_logp[i] * (onehot - p) + g_entropy * dh;
                    }
                }
            }
            ActionHead::Gaussian { .. } => {
                for i in 0..b {
                    for k in 0..out.nrows() {
                        let std = self.log_std[k].exp();
                        // dlogp/dμ = z/σ;  dlogp/dlogσ = z² - 1;  dH/dlogσ = 1.
                        dout[(k, i)] = g_logp[i] * z[(k, i)] / std;
                        g_log_std[k] += g_logp[i] * (z[(k, i)] * z[(k, i)] - 1.0) + g_entropy;
                    }
                }
            }
        }
        let grad = ActorCriticGrad {
            pi: self.pi.backward(&pi_tape, dout),
            vf: self.vf.backward(&vf_tape, dv),
            log_std: g_log_std,
        };
        (stats, grad)
    }
}

fn log_sum_exp(v: &[f32]) -> f32 {
    let m = v.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    m + v.iter().map(|x| (x - m).exp()).sum::<f32>().ln()
}

fn argmax(v: &[f32]) -> usize {
    let mut best = 0;
    for (i, x) in v.iter().enumerate() {
        if *x > v[best] {
            best = i;
        }
    }
    best
}
