//! Replaying trajectories recorded from the reference implementations (`shared/golden/`).
//!
//! A golden file holds the state right after `reset(seed)` and the recorded steps. Replay
//! restores that state, applies the recorded actions and compares what this crate computes
//! with what was recorded, field by field. `dycot env replay` and the golden tests share this
//! code path.

use serde::Serialize;
use serde_json::Value;

use crate::cartpole::CartPole;
use crate::env::Env;
use crate::spacemining::{self, SpaceMining};

/// Why a golden file could not be replayed.
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    /// The file is not JSON.
    #[error("not a JSON trajectory: {0}")]
    Json(#[from] serde_json::Error),
    /// A required field is missing or has the wrong type.
    #[error("malformed trajectory: {0}")]
    Malformed(String),
    /// No environment here reproduces the file's reference environment.
    #[error("no environment reproduces `{0}` (known: CartPole-v1, SpaceMining)")]
    UnknownEnv(String),
}

/// Largest deviation seen for one recorded field.
#[derive(Debug, Clone, Serialize)]
pub struct FieldDeviation {
    /// Field name, prefixed by the check (`step.state`, `open_loop.obs`, ...).
    pub field: String,
    /// Largest absolute difference over all steps and components.
    pub max_abs: f64,
    /// Step index (0-based) where the largest difference occurred.
    pub at_step: usize,
    /// Allowed deviation.
    pub tolerance: f64,
    /// Whether this field takes part in the verdict.
    pub checked: bool,
    /// `max_abs <= tolerance`.
    pub within: bool,
}

/// The first step where a discrete outcome (termination, mining, ...) disagrees.
#[derive(Debug, Clone, Serialize)]
pub struct BranchMismatch {
    /// Check the mismatch was seen in (`step` or `open_loop`).
    pub check: String,
    /// The discrete field.
    pub field: String,
    /// 0-based step index.
    pub step: usize,
    /// Recorded value.
    pub expected: Value,
    /// Value this crate computed.
    pub got: Value,
}

/// Result of replaying one golden file.
#[derive(Debug, Clone, Serialize)]
pub struct ReplayReport {
    /// Reference environment named in the file.
    pub reference_env: String,
    /// This crate's env id.
    pub env: String,
    /// Steps replayed.
    pub steps: usize,
    /// Largest deviation per field.
    pub fields: Vec<FieldDeviation>,
    /// First disagreement of a discrete outcome per check, if any.
    pub branch_mismatches: Vec<BranchMismatch>,
    /// True when every checked field is within tolerance and no checked branch disagrees.
    pub ok: bool,
}

/// Accumulates deviations for one field.
struct Tracker {
    field: String,
    max_abs: f64,
    at_step: usize,
    tolerance: f64,
    checked: bool,
}

impl Tracker {
    fn new(field: &str, tolerance: f64, checked: bool) -> Self {
        Tracker { field: field.to_string(), max_abs: 0.0, at_step: 0, tolerance, checked }
    }

    fn see(&mut self, step: usize, expected: &[f64], got: &[f64]) {
        for (e, g) in expected.iter().zip(got) {
            let d = (e - g).abs();
            let d = if d.is_nan() { f64::INFINITY } else { d };
            if d > self.max_abs {
                self.max_abs = d;
                self.at_step = step;
            }
        }
    }

    fn finish(self) -> FieldDeviation {
        FieldDeviation {
            within: self.max_abs <= self.tolerance,
            field: self.field,
            max_abs: self.max_abs,
            at_step: self.at_step,
            tolerance: self.tolerance,
            checked: self.checked,
        }
    }
}

fn get<'a>(v: &'a Value, key: &str) -> Result<&'a Value, ReplayError> {
    v.get(key).ok_or_else(|| ReplayError::Malformed(format!("missing `{key}`")))
}

fn floats(v: &Value, what: &str) -> Result<Vec<f64>, ReplayError> {
    v.as_array()
        .ok_or_else(|| ReplayError::Malformed(format!("`{what}` is not an array")))?
        .iter()
        .map(|x| x.as_f64().ok_or_else(|| ReplayError::Malformed(format!("`{what}` holds a non-number"))))
        .collect()
}

fn float4(v: &Value, what: &str) -> Result<[f64; 4], ReplayError> {
    floats(v, what)?.try_into().map_err(|_| ReplayError::Malformed(format!("`{what}` must hold 4 numbers")))
}

/// Replays a golden trajectory given as JSON text.
pub fn replay_str(text: &str) -> Result<ReplayReport, ReplayError> {
    let doc: Value = serde_json::from_str(text)?;
    let env = get(&doc, "env")?.as_str().ok_or_else(|| ReplayError::Malformed("`env` is not a string".into()))?;
    match env {
        "CartPole-v1" => replay_cartpole(&doc),
        "SpaceMining" => replay_spacemining(&doc),
        other => Err(ReplayError::UnknownEnv(other.to_string())),
    }
}

struct CartPoleStep {
    action: f32,
    obs: Vec<f64>,
    state: [f64; 4],
    reward: f64,
    terminated: bool,
}

fn replay_cartpole(doc: &Value) -> Result<ReplayReport, ReplayError> {
    let initial = float4(get(doc, "initial_state")?, "initial_state")?;
    let steps = get(doc, "steps")?
        .as_array()
        .ok_or_else(|| ReplayError::Malformed("`steps` is not an array".into()))?
        .iter()
        .enumerate()
        .map(|(i, s)| {
            let action =
                get(s, "action")?.as_f64().ok_or_else(|| ReplayError::Malformed(format!("steps[{i}].action")))?;
            Ok(CartPoleStep {
                action: action as f32,
                obs: floats(get(s, "obs")?, "obs")?,
                state: float4(get(s, "state")?, "state")?,
                reward: get(s, "reward")?
                    .as_f64()
                    .ok_or_else(|| ReplayError::Malformed(format!("steps[{i}].reward")))?,
                terminated: get(s, "terminated")?
                    .as_bool()
                    .ok_or_else(|| ReplayError::Malformed(format!("steps[{i}].terminated")))?,
            })
        })
        .collect::<Result<Vec<_>, ReplayError>>()?;

    // Step-wise check (the verdict): from each recorded state, the next recorded one.
    let mut state_t = Tracker::new("step.state", 1e-12, true);
    let mut obs_t = Tracker::new("step.obs", 1e-6, true);
    let mut reward_t = Tracker::new("step.reward", 0.0, true);
    // Open-loop check (information: the pendulum amplifies 1-ulp differences over 500 steps).
    let mut ol_state_t = Tracker::new("open_loop.state", 1e-6, false);
    let mut mismatches = Vec::new();

    let (mut obs, mut q) = ([0f32; 4], [0f32; 2]);
    let mut stepwise = CartPole::new();
    let mut open_loop = CartPole::new();
    open_loop.set_state(initial);
    let mut prev = initial;
    let mut ol_diverged = false;
    for (i, s) in steps.iter().enumerate() {
        stepwise.set_state(prev);
        let out = stepwise.step(&[s.action], &mut obs, &mut q);
        state_t.see(i, &s.state, &stepwise.state());
        obs_t.see(i, &s.obs, &obs.map(f64::from));
        reward_t.see(i, &[s.reward], &[out.reward]);
        if out.terminated != s.terminated && !mismatches.iter().any(|m: &BranchMismatch| m.check == "step") {
            mismatches.push(BranchMismatch {
                check: "step".into(),
                field: "terminated".into(),
                step: i,
                expected: s.terminated.into(),
                got: out.terminated.into(),
            });
        }
        let ol = open_loop.step(&[s.action], &mut obs, &mut q);
        ol_state_t.see(i, &s.state, &open_loop.state());
        if ol.terminated != s.terminated && !ol_diverged {
            ol_diverged = true;
            mismatches.push(BranchMismatch {
                check: "open_loop".into(),
                field: "terminated".into(),
                step: i,
                expected: s.terminated.into(),
                got: ol.terminated.into(),
            });
        }
        prev = s.state;
    }

    let fields: Vec<FieldDeviation> = [state_t, obs_t, reward_t, ol_state_t].into_iter().map(Tracker::finish).collect();
    let ok = fields.iter().all(|f| !f.checked || f.within) && !mismatches.iter().any(|m| m.check == "step");
    Ok(ReplayReport {
        reference_env: "CartPole-v1".into(),
        env: "cartpole".into(),
        steps: steps.len(),
        fields,
        branch_mismatches: mismatches,
        ok,
    })
}

fn points(v: &Value, what: &str) -> Result<Vec<[f64; 2]>, ReplayError> {
    v.as_array()
        .ok_or_else(|| ReplayError::Malformed(format!("`{what}` is not an array")))?
        .iter()
        .map(|p| floats(p, what)?.try_into().map_err(|_| ReplayError::Malformed(format!("`{what}` holds a non-pair"))))
        .collect()
}

fn number(v: &Value, key: &str, i: usize) -> Result<f64, ReplayError> {
    get(v, key)?.as_f64().ok_or_else(|| ReplayError::Malformed(format!("steps[{i}].{key} is not a number")))
}

fn flag(v: &Value, key: &str, i: usize) -> Result<bool, ReplayError> {
    get(v, key)?.as_bool().ok_or_else(|| ReplayError::Malformed(format!("steps[{i}].{key} is not a boolean")))
}

/// Restores the recorded post-reset state of a SpaceMining file.
pub fn spacemining_state(initial: &Value) -> Result<spacemining::State, ReplayError> {
    let pair = |key: &str| -> Result<[f64; 2], ReplayError> {
        floats(get(initial, key)?, key)?
            .try_into()
            .map_err(|_| ReplayError::Malformed(format!("`{key}` must hold 2 numbers")))
    };
    let vel = pair("agent_velocity")?;
    let state = spacemining::State {
        position: pair("agent_position")?,
        velocity: [vel[0] as f32, vel[1] as f32],
        energy: get(initial, "agent_energy")?.as_f64().ok_or_else(|| ReplayError::Malformed("agent_energy".into()))?,
        inventory: get(initial, "agent_inventory")?
            .as_f64()
            .ok_or_else(|| ReplayError::Malformed("agent_inventory".into()))?,
        asteroids: points(get(initial, "asteroid_positions")?, "asteroid_positions")?,
        resources: floats(get(initial, "asteroid_resources")?, "asteroid_resources")?,
        obstacles: points(get(initial, "obstacle_positions")?, "obstacle_positions")?,
        obstacle_velocities: points(get(initial, "obstacle_velocities")?, "obstacle_velocities")?,
    };
    if state.asteroids.len() != state.resources.len() || state.obstacles.len() != state.obstacle_velocities.len() {
        return Err(ReplayError::Malformed("asteroid or obstacle arrays differ in length".into()));
    }
    Ok(state)
}

fn replay_spacemining(doc: &Value) -> Result<ReplayReport, ReplayError> {
    let mut env = SpaceMining::new();
    env.set_state(spacemining_state(get(doc, "initial_state")?)?);
    let (mut obs, mut q) = (vec![0f32; 53], vec![0f32; spacemining::DESCRIPTOR.quantity_dim()]);
    env.observe(&mut obs);
    let mut initial_t = Tracker::new("initial_obs", 1e-4, true);
    initial_t.see(
        0,
        &floats(get(doc, "initial_obs")?, "initial_obs")?,
        &obs.iter().map(|v| f64::from(*v)).collect::<Vec<_>>(),
    );
    // Whole episodes, open loop. With numpy's f32 rules followed (see `spacemining`), the
    // observations and energy match exactly; reward and fitness differ only by the f32
    // rounding of their final sums in the reference (~3e-6 and ~3e-5).
    let mut trackers = [
        Tracker::new("obs", 1e-5, true),
        Tracker::new("reward", 1e-5, true),
        Tracker::new("fitness_score", 1e-4, true),
        Tracker::new("agent_energy", 1e-5, true),
        Tracker::new("agent_inventory", 1e-9, true),
        Tracker::new("cumulative_mining_amount", 1e-9, true),
    ];
    let mut mismatches = Vec::new();
    let steps =
        get(doc, "steps")?.as_array().ok_or_else(|| ReplayError::Malformed("`steps` is not an array".into()))?;
    for (i, st) in steps.iter().enumerate() {
        let action = floats(get(st, "action")?, "action")?;
        if action.len() != 3 {
            return Err(ReplayError::Malformed(format!("steps[{i}].action must hold 3 numbers")));
        }
        let a: Vec<f32> = action.iter().map(|v| *v as f32).collect();
        let out = env.step(&a, &mut obs, &mut q);
        let info = *env.last_info();
        let got = |v: f64| [v];
        trackers[0].see(i, &floats(get(st, "obs")?, "obs")?, &obs.iter().map(|v| f64::from(*v)).collect::<Vec<_>>());
        trackers[1].see(i, &[number(st, "reward", i)?], &got(out.reward));
        trackers[2].see(i, &[number(st, "fitness_score", i)?], &got(info.fitness_score));
        trackers[3].see(i, &[number(st, "agent_energy", i)?], &got(env.state().energy));
        trackers[4].see(i, &[number(st, "agent_inventory", i)?], &got(env.state().inventory));
        trackers[5].see(i, &[number(st, "cumulative_mining_amount", i)?], &got(env.cumulative_mined()));
        let branches: [(&str, Value, Value); 4] = [
            ("terminated", flag(st, "terminated", i)?.into(), out.terminated.into()),
            ("truncated", flag(st, "truncated", i)?.into(), out.truncated.into()),
            ("obstacle_collisions", get(st, "obstacle_collisions")?.clone(), info.obstacle_collisions.into()),
            ("collision_count", get(st, "collision_count")?.clone(), env.collision_count().into()),
        ];
        for (field, expected, got) in branches {
            let same = match (expected.as_f64(), got.as_f64()) {
                (Some(e), Some(g)) => e == g,
                _ => expected == got,
            };
            if !same && !mismatches.iter().any(|m: &BranchMismatch| m.field == field) {
                mismatches.push(BranchMismatch {
                    check: "open_loop".into(),
                    field: field.into(),
                    step: i,
                    expected,
                    got,
                });
            }
        }
    }
    let fields: Vec<FieldDeviation> = std::iter::once(initial_t).chain(trackers).map(Tracker::finish).collect();
    let ok = fields.iter().all(|f| !f.checked || f.within) && mismatches.is_empty();
    Ok(ReplayReport {
        reference_env: "SpaceMining".into(),
        env: "spacemining".into(),
        steps: steps.len(),
        fields,
        branch_mismatches: mismatches,
        ok,
    })
}
