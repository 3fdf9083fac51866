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

/// The template directory: `$DYCOT_PROMPTS`, else `prompts/` in the current directory or one
/// of its parents (a checkout), else the source tree the binary was built from. Templates
/// missing from the directory fall back to the copies built into the binary.
pub fn default_dir() -> PathBuf {
    if let Some(p) = std::env::var_os("DYCOT_PROMPTS") {
        return PathBuf::from(p);
    }
    let from_cwd = std::env::current_dir()
        .ok()
        .and_then(|d| d.ancestors().map(|a| a.join("prompts")).find(|p| p.join("dycot_think.txt").is_file()));
    from_cwd.unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("prompts"))
}

macro_rules! built_in {
    ($($name:literal),* $(,)?) => { &[$(($name, include_str!(concat!("../prompts/", $name, ".txt")))),*] };
}

/// The templates shipped in `prompts/`, built into the binary as the fallback.
const BUILT_IN: &[(&str, &str)] = built_in![
    "dycot_think",
    "dycot_code",
    "dycot_repair",
    "dycot_analysis",
    "dycot_think_structured",
    "dycot_code_structured",
    "dycot_repair_structured",
    "dycot_analysis_structured",
    "eureka_code",
    "eureka_code_structured",
    "zero_shot_code",
    "zero_shot_code_structured",
    "dycot_code_as",
    "dycot_repair_as",
    "dycot_analysis_as",
    "eureka_code_as",
    "zero_shot_code_as",
];

/// A loaded template.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Template {
    /// `<method>_<role>`.
    pub name: String,
    /// The text with `{{NAME}}` placeholders.
    pub text: String,
}

impl Template {
    /// Loads `<dir>/<method>_<role>.txt`; a file that does not exist falls back to the
    /// built-in copy of that template, if there is one.
    pub fn load(dir: &Path, method: &str, role: &str) -> Result<Self, PromptError> {
        let name = format!("{method}_{role}");
        let path = dir.join(format!("{name}.txt"));
        let text = match std::fs::read_to_string(&path) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => match BUILT_IN.iter().find(|(n, _)| *n == name) {
                Some((_, t)) => t.to_string(),
                None => return Err(PromptError::Read { path: path.display().to_string(), detail: e.to_string() }),
            },
            Err(e) => return Err(PromptError::Read { path: path.display().to_string(), detail: e.to_string() }),
        };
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
            if is_placeholder(name) {
                if !out.iter().any(|n| n == name) {
                    out.push(name.to_string());
                }
                rest = &after[end + 2..];
            } else {
                rest = after;
            }
        }
        out
    }

    /// Fills every placeholder from `values`; a placeholder without a value is an error.
    ///
    /// One pass over the template: a value is copied in as it is and never searched for
    /// placeholders itself, so `{{CURRENT_CODE}}` inside a person's note or an LLM's answer
    /// stays that text instead of pulling in another value (and growing the prompt).
    pub fn render(&self, values: &BTreeMap<&str, String>) -> Result<String, PromptError> {
        let mut out = String::with_capacity(self.text.len());
        let mut rest = self.text.as_str();
        while let Some(start) = rest.find("{{") {
            out.push_str(&rest[..start]);
            let after = &rest[start + 2..];
            match after.find("}}").map(|end| (&after[..end], end)) {
                Some((name, end)) if is_placeholder(name) => {
                    let v = values
                        .get(name)
                        .ok_or_else(|| PromptError::Missing { template: self.name.clone(), name: name.to_string() })?;
                    out.push_str(v);
                    rest = &after[end + 2..];
                }
                _ => {
                    out.push_str("{{");
                    rest = after;
                }
            }
        }
        out.push_str(rest);
        Ok(out)
    }
}

/// Whether `name` (what stands between `{{` and `}}`) names a placeholder: capitals and
/// underscores.
fn is_placeholder(name: &str) -> bool {
    !name.is_empty() && name.chars().all(|c| c.is_ascii_uppercase() || c == '_')
}

/// The environment's placeholder values: `TASK_DESC`, `SUCCESS`, `FITNESS`, `OBSERVABLES`,
/// `INTERFACE`.
///
/// Long observation vectors are listed as blocks of alike fields (`- {torso, leg1_root}_contact_
/// {tx, fz} [27..=104]: …`), so that a prompt grows with what an env's values mean, not with
/// how many there are.
pub fn env_values(d: &EnvDescriptor) -> BTreeMap<&'static str, String> {
    let list = |fields: &[dycot_envs::Field], indexed: bool| -> String {
        dycot_envs::blocks(fields)
            .iter()
            .map(|b| {
                let at = if indexed && b.members.len() > 1 { format!(" {}", b.index_text()) } else { String::new() };
                format!("- {}{at}: {}\n", b.names, b.doc())
            })
            .collect()
    };
    let observables = list(&d.observation, true) + &list(&d.quantities, false);
    BTreeMap::from([
        ("TASK_DESC", d.task.to_string()),
        ("SUCCESS", d.success.description.to_string()),
        ("FITNESS", d.fitness.to_string()),
        ("OBSERVABLES", observables),
        ("INTERFACE", dycot_engine::snippet::interface_summary(d)),
    ])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn values_are_copied_in_and_never_expanded_again() {
        let t = Template { name: "t".into(), text: "a {{NOTE}} b {{CODE}} {{ not one }} {{x}} {{CODE}}".into() };
        assert_eq!(t.placeholders(), ["NOTE", "CODE"]);
        let values =
            BTreeMap::from([("NOTE", "{{CODE}}{{CODE}} {{NOTE}}".to_string()), ("CODE", "fn r()".to_string())]);
        assert_eq!(t.render(&values).unwrap(), "a {{CODE}}{{CODE}} {{NOTE}} b fn r() {{ not one }} {{x}} fn r()");
        let unclosed = Template { name: "u".into(), text: "{{ {{CODE}} {{CODE".into() };
        assert_eq!(unclosed.render(&values).unwrap(), "{{ fn r() {{CODE");
        let missing = Template { name: "m".into(), text: "{{GONE}}".into() };
        assert!(matches!(missing.render(&values), Err(PromptError::Missing { .. })));
    }
}
