//! Output directories: a command writes only into an empty directory or one holding its own
//! output, and never replaces a finished result without being asked.
//!
//! A directory is a command's own only when dycot wrote it: [`claim`] leaves a marker
//! ([`MARKER`]) naming the output, and a directory without one counts as the command's only
//! when its files parse as that command's output (directories written before the marker).
//! A file of the same name is not enough: a user's `config.toml` is never overwritten.

use std::path::Path;

/// The file [`claim`] writes into a directory it hands to a command.
pub const MARKER: &str = ".dycot-output";

/// What one command writes into its output directory.
#[derive(Debug, Clone, Copy)]
pub struct Output {
    /// The marker's word for it (`training`, `run`).
    pub kind: &'static str,
    /// What the directory holds, for messages (`a training`, `a run`).
    pub what: &'static str,
    /// Every file and directory name the command writes (`iter-` prefixes end with `-`).
    pub names: &'static [&'static str],
    /// Names whose presence means the result is finished.
    pub finished: &'static [&'static str],
    /// Names besides `config.toml` that only this command writes: with a `config.toml` that
    /// parses as its config, they make a directory without a marker the command's own.
    pub evidence: &'static [&'static str],
}

/// `dycot train`'s output.
pub const TRAINING: Output = Output {
    kind: "training",
    what: "a training",
    names: &["config.toml", "curve.jsonl", "curve.csv", "policy.safetensors", "summary.json", "tb"],
    finished: &["policy.safetensors", "summary.json"],
    evidence: &["curve.jsonl", "curve.csv"],
};

/// Why a directory was not claimed.
#[derive(Debug, thiserror::Error)]
pub enum ClaimError {
    /// It may not receive this output (a file, another command's output, a user's files, a
    /// finished result); says which and what to pass instead.
    #[error("{0}")]
    Refused(String),
    /// It could not be created or marked.
    #[error("{what}: {error}")]
    Io {
        /// What was being done, with the path.
        what: String,
        /// The operating system's reason.
        error: std::io::Error,
    },
}

/// `dycot run`'s output.
pub const RUN: Output = Output {
    kind: "run",
    what: "a run",
    names: &["config.toml", "events.jsonl", "transcript.jsonl", "state.json", "report.html", "best", "iter-", "tb"],
    // An existing run is refused by the search itself, which points to `--resume`.
    finished: &[],
    evidence: &["events.jsonl", "state.json"],
};

/// `dycot render --frames`'s output: one PNG per frame.
pub const FRAMES: Output =
    Output { kind: "frames", what: "rendered frames", names: &["frame-"], finished: &[], evidence: &[] };

/// Checks that `dir` may receive `output` and claims it: absent, empty, or holding only that
/// command's files (as its marker, or its files, show) with nothing finished. `force` allows
/// both a foreign and a finished directory. The directory is created and marked.
pub fn claim(dir: &Path, output: &Output, force: bool) -> Result<(), ClaimError> {
    let entries = match std::fs::read_dir(dir) {
        Ok(rd) => rd,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return mark(dir, output),
        Err(e) if e.kind() == std::io::ErrorKind::NotADirectory => {
            return Err(ClaimError::Refused(format!("{} is a file, not a directory", dir.display())))
        }
        Err(e) => return Err(ClaimError::Refused(format!("cannot read {}: {}", dir.display(), plain(&e)))),
    };
    let mut names = Vec::new();
    for e in entries.flatten() {
        names.push(e.file_name().to_string_lossy().into_owned());
    }
    if !force {
        let marked = names.iter().any(|n| n == MARKER);
        if marked && marker_kind(dir).as_deref() != Some(output.kind) {
            return Err(ClaimError::Refused(format!(
                "{} holds output of another dycot command ({}); choose another --out, or pass --force to write into it",
                dir.display(),
                what_is(dir)
            )));
        }
        let ours = |name: &str| {
            name == MARKER
                || output.names.iter().any(|n| if n.ends_with('-') { name.starts_with(n) } else { name == *n })
        };
        let mut foreign: Vec<&String> = names.iter().filter(|n| !ours(n)).collect();
        if !marked && foreign.is_empty() && !names.is_empty() && !legacy_own(dir, output, &names) {
            // Only names the command writes, but not written by it: a user's files.
            foreign = names.iter().collect();
        }
        if !foreign.is_empty() {
            foreign.sort();
            return Err(ClaimError::Refused(format!(
                "{} is not empty and does not hold {} written by dycot (it has {}); choose another --out, or pass --force to write into it",
                dir.display(),
                output.what,
                foreign.iter().take(3).map(|n| format!("`{}`", dycot_interface::text::escape_controls(n, false))).collect::<Vec<_>>().join(", ")
            )));
        }
        let finished: Vec<&String> = names.iter().filter(|n| output.finished.contains(&n.as_str())).collect();
        if !finished.is_empty() {
            return Err(ClaimError::Refused(format!(
                "{} already holds {} ({}); choose another --out, or pass --force to replace it",
                dir.display(),
                output.what,
                finished.iter().map(|s| s.as_str()).collect::<Vec<_>>().join(", ")
            )));
        }
    }
    mark(dir, output)
}

/// A directory without a marker written by an earlier version: its `config.toml` parses as
/// the command's config and one of its evidence files is there.
fn legacy_own(dir: &Path, output: &Output, names: &[String]) -> bool {
    if !output.evidence.iter().any(|e| names.iter().any(|n| n == e)) {
        return false;
    }
    let Ok(text) =
        dycot_interface::files::read_in_text(dir, "config.toml", dycot_interface::untrusted::MAX_CONFIG_BYTES)
    else {
        return false;
    };
    match output.kind {
        "training" => dycot_interface::untrusted::toml::<dycot_ppo::PpoConfig>("config.toml", &text).is_ok(),
        _ => dycot_interface::untrusted::toml::<crate::run::RunConfig>("config.toml", &text).is_ok(),
    }
}

fn mark(dir: &Path, output: &Output) -> Result<(), ClaimError> {
    std::fs::create_dir_all(dir)
        .map_err(|error| ClaimError::Io { what: format!("creating {}", dir.display()), error })?;
    dycot_interface::files::write_replacing(&dir.join(MARKER), format!("{}\n", output.kind).as_bytes(), 0o644)
        .map_err(|error| ClaimError::Io { what: format!("writing {}", dir.join(MARKER).display()), error })
}

fn marker_kind(dir: &Path) -> Option<String> {
    let text = dycot_interface::files::read_in_text(dir, MARKER, 64).ok()?;
    Some(text.trim().to_string())
}

/// What `dir` holds, in words, for a message that explains why a command refused it: a run, a
/// training, another directory.
pub fn what_is(dir: &Path) -> String {
    let has = |n: &str| std::fs::symlink_metadata(dir.join(n)).is_ok();
    match marker_kind(dir).as_deref() {
        Some("run") => return "it holds a dycot run".into(),
        Some("training") => return training_words(dir),
        _ => {}
    }
    if has("state.json") || has("events.jsonl") {
        "it holds a dycot run".into()
    } else if has("curve.jsonl") || has("summary.json") || has("policy.safetensors") {
        training_words(dir)
    } else if !dir.exists() {
        "it does not exist".into()
    } else if !dir.is_dir() {
        "it is a file".into()
    } else {
        "it holds neither a run nor a training".into()
    }
}

fn training_words(dir: &Path) -> String {
    format!(
        "it holds a `dycot train` output; its policy is {} (for `dycot eval --policy`)",
        dycot_interface::text::escape_controls(&dir.join("policy.safetensors").display().to_string(), false)
    )
}

/// An I/O error's message without the duplicated OS text some errors carry.
pub fn plain(e: &std::io::Error) -> String {
    let s = e.to_string();
    match s.split_once(": ") {
        Some((a, b)) if a == b => a.to_string(),
        _ => s,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn foreign_and_finished_directories_are_refused_unless_forced() {
        let d = tempfile::tempdir().unwrap();
        claim(&d.path().join("new"), &TRAINING, false).unwrap();
        assert!(d.path().join("new").join(MARKER).is_file());
        let out = d.path().join("out");
        std::fs::create_dir(&out).unwrap();
        claim(&out, &TRAINING, false).unwrap();
        std::fs::write(out.join("config.toml"), "mine = true").unwrap();
        claim(&out, &TRAINING, false).unwrap();
        std::fs::write(out.join("notes.txt"), "a user's file").unwrap();
        let e = claim(&out, &TRAINING, false).unwrap_err().to_string();
        assert!(e.contains("notes.txt") && e.contains("--force"), "{e}");
        claim(&out, &TRAINING, true).unwrap();
        std::fs::remove_file(out.join("notes.txt")).unwrap();
        std::fs::write(out.join("summary.json"), "{}").unwrap();
        let e = claim(&out, &TRAINING, false).unwrap_err().to_string();
        assert!(e.contains("already holds a training"), "{e}");
        let e = claim(&out, &RUN, false).unwrap_err().to_string();
        assert!(e.contains("another dycot command") && e.contains("dycot train"), "{e}");
    }

    #[test]
    fn a_users_config_toml_alone_is_not_the_commands_output() {
        let d = tempfile::tempdir().unwrap();
        std::fs::write(d.path().join("config.toml"), "[search]\niterations = 9\n").unwrap();
        for output in [&TRAINING, &RUN] {
            let e = claim(d.path(), output, false).unwrap_err().to_string();
            assert!(e.contains("`config.toml`") && e.contains("written by dycot"), "{e}");
        }
        assert_eq!(std::fs::read_to_string(d.path().join("config.toml")).unwrap(), "[search]\niterations = 9\n");
        // A directory an earlier version wrote (no marker, but its own files) is still its own.
        let old = tempfile::tempdir().unwrap();
        std::fs::write(old.path().join("config.toml"), toml::to_string(&dycot_ppo::PpoConfig::default()).unwrap())
            .unwrap();
        std::fs::write(old.path().join("curve.jsonl"), "").unwrap();
        claim(old.path(), &TRAINING, false).unwrap();
    }
}
