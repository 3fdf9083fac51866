//! One transition as JSON, the form the service's evaluate requests, `dycot fuzz` findings and
//! `--replay` files share, with its limits: lengths from the env descriptor, values finite in
//! `f32`, `env_index` at most [`MAX_ENV_INDEX`]. [`Transition`] is the owned form (a finding's
//! input, a shrunk counterexample); [`parse_request`] reads an evaluate request straight into
//! a [`TransitionBatch`] without one.

mod json;

pub use json::{parse_request, EvalRequest};

use dycot_interface::{EnvDescriptor, TransitionFlags};
use serde::{Deserialize, Serialize};

use crate::abi::{Layout, MAX_ENV_INDEX};
use crate::TransitionBatch;

/// A transition that does not fit its env or is not valid JSON of one: what is wrong, naming
/// the transition and the field, never echoing the input.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{message}")]
pub struct TransitionError {
    message: String,
}

impl TransitionError {
    fn new(message: String) -> Self {
        TransitionError { message }
    }

    pub(crate) fn from_json(e: serde_json::Error) -> Self {
        TransitionError::new(e.to_string())
    }

    /// The same error, said of transition `i`.
    pub fn at(self, i: usize) -> Self {
        TransitionError::new(format!("transition {i}: {}", self.message))
    }
}

/// One transition, in the serve API's transition format.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Transition {
    /// Observation before the step.
    pub obs: Vec<f32>,
    /// Action.
    pub action: Vec<f32>,
    /// Observation after the step.
    pub next_obs: Vec<f32>,
    /// Per-step quantities; omitted, all zero ([`Transition::complete`]).
    #[serde(default)]
    pub quantities: Vec<f32>,
    /// The episode ended by the task's rule.
    #[serde(default)]
    pub terminated: bool,
    /// The episode was cut by the step limit.
    #[serde(default)]
    pub truncated: bool,
    /// First transition of an episode.
    #[serde(default)]
    pub episode_start: bool,
    /// Env slot.
    #[serde(default)]
    pub env_index: usize,
}

impl Transition {
    /// The transition of one record `r` of `layout` (a record of a [`TransitionBatch`]).
    pub fn from_record(layout: &Layout, r: &[f32]) -> Transition {
        let (o, a, n, q) =
            (layout.obs_offset(), layout.action_offset(), layout.next_obs_offset(), layout.quantity_offset());
        Transition {
            env_index: r[0] as usize,
            episode_start: r[1] != 0.0,
            terminated: r[2] != 0.0,
            truncated: r[3] != 0.0,
            obs: r[o..a].to_vec(),
            action: r[a..n].to_vec(),
            next_obs: r[n..q].to_vec(),
            quantities: r[q..layout.stride()].to_vec(),
        }
    }

    /// Appends it to `batch` (which must be of its env's layout: see [`Transition::fits`]).
    pub fn push(&self, batch: &mut TransitionBatch) {
        let flags = TransitionFlags {
            episode_start: self.episode_start,
            terminated: self.terminated,
            truncated: self.truncated,
        };
        batch.push(self.env_index, flags, &self.obs, &self.action, &self.next_obs, &self.quantities);
    }

    /// Gives omitted quantities their default for env `d` (all zero), as an evaluate request
    /// reads them.
    pub fn complete(&mut self, d: &EnvDescriptor) {
        if self.quantities.is_empty() {
            self.quantities.resize(d.quantity_dim(), 0.0);
        }
    }

    /// Whether it fits env `d` (lengths, finite values, env slot bound, an action the env's
    /// space can produce).
    pub fn fits(&self, d: &EnvDescriptor) -> Result<(), TransitionError> {
        let lens = [
            ("obs", self.obs.len(), d.obs_dim()),
            ("action", self.action.len(), d.action_dim()),
            ("next_obs", self.next_obs.len(), d.obs_dim()),
            ("quantities", self.quantities.len(), d.quantity_dim()),
        ];
        for (name, got, want) in lens {
            if got != want {
                return Err(TransitionError::new(format!("`{name}` has {got} values; the env has {want}")));
            }
        }
        if self.values().any(|v| !v.is_finite()) {
            return Err(TransitionError::new("values must be finite".into()));
        }
        if self.env_index > MAX_ENV_INDEX {
            return Err(TransitionError::new(format!("env_index {} is above {MAX_ENV_INDEX}", self.env_index)));
        }
        check_action(d, &self.action).map_err(TransitionError::new)
    }

    /// Its numbers in record order: obs, action, next_obs, quantities.
    pub fn values(&self) -> impl Iterator<Item = &f32> {
        self.obs.iter().chain(&self.action).chain(&self.next_obs).chain(&self.quantities)
    }

    /// Its numbers in record order, to change.
    pub fn values_mut(&mut self) -> impl Iterator<Item = &mut f32> {
        self.obs.iter_mut().chain(&mut self.action).chain(&mut self.next_obs).chain(&mut self.quantities)
    }
}

/// Whether `action` is one env `d`'s action space can produce: a discrete action is one
/// integer index in `0..n` (what `Transition::action().index()` gives the guest). Every path
/// that takes transitions from outside (the service, `reward eval`, replayed findings, Python)
/// checks it, so a guest never sees an index the env has no meaning for.
#[inline]
pub fn check_action(d: &EnvDescriptor, action: &[f32]) -> Result<(), String> {
    if let dycot_interface::ActionSpace::Discrete { n, .. } = &d.action {
        let a = action.first().copied().unwrap_or(f32::NAN);
        if !(a.fract() == 0.0 && a >= 0.0 && (a as usize) < *n) {
            return Err(format!("action {a}: a discrete action is an integer in 0..{n}"));
        }
    }
    Ok(())
}

/// The transitions of an evaluate request (`{"transitions": [...], "session": ...}`) for env
/// `d`, each checked as the service checks it.
pub fn read_request(text: &str, d: &EnvDescriptor) -> Result<Vec<Transition>, TransitionError> {
    let layout = Layout::of(d);
    let req = parse_request(text, d, layout)?;
    Ok(req.batch.words().chunks_exact(layout.stride()).map(|r| Transition::from_record(&layout, r)).collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cartpole() -> EnvDescriptor {
        dycot_envs::cartpole::DESCRIPTOR.clone()
    }

    #[test]
    fn a_request_reads_into_the_transitions_that_push_back_to_the_same_records() {
        let d = cartpole();
        let text = r#"{"transitions": [
            {"obs": [0.1, 0, 0, 0], "action": [1], "next_obs": [0.2, 0, 0, 0], "env_index": 3, "terminated": true},
            {"obs": [0, 0, 0, 0], "action": [0], "next_obs": [0, 0, 0, 0]}]}"#;
        let ts = read_request(text, &d).unwrap();
        assert_eq!(ts.len(), 2);
        assert_eq!((ts[0].env_index, ts[0].terminated, ts[0].obs[0]), (3, true, 0.1));
        let mut b = TransitionBatch::new(Layout::of(&d));
        for t in &ts {
            t.fits(&d).unwrap();
            t.push(&mut b);
        }
        assert_eq!(b.words(), parse_request(text, &d, Layout::of(&d)).unwrap().batch.words());
    }

    #[test]
    fn what_does_not_fit_is_named_not_echoed() {
        let d = cartpole();
        let e = read_request(r#"{"transitions": [{"obs": [1, 2], "action": [0], "next_obs": [0, 0, 0, 0]}]}"#, &d)
            .unwrap_err()
            .to_string();
        assert!(e.contains("transition 0") && e.contains("`obs` has 2 values"), "{e}");
        let far = format!(
            r#"{{"transitions": [{{"obs": [0,0,0,0], "action": [0], "next_obs": [0,0,0,0], "env_index": {}}}]}}"#,
            MAX_ENV_INDEX + 1
        );
        assert!(read_request(&far, &d).unwrap_err().to_string().contains("env_index"));
        let secret = r#"{"transitions": [], "hunter2": 1}"#;
        let e = read_request(secret, &d).unwrap_err().to_string();
        assert!(e.contains("unknown field"), "{e}");
        let mut t = Transition {
            obs: vec![0.0; 4],
            action: vec![0.0],
            next_obs: vec![0.0; 4],
            quantities: vec![0.0; d.quantity_dim()],
            terminated: false,
            truncated: false,
            episode_start: false,
            env_index: MAX_ENV_INDEX + 1,
        };
        assert!(t.fits(&d).unwrap_err().to_string().contains("env_index"));
        t.env_index = 0;
        t.obs[1] = f32::NAN;
        assert!(t.fits(&d).unwrap_err().to_string().contains("finite"));
    }
}
