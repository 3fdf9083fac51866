//! `dycot reward check`: the command's input (the snippet file, the env id or descriptor
//! file) with typed errors, and the [smoke check](dycot_ppo::smoke)'s report for a person.

use dycot_engine::{RewardError, Sandbox, Snippet};
use dycot_envs::EnvDescriptor;
use serde::Serialize;

use dycot_interface::text::escape_controls;
use dycot_ppo::smoke::{default_sandbox, probe_feeds, CheckReport};

/// Why `dycot reward check` could not start: the snippet file, the env id or the sandbox.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error, Serialize)]
#[error("{message}")]
pub struct InputError {
    /// `io` (the file cannot be read), `invalid_input` (not UTF-8 text, an unknown language or
    /// env), or the [`RewardError::kind`] of a sandbox that cannot start.
    pub kind: &'static str,
    /// What is wrong, for a person.
    pub message: String,
}

impl InputError {
    fn invalid(message: String) -> Self {
        InputError { kind: "invalid_input", message }
    }

    /// The JSON object `reward check --json` prints for it: `ok: false` and `error` with
    /// `kind` and `message`, as for a failed check.
    pub fn to_json(&self, env: &str) -> serde_json::Value {
        serde_json::json!({ "ok": false, "env": env, "error": self })
    }
}

/// The built-in env with id `id` (what `train` and `run` need: an env to step).
pub fn env_descriptor(id: &str) -> Result<&'static EnvDescriptor, InputError> {
    dycot_envs::descriptor(id).ok_or_else(|| {
        let hint = if is_descriptor_path(id) {
            " (a descriptor file describes an interface; training needs a built-in env)"
        } else {
            ""
        };
        InputError::invalid(format!(
            "unknown env `{}`; known: {}{hint}",
            dycot_envs::shown_id(id),
            dycot_envs::ids().join(", ")
        ))
    })
}

/// The env `--env id` (with `--descriptor FILE` for a gymnasium env `gym:<id>`, which is
/// registered for this process, and `--step-timeout` seconds for its worker) names: what
/// `train` and `fuzz` step.
pub fn env_or_gym(
    id: &str,
    descriptor: Option<&std::path::Path>,
    step_timeout: Option<f64>,
) -> Result<&'static EnvDescriptor, InputError> {
    if !crate::gym::is_gym(id) {
        if descriptor.is_some() {
            return Err(InputError::invalid(format!(
                "--descriptor is for a gymnasium env (`--env gym:<id>`); `{}` is built in",
                dycot_envs::shown_id(id)
            )));
        }
        return env_descriptor(id);
    }
    let mut settings = crate::gym::GymSettings { descriptor: descriptor.map(Into::into), ..Default::default() };
    if let Some(t) = step_timeout {
        settings.step_timeout_seconds = t;
    }
    settings.load(id).map_err(|e| match e {
        crate::gym::GymSetupError::Descriptor { error: dycot_envs::SpecError::Io { .. }, .. } => {
            InputError { kind: "io", message: e.to_string() }
        }
        e => InputError::invalid(e.to_string()),
    })
}

/// Whether an `--env` argument names a descriptor file rather than an env id.
fn is_descriptor_path(arg: &str) -> bool {
    arg.ends_with(".json") || arg.contains(std::path::MAIN_SEPARATOR)
}

/// The interface `arg` names: a built-in env id, or a descriptor JSON file (a path ending in
/// `.json`) for an env described at run time, read and validated as untrusted input. A
/// descriptor read from a file lives as long as the process (commands read one).
pub fn interface(arg: &str) -> Result<&'static EnvDescriptor, InputError> {
    if !is_descriptor_path(arg) {
        return env_descriptor(arg);
    }
    match EnvDescriptor::load(std::path::Path::new(arg)) {
        Ok(d) => Ok(dycot_envs::built_in(&d).unwrap_or_else(|| Box::leak(Box::new(d)))),
        Err(e @ dycot_envs::SpecError::Io { .. }) => Err(InputError { kind: "io", message: e.to_string() }),
        Err(e) => Err(InputError::invalid(e.to_string())),
    }
}

/// Reads a snippet file; the language is `lang`, else taken from the extension (`.rs`,
/// `.ts`/`.as`). The file is read as bytes: text that is not UTF-8 is an `invalid_input`
/// error naming the first bad byte's line.
pub fn read_snippet(file: &std::path::Path, lang: Option<dycot_engine::Lang>) -> Result<Snippet, InputError> {
    let lang = match lang {
        Some(l) => l,
        None => {
            let ext = file.extension().and_then(|e| e.to_str()).unwrap_or("");
            dycot_engine::Lang::from_extension(ext).ok_or_else(|| {
                InputError::invalid(format!(
                    "cannot tell the language of {} from its extension; pass --lang rust|as",
                    file.display()
                ))
            })?
        }
    };
    // Snippets over the compiler's bound are refused there with a precise error; reading
    // stops well before anything could exhaust memory.
    let cap = 4 * dycot_engine::compile::MAX_SNIPPET_BYTES as u64;
    let bytes = dycot_interface::files::read_file(file, cap)
        .map_err(|e| InputError { kind: "io", message: format!("cannot read {}: {e}", file.display()) })?;
    let source = String::from_utf8(bytes).map_err(|e| {
        let at = e.utf8_error().valid_up_to();
        let bytes = e.as_bytes();
        let line = bytes[..at].iter().filter(|b| **b == b'\n').count() + 1;
        InputError::invalid(format!(
            "{} is not UTF-8 text: byte {:#04x} at line {line} (offset {at}); reward snippets must be UTF-8",
            file.display(),
            bytes[at]
        ))
    })?;
    Ok(Snippet { lang, source })
}

/// Everything `reward check` needs before it runs: the env, the snippet and a sandbox.
pub fn prepare(
    file: &std::path::Path,
    lang: Option<dycot_engine::Lang>,
    env: &str,
) -> Result<(&'static EnvDescriptor, Snippet, Sandbox), InputError> {
    let d = interface(env)?;
    let snippet = read_snippet(file, lang)?;
    let sandbox = default_sandbox()
        .map_err(|e| InputError { kind: e.kind().as_str(), message: format!("cannot start the sandbox: {e}") })?;
    Ok((d, snippet, sandbox))
}

/// Largest transitions file `dycot reward eval` reads.
pub const MAX_TRANSITIONS_BYTES: u64 = 64 << 20;

/// `dycot reward eval`: compiles `snippet`, reads the transitions file (the service's evaluate
/// body) and evaluates it in one fresh instance. Returns the JSON to print, `ok: true` with
/// `rewards`, `components` (name to column) and `fuel`, or `ok: false` with `error` (the
/// engine's error object; `transition` where known), and whether it succeeded.
pub fn evaluate_file(
    compiler: &dycot_engine::Compiler,
    sandbox: &Sandbox,
    snippet: &Snippet,
    d: &EnvDescriptor,
    transitions: &std::path::Path,
) -> (serde_json::Value, bool) {
    let fail = |error: serde_json::Value| (serde_json::json!({"ok": false, "env": d.id, "error": error}), false);
    let input = |message: String| fail(serde_json::json!({"kind": "invalid_input", "message": message}));
    let module = match compiler.compile(snippet, d).and_then(|c| sandbox.load(&c, d)) {
        Ok(m) => m,
        Err(e) => return fail(e.to_json()),
    };
    let bytes = match dycot_interface::files::read_file(transitions, MAX_TRANSITIONS_BYTES) {
        Ok(b) => b,
        Err(e) => return input(format!("cannot read {}: {e}", transitions.display())),
    };
    let Ok(text) = std::str::from_utf8(&bytes) else {
        return input(format!("{} is not UTF-8 text", transitions.display()));
    };
    let batch = match dycot_engine::transition::parse_request(text, d, module.layout()) {
        Ok(r) => r.batch,
        Err(e) => return input(format!("{}: {e}", transitions.display())),
    };
    let mut inst = match module.instantiate() {
        Ok(i) => i,
        Err(e) => return fail(e.to_json()),
    };
    match inst.evaluate(&batch) {
        Ok(out) => {
            let rewards: Vec<f32> = out.rewards().collect();
            let mut components = serde_json::Map::new();
            for (k, name) in module.components().iter().enumerate() {
                let column: Vec<f32> = (0..out.len()).map(|i| out.components(i)[k]).collect();
                components.insert(name.clone(), column.into());
            }
            let fuel = inst.last_fuel();
            (
                serde_json::json!({"ok": true, "env": d.id, "rewards": rewards, "components": components, "fuel": fuel}),
                true,
            )
        }
        Err(e) => {
            let mut error = e.to_json();
            if let Some(i) = module.failing_transition(&e, &batch) {
                error["transition"] = i.into();
            }
            fail(error)
        }
    }
}

/// A failure as a person reads it: one line (control characters and newlines escaped),
/// except the compiler's and the toolchain's own multi-line reports.
pub fn show(e: &RewardError) -> String {
    escape_controls(&e.to_string(), matches!(e, RewardError::Compile { .. } | RewardError::Toolchain { .. }))
}

/// Prints the report for a person.
pub fn render(report: &CheckReport) -> String {
    let mut s = String::new();
    let status = if report.ok { "OK: the reward is usable" } else { "FAILED: the reward is not usable" };
    s.push_str(&format!("{status} (env {}, {})\n", report.env, report.lang));
    if let Some(h) = &report.wasm_hash {
        let how = if report.cache_hit {
            "cache hit".to_string()
        } else {
            format!("compiled in {:.2} s", report.compile_seconds)
        };
        s.push_str(&format!("module {} ({how})\n", &h[..16]));
    }
    if !report.outputs.is_empty() && report.outputs[0].count() > 0 {
        s.push_str(&format!("{:<24} {:>12} {:>12} {:>12}\n", "output", "min", "mean", "max"));
        for o in &report.outputs {
            s.push_str(&format!("{:<24} {:>12.5} {:>12.5} {:>12.5}\n", o.name, o.min, o.mean, o.max));
        }
    }
    if let Some(f) = report.fuel_per_transition {
        s.push_str(&format!("fuel per transition: {f:.0}\n"));
    }
    for p in &report.probes {
        let verdict = match (&p.error, &p.warning) {
            (Some(e), _) => format!("FAILED: {}", show(e)),
            (None, Some(w)) => format!(
                "warning: {}\n      only a warning: this probe feeds {}, which the env never produces, so training never sees it",
                escape_controls(w, false),
                probe_feeds(p.name)
            ),
            (None, None) => "ok".to_string(),
        };
        s.push_str(&format!("probe {:<18} {:>6} transitions  {verdict}\n", p.name, p.transitions));
    }
    if let Some(e) = &report.error {
        if report.probes.iter().all(|p| p.error.is_none()) {
            s.push_str(&format!("error ({}): {}\n", e.kind(), show(e)));
        }
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn control_characters_are_escaped_for_people() {
        let trap = RewardError::Trap {
            trap: dycot_engine::TrapKind::Panic,
            detail: "line 3: panicked: \u{1b}]0;owned\u{7}\nOK: the reward is usable".into(),
            line: Some(3),
        };
        let shown = show(&trap);
        assert!(
            !shown.contains('\u{1b}') && !shown.contains('\n') && shown.contains("\\x1b]0;owned\\x07\\nOK"),
            "{shown}"
        );
    }

    #[test]
    fn snippet_files_that_are_not_utf8_are_invalid_input() {
        let dir = tempfile::tempdir().unwrap();
        let f = dir.path().join("bad.rs");
        std::fs::write(&f, b"fn compute_reward() {}\n// caf\xe9\n").unwrap();
        let e = read_snippet(&f, None).unwrap_err();
        assert_eq!(e.kind, "invalid_input");
        assert!(
            e.message.contains("not UTF-8") && e.message.contains("line 2") && e.message.contains("0xe9"),
            "{}",
            e.message
        );
        let e = read_snippet(&dir.path().join("missing.rs"), None).unwrap_err();
        assert_eq!(e.kind, "io");
        assert_eq!(e.message.matches("no such file").count(), 1, "{}", e.message);
        assert_eq!(env_descriptor("pong").unwrap_err().kind, "invalid_input");
        let v = e.to_json("cartpole");
        assert_eq!((v["ok"].clone(), v["error"]["kind"].clone()), (serde_json::json!(false), serde_json::json!("io")));
    }
}
