//! The model pools per stage (appendix Table 1), which model selection (Algorithm 1) chooses
//! from.

use serde::{Deserialize, Serialize};

use super::Stage;

/// Model pools per stage (appendix Table 1), tags included; the fields are the config's keys.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Pools {
    /// Environment understanding (Think).
    pub think: Vec<String>,
    /// Reward design (Code).
    pub code: Vec<String>,
    /// Error debugging (Repair).
    pub repair: Vec<String>,
    /// Performance analysis (Analysis).
    pub analysis: Vec<String>,
}

impl Default for Pools {
    fn default() -> Self {
        let v = |a: &[&str]| a.iter().map(|s| s.to_string()).collect();
        Pools {
            think: v(&["deepseek-r1:8b", "deepseek-coder:6.7b"]),
            code: v(&["qwen2.5-coder:7b", "codegemma:7b"]),
            repair: v(&["deepseek-coder:6.7b", "qwen2.5:7b"]),
            analysis: v(&["gemma3:4b", "llama3.1:8b"]),
        }
    }
}

impl Pools {
    /// Every pool holding just `model` (the embedded backend's pools).
    pub fn single(model: &str) -> Self {
        let v = vec![model.to_string()];
        Pools { think: v.clone(), code: v.clone(), repair: v.clone(), analysis: v }
    }

    /// The pool of `stage`.
    pub fn of(&self, stage: Stage) -> &[String] {
        match stage {
            Stage::Think => &self.think,
            Stage::Code => &self.code,
            Stage::Repair => &self.repair,
            Stage::Analysis => &self.analysis,
        }
    }
}
