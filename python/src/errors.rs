//! Engine errors as the Python exceptions of `dycot.errors`: one class per error kind, each
//! carrying `kind`, `line`, `message` (control and bidirectional characters escaped, as the
//! CLI shows them) and `details` (the error object `reward check --json` prints).

use dycot_engine::{ErrorKind, Level, RewardError};
use dycot_interface::text::escape_controls;
use pyo3::prelude::*;

/// The `dycot.errors` class of an error kind.
fn class_name(kind: ErrorKind) -> &'static str {
    match kind {
        ErrorKind::Rejected => "Rejected",
        ErrorKind::Compile => "CompileError",
        ErrorKind::CompilerLimit => "CompilerLimit",
        ErrorKind::Abi => "AbiError",
        ErrorKind::Trap => "Trap",
        ErrorKind::InvalidOutput => "InvalidOutput",
        ErrorKind::Toolchain => "ToolchainMissing",
        ErrorKind::CompilerCrash => "CompilerCrash",
        ErrorKind::Jail => "JailError",
        ErrorKind::Io => "HostIOError",
        ErrorKind::Misuse => "Misuse",
        ErrorKind::Descriptor => "DescriptorError",
    }
}

/// The 1-based snippet line an error points at, where it has one.
fn line_of(e: &RewardError) -> Option<u32> {
    match e {
        RewardError::Rejected { line, .. } => Some(*line),
        RewardError::Trap { line, .. } => *line,
        RewardError::Compile { diagnostics } => {
            diagnostics.iter().find(|d| d.level == Level::Error).and_then(|d| d.line)
        }
        _ => None,
    }
}

/// A `dycot.errors` exception of class `class` with `details` (a JSON value).
fn raise(
    py: Python<'_>,
    class: &str,
    kind: &str,
    line: Option<u32>,
    message: String,
    details: serde_json::Value,
) -> PyErr {
    let build = || -> PyResult<PyErr> {
        let details = py.import("json")?.call_method1("loads", (details.to_string(),))?;
        let cls = py.import("dycot.errors")?.getattr(class)?;
        let exc = cls.call1((message.clone(), kind, line, details))?;
        Ok(PyErr::from_value(exc))
    };
    build().unwrap_or_else(|e| e)
}

/// `e` as its `dycot.errors` class. `transition`, where known, is the index in the batch of
/// the transition that failed; it goes into the message and into `details["transition"]`.
pub(crate) fn reward_error(py: Python<'_>, e: &RewardError, transition: Option<usize>) -> PyErr {
    let mut details = e.to_json();
    let mut message = e.to_string();
    if let Some(i) = transition {
        details["transition"] = i.into();
        if !matches!(e, RewardError::InvalidOutput { .. }) {
            message = format!("transition {i}: {message}");
        }
    }
    // Guest text (a panic message, a component name) reaches a terminal with a traceback.
    let message = escape_controls(&message, matches!(e, RewardError::Compile { .. } | RewardError::Toolchain { .. }));
    raise(py, class_name(e.kind()), e.kind().as_str(), line_of(e), message, details)
}

/// A descriptor that does not validate, as `dycot.errors.DescriptorError`.
pub(crate) fn descriptor_error(py: Python<'_>, e: &dycot_interface::SpecError) -> PyErr {
    let message = escape_controls(&e.to_string(), false);
    let details = serde_json::json!({"kind": "descriptor", "message": message});
    raise(py, "DescriptorError", "descriptor", None, message, details)
}
