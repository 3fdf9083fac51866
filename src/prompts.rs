//! Prompt templates (`prompts/<method>_<role>.txt`), loaded at run time and filled with
//! `{{NAME}}` values. The environment's values come from its interface descriptor, so prompts
//! describe exactly the accessors the guest prelude provides.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use dycot_envs::EnvDescriptor;

/// Why a prompt could not be produced.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PromptError {
    /// The template file could not be read.
    #[error("prompt template {path}: {detail}")]
    Read {
        /// The file.
        path: String,
        /// The I/O error.
        detail: String,
    },
    /// A placeholder has no value.
    #[error("prompt template {template}: no value for {{{{{name}}}}}")]
    Missing {
        /// Template name.
        template: String,
        /// The placeholder.
        name: String,
    },
}

/// The template directory: `$DYCOT_PROMPTS`, else `prompts/` in this source tree.
pub fn default_dir() -> PathBuf {
    std::env::var_os("DYCOT_PROMPTS").map(PathBuf::from).unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("prompts"))
}

/// A loaded template.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Template {
    /// `<method>_<role>`.
    pub name: String,
    /// The text with `{{NAME}}` placeholders.
    pub text: String,
}

impl Template {
    /// Loads `<dir>/<method>_<role>.txt`.
    pub fn load(dir: &Path, method: &str, role: &str) -> Result<Self, PromptError> {
        let name = format!("{method}_{role}");
        let path = dir.join(format!("{name}.txt"));
        let text = std::fs::read_to_string(&path).map_err(|e| PromptError::Read { path: path.display().to_string(), detail: e.to_string() })?;
        Ok(Template { name, text })
    }

    /// The placeholders the template uses, in order of first appearance.
    pub fn placeholders(&self) -> Vec<String> {
        let mut out = Vec::new();
        let mut rest = self.text.as_str();
        while let Some(start) = rest.find("{{") {
            let after = &rest[start + 2..];
            let Some(end) = after.find("}}") else { break };
            let name = &after[..end];
            if !name.is_empty() && name.chars().all(|c| c.is_ascii_uppercase() || c == '_') && !out.iter().any(|n| n == name) {
                out.push(name.to_string());
            }
            rest = &after[end + 2..];
        }
        out
    }

    /// Fills every placeholder from `values`; a placeholder without a value is an error.
    pub fn render(&self, values: &BTreeMap<&str, String>) -> Result<String, PromptError> {
        let mut text = self.text.clone();
        for name in self.placeholders() {
            let v = values.get(name.as_str()).ok_or_else(|| PromptError::Missing { template: self.name.clone(), name: name.clone() })?;
            text = text.replace(&format!("{{{{{name}}}}}"), v);
        }
        Ok(text)
    }
}

/// The environment's placeholder values: `TASK_DESC`, `SUCCESS`, `FITNESS`, `OBSERVABLES`,
/// `INTERFACE`.
pub fn env_values(d: &EnvDescriptor) -> BTreeMap<&'static str, String> {
    let observables: String = d
        .observation
        .iter()
        .chain(d.quantities)
        .map(|f| format!("- {}: {} ({})\n", f.name, f.meaning, f.unit))
        .collect();
    BTreeMap::from([
        ("TASK_DESC", d.task.to_string()),
        ("SUCCESS", d.success.description.to_string()),
        ("FITNESS", d.fitness.to_string()),
        ("OBSERVABLES", observables),
        ("INTERFACE", dycot_engine::snippet::interface_summary(d)),
    ])
}
