//! Interface descriptors: the one source of truth about what an environment exposes.
//!
//! A descriptor names every observation index, every action dimension and every per-step
//! quantity a reward function may read, with its meaning and units. The guest accessors, the
//! prompts and `dycot env describe` are all generated from it.

use serde::Serialize;

/// One named value a reward function may read: an observation entry, an action dimension or
/// a per-step quantity.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Field {
    /// Identifier used for the guest accessor (`snake_case`, a valid Rust and AssemblyScript
    /// method name).
    pub name: &'static str,
    /// What the value means, written for a reader who has never seen the environment.
    pub meaning: &'static str,
    /// Units, or "-" when dimensionless.
    pub unit: &'static str,
    /// Documented range `[low, high]`; `None` where unbounded.
    pub range: Option<(f64, f64)>,
}

impl Field {
    /// A field with a documented range.
    pub const fn bounded(name: &'static str, meaning: &'static str, unit: &'static str, low: f64, high: f64) -> Self {
        Field { name, meaning, unit, range: Some((low, high)) }
    }

    /// A field without a documented range.
    pub const fn unbounded(name: &'static str, meaning: &'static str, unit: &'static str) -> Self {
        Field { name, meaning, unit, range: None }
    }
}

/// The action layout of an environment.
#[derive(Debug, Clone, Copy, Serialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum ActionSpace {
    /// One integer action in `0..n`, passed to the env (and to reward code) as a single `f32`.
    Discrete {
        /// Number of actions.
        n: usize,
        /// Meaning of each action index.
        meanings: &'static [&'static str],
    },
    /// A box of continuous actions, one named field per dimension.
    Continuous {
        /// The dimensions in order; each `range` holds the bounds.
        dims: &'static [Field],
    },
}

impl ActionSpace {
    /// Number of `f32` values one action occupies.
    pub fn dim(&self) -> usize {
        match self {
            ActionSpace::Discrete { .. } => 1,
            ActionSpace::Continuous { dims } => dims.len(),
        }
    }
}

/// When an episode counts as a success (for the paper's success rate).
#[derive(Debug, Clone, Copy, Serialize)]
pub struct SuccessCriterion {
    /// The criterion in words.
    pub description: &'static str,
    /// An episode succeeds when its fitness is at least this.
    pub fitness_threshold: f64,
}

/// Everything reward code, prompts and tools need to know about one environment.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct EnvDescriptor {
    /// Short identifier used on the command line (`cartpole`).
    pub id: &'static str,
    /// The reference environment this one reproduces (`CartPole-v1`).
    pub reference: &'static str,
    /// Natural-language task description for an LLM that has never seen the environment.
    pub task: &'static str,
    /// Observation entries in index order.
    pub observation: &'static [Field],
    /// Action layout.
    pub action: ActionSpace,
    /// Named per-step quantities computed by the env during `step`, in order.
    pub quantities: &'static [Field],
    /// Episodes are truncated after this many steps.
    pub max_episode_steps: u32,
    /// How the task's true fitness of an episode is measured.
    pub fitness: &'static str,
    /// The success criterion.
    pub success: SuccessCriterion,
    /// The env's built-in ("human") reward, in words.
    pub builtin_reward: &'static str,
}

impl EnvDescriptor {
    /// Number of observation values.
    pub fn obs_dim(&self) -> usize {
        self.observation.len()
    }

    /// Number of `f32` values per action.
    pub fn action_dim(&self) -> usize {
        self.action.dim()
    }

    /// Number of per-step quantities.
    pub fn quantity_dim(&self) -> usize {
        self.quantities.len()
    }

    /// The descriptor as pretty JSON (what `dycot env describe` prints).
    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).expect("descriptor serialises")
    }

    /// A canonical string of everything that determines the guest memory layout; modules
    /// compiled for one layout are refused by another.
    pub fn layout_signature(&self) -> String {
        let names = |fs: &[Field]| fs.iter().map(|f| f.name).collect::<Vec<_>>().join(",");
        let action = match self.action {
            ActionSpace::Discrete { n, .. } => format!("discrete{n}"),
            ActionSpace::Continuous { dims } => format!("box[{}]", names(dims)),
        };
        format!("{}|obs[{}]|act:{}|q[{}]", self.id, names(self.observation), action, names(self.quantities))
    }

    /// Every accessor name the guest SDK generates for this env, with its kind; used to check
    /// that names are valid and unique.
    pub fn accessor_names(&self) -> Vec<&'static str> {
        let mut v: Vec<&'static str> = self.observation.iter().map(|f| f.name).collect();
        v.extend(self.quantities.iter().map(|f| f.name));
        v
    }
}
