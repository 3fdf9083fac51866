//! The structured plan: what Think (or Analysis) says a reward's components are, and the
//! expressions the Code stage writes for them.

use serde::{Deserialize, Serialize};

/// Whether a component rewards or penalises its value.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Intent {
    /// Added with weight +w.
    Encourage,
    /// Added with weight −w.
    Discourage,
}

/// How the host maps a component's expression value `e` before weighting.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Normalization {
    /// `e` as is.
    None,
    /// `tanh(e)`.
    Tanh,
    /// `1 − e^(−|e|)`: a saturating magnitude in [0, 1).
    Exp,
    /// `clamp(e, −1, 1)`.
    Clamp,
}

/// One planned reward component.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ComponentPlan {
    /// Identifier-safe name (lowercase, digits, `_`).
    pub name: String,
    /// Accessor names it should use.
    pub observables: Vec<String>,
    /// Reward or penalty.
    pub intent: Intent,
    /// Mapping applied by the host.
    pub normalization: Normalization,
    /// Weight wᵢ ≥ 0 (the sign comes from the intent).
    pub weight: f64,
    /// What the component is for, in the model's words.
    #[serde(default)]
    pub why: String,
}

impl ComponentPlan {
    /// The weight the host assembles with: |w| capped at 10 (1 where it is not finite).
    pub fn weight_used(&self) -> f64 {
        let w = self.weight.abs().min(10.0);
        if w.is_finite() {
            w
        } else {
            1.0
        }
    }

    /// [`Self::weight_used`] with the intent's sign.
    pub fn signed_weight(&self) -> f64 {
        match self.intent {
            Intent::Encourage => self.weight_used(),
            Intent::Discourage => -self.weight_used(),
        }
    }
}

/// The structured output of Think (or Analysis): the objective and the components.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Plan {
    /// The objective, in the model's words (Analysis: its reasoning).
    pub objective: String,
    /// 1 to [`MAX_COMPONENTS`](crate::search::structured::MAX_COMPONENTS) components with distinct names.
    pub components: Vec<ComponentPlan>,
}

/// One component's expression, parsed and rendered as Rust.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Line {
    /// Component name.
    pub name: String,
    /// The expression as the model wrote it (whitespace normalised).
    pub expr: String,
    /// The checked Rust expression (literals typed `f32`, accessors as the prelude defines them).
    pub rust: String,
}

/// What the host's sign search changed in a structured candidate: the components whose
/// intent it reversed because the reversed reward ranks the alignment's episodes closer to the
/// env's fitness.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SignFlip {
    /// The components whose intent was reversed.
    pub flipped: Vec<String>,
    /// Kendall τ-b of the reward as the model wrote it.
    pub tau_before: f64,
    /// Kendall τ-b of the reward with those intents reversed.
    pub tau_after: f64,
}
