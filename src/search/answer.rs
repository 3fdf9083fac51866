//! Reading an LLM's answer into reward code: the code block of a free-form answer, the
//! formulas of a structured one, and why an answer (or the code it holds) is unusable, in the
//! words the Repair stage reads.

use dycot_engine::{Lang, RewardError};
use dycot_envs::EnvDescriptor;

use super::structured;
use super::{FailureKind, Method, Mode};
use crate::run::{Line, Plan};

/// Why an answer is not a usable reward.
pub(super) struct Failure {
    /// The failure class.
    pub kind: FailureKind,
    /// What is wrong.
    pub message: String,
    /// Where: the snippet lines the failure points at, or the start of the answer.
    pub context: String,
}

/// Reads an answer into a snippet (structured: parsed lines assembled by the host).
pub(super) fn read_answer(
    env: &EnvDescriptor,
    text: &str,
    mode: Mode,
    plan: Option<&Plan>,
    method: Method,
    lang: Lang,
) -> Result<(String, Option<Vec<Line>>), Failure> {
    match mode {
        Mode::Structured => {
            let names: Option<Vec<String>> =
                plan.filter(|_| method == Method::Dycot).map(|p| p.components.iter().map(|c| c.name.clone()).collect());
            let lines = structured::parse_lines(text, env, names.as_deref()).map_err(|e| Failure {
                kind: FailureKind::Grammar,
                message: e.to_string(),
                context: text.lines().take(6).collect::<Vec<_>>().join("\n"),
            })?;
            let code = structured::assemble(&lines, plan.filter(|_| method == Method::Dycot), lang, env)
                .map_err(|e| Failure { kind: FailureKind::Grammar, message: e.to_string(), context: String::new() })?;
            Ok((code, Some(lines)))
        }
        Mode::FreeForm => extract_code(text, lang).map(|c| (c, None)).ok_or_else(|| Failure {
            kind: FailureKind::NoCode,
            message: match lang {
                Lang::Rust => "the answer has no ```rust code block with fn compute_reward".into(),
                Lang::AssemblyScript => "the answer has no ```ts code block with function compute_reward".into(),
            },
            context: text.chars().take(300).collect(),
        }),
    }
}

/// The failure the Repair stage sees: class, message, the snippet line it points at.
pub(super) fn failure_of(e: &RewardError, source: &str) -> Failure {
    let line_of = |l: u32| {
        source.lines().nth(l.saturating_sub(1) as usize).map(|s| format!("line {l}: {}", s.trim())).unwrap_or_default()
    };
    let context = match e {
        RewardError::Rejected { line, .. } => line_of(*line),
        RewardError::Trap { line: Some(l), .. } => line_of(*l),
        RewardError::Compile { diagnostics } => diagnostics
            .iter()
            .filter(|d| d.level == dycot_engine::Level::Error)
            .filter_map(|d| d.line)
            .map(line_of)
            .collect::<Vec<_>>()
            .join("\n"),
        _ => String::new(),
    };
    Failure { kind: FailureKind::of(e), message: e.to_string(), context }
}

/// The code block of a free-form answer in `lang`: a block tagged with the language (```rust;
/// ```ts, ```typescript or ```assemblyscript), then any fenced block, then a bare answer,
/// that defines `compute_reward` (`fn compute_reward` in Rust, `function compute_reward` in
/// AssemblyScript).
pub fn extract_code(text: &str, lang: Lang) -> Option<String> {
    let mut blocks = Vec::new();
    let mut rest = text;
    while let Some(start) = rest.find("```") {
        let after = &rest[start + 3..];
        let (lang, body) = after.split_once('\n').unwrap_or(("", after));
        let Some(end) = body.find("```") else {
            blocks.push((lang.trim().to_string(), body.to_string()));
            break;
        };
        blocks.push((lang.trim().to_string(), body[..end].to_string()));
        rest = &body[end + 3..];
    }
    let (tags, def): (&[&str], &str) = match lang {
        Lang::Rust => (&["rust", "rs"], "fn compute_reward"),
        Lang::AssemblyScript => (&["ts", "typescript", "assemblyscript", "as"], "function compute_reward"),
    };
    let has_fn = |s: &str| s.contains(def);
    blocks
        .iter()
        .find(|(l, b)| tags.contains(&l.to_ascii_lowercase().as_str()) && has_fn(b))
        .or_else(|| blocks.iter().find(|(_, b)| has_fn(b)))
        .map(|(_, b)| b.trim().to_string() + "\n")
        .or_else(|| has_fn(text).then(|| text.trim().to_string() + "\n"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn code_is_extracted_from_fenced_or_bare_answers() {
        let a = "Here:\n```python\nprint(1)\n```\n```rust\nfn compute_reward(t: &Transition, c: &mut Components) -> f32 { 1.0 }\n```\n";
        assert!(extract_code(a, Lang::Rust).unwrap().starts_with("fn compute_reward"));
        assert!(
            extract_code("fn compute_reward(t: &Transition, c: &mut Components) -> f32 { 0.0 }", Lang::Rust).is_some()
        );
        assert!(
            extract_code("```rust\nfn compute_reward(t: &Transition, c: &mut Components) -> f32 { 0.0 }", Lang::Rust)
                .is_some(),
            "unterminated fence"
        );
        assert_eq!(extract_code("I cannot help with that.", Lang::Rust), None);
        let ts = "Here:\n```rust\nfn compute_reward() {}\n```\n```typescript\nfunction compute_reward(t: Transition, c: Components): f32 { return 0.0; }\n```";
        assert!(extract_code(ts, Lang::AssemblyScript).unwrap().starts_with("function compute_reward"));
        assert!(extract_code(ts, Lang::Rust).unwrap().starts_with("fn compute_reward"));
    }
}
