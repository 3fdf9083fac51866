//! Output directories: a command writes only into an empty directory or one holding its own
//! output, and never replaces a finished result without being asked.

use std::path::Path;

use anyhow::{bail, Result};

/// What one command writes into its output directory.
#[derive(Debug, Clone, Copy)]
pub struct Output {
    /// What the directory holds, for messages (`a training`, `a run`).
    pub what: &'static str,
    /// Every file and directory name the command writes (`iter-` prefixes end with `-`).
    pub names: &'static [&'static str],
    /// Names whose presence means the result is finished.
    pub finished: &'static [&'static str],
}

/// `dycot train`'s output.
pub const TRAINING: Output = Output {
    what: "a training",
    names: &["config.toml", "curve.jsonl", "curve.csv", "policy.safetensors", "summary.json"],
    finished: &["policy.safetensors", "summary.json"],
};

/// `dycot run`'s output.
pub const RUN: Output = Output {
    what: "a run",
    names: &["config.toml", "events.jsonl", "transcript.jsonl", "state.json", "report.html", "best", "iter-"],
    // An existing run is refused by the search itself, which points to `--resume`.
    finished: &[],
};

/// Checks that `dir` may receive `output`: absent, empty, or holding only that command's
/// files with nothing finished. `force` allows both a foreign and a finished directory.
pub fn claim(dir: &Path, output: &Output, force: bool) -> Result<()> {
    let entries = match std::fs::read_dir(dir) {
        Ok(rd) => rd,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(()),
        Err(e) if e.kind() == std::io::ErrorKind::NotADirectory => {
            bail!("{} is a file, not a directory", dir.display())
        }
        Err(e) => bail!("cannot read {}: {}", dir.display(), plain(&e)),
    };
    let mut foreign = Vec::new();
    let mut finished = Vec::new();
    for e in entries.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        let ours = output.names.iter().any(|n| if n.ends_with('-') { name.starts_with(n) } else { name == *n });
        if !ours {
            foreign.push(name);
        } else if output.finished.contains(&name.as_str()) {
            finished.push(name);
        }
    }
    if force {
        return Ok(());
    }
    if !foreign.is_empty() {
        foreign.sort();
        bail!(
            "{} is not empty and does not hold {} (it has {}); choose another --out, or pass --force to write into it",
            dir.display(),
            output.what,
            foreign.iter().take(3).map(|n| format!("`{n}`")).collect::<Vec<_>>().join(", ")
        );
    }
    if !finished.is_empty() {
        bail!(
            "{} already holds {} ({}); choose another --out, or pass --force to replace it",
            dir.display(),
            output.what,
            finished.join(", ")
        );
    }
    Ok(())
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
        claim(d.path(), &TRAINING, false).unwrap();
        std::fs::write(d.path().join("config.toml"), "mine = true").unwrap();
        claim(d.path(), &TRAINING, false).unwrap();
        std::fs::write(d.path().join("notes.txt"), "a user's file").unwrap();
        let e = claim(d.path(), &TRAINING, false).unwrap_err().to_string();
        assert!(e.contains("notes.txt") && e.contains("--force"), "{e}");
        claim(d.path(), &TRAINING, true).unwrap();
        std::fs::remove_file(d.path().join("notes.txt")).unwrap();
        std::fs::write(d.path().join("summary.json"), "{}").unwrap();
        let e = claim(d.path(), &TRAINING, false).unwrap_err().to_string();
        assert!(e.contains("already holds a training"), "{e}");
        let e = claim(d.path(), &RUN, false).unwrap_err().to_string();
        assert!(e.contains("summary.json") && e.contains("does not hold a run"), "{e}");
    }
}
