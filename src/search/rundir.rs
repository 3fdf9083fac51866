//! The run directory: everything a search did, written as it happens.
//!
//! ```text
//! <run>/config.toml        the whole run config (what --resume reads back)
//! <run>/events.jsonl       append-only event log, one JSON object per line, flushed per event
//! <run>/transcript.jsonl   every LLM call (see llm::Transcript)
//! <run>/state.json         controllers and finished iterations, replaced atomically per iteration
//! <run>/iter-KK/           stage checkpoints of iteration KK: plan.json, candidates.json,
//!                          cand-JJ.rs (final snippet), train-JJ.json (metrics and curve)
//! <run>/best/reward.rs     the best reward so far (.ts in AssemblyScript), with best/summary.json
//! <run>/report.html        written at the end (and by `dycot report`)
//! ```
//!
//! A killed run keeps every finished iteration and, inside the unfinished one, every finished
//! stage (plan, generated candidates) and every finished training; `--resume` reuses them.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Mutex;

use anyhow::{Context, Result};
use serde::de::DeserializeOwned;
use serde::Serialize;

/// A run directory.
#[derive(Debug)]
pub struct RunDir {
    root: PathBuf,
    events: Mutex<std::fs::File>,
}

impl RunDir {
    /// Opens `root`, creating it; the event log is appended to.
    pub fn open(root: &Path) -> Result<Self> {
        std::fs::create_dir_all(root).with_context(|| format!("creating run directory {}", root.display()))?;
        let events = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(root.join("events.jsonl"))
            .with_context(|| format!("opening {}/events.jsonl", root.display()))?;
        Ok(RunDir { root: root.to_path_buf(), events: Mutex::new(events) })
    }

    /// The directory.
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// `iter-KK/` of iteration `k`, created.
    pub fn iter_dir(&self, k: u32) -> Result<PathBuf> {
        let d = self.root.join(format!("iter-{k:02}"));
        std::fs::create_dir_all(&d).with_context(|| format!("creating {}", d.display()))?;
        Ok(d)
    }

    /// Appends one event (`{"time":…, "event": name, …fields}`) and flushes it.
    pub fn event(&self, name: &str, fields: serde_json::Value) {
        let mut obj = serde_json::Map::new();
        let time = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0.0, |d| d.as_secs_f64());
        obj.insert("time".into(), time.into());
        obj.insert("event".into(), name.into());
        if let serde_json::Value::Object(m) = fields {
            obj.extend(m);
        }
        let line = serde_json::Value::Object(obj).to_string();
        let mut f = self.events.lock().unwrap_or_else(|p| p.into_inner());
        // A full disk must not kill the search; the state files still carry the results.
        let _ = writeln!(f, "{line}").and_then(|_| f.flush());
    }

    /// Writes `value` as JSON to `path` atomically (temporary file, then rename).
    pub fn write_json<T: Serialize>(&self, path: &Path, value: &T) -> Result<()> {
        write_atomic(path, serde_json::to_string_pretty(value)?.as_bytes())
    }

    /// Writes text to `path` atomically.
    pub fn write_text(&self, path: &Path, text: &str) -> Result<()> {
        write_atomic(path, text.as_bytes())
    }
}

/// Reads JSON from `path` if the file exists.
pub fn read_json<T: DeserializeOwned>(path: &Path) -> Result<Option<T>> {
    match std::fs::read_to_string(path) {
        Ok(text) => Ok(Some(
            serde_json::from_str(&text)
                .with_context(|| format!("{} is not valid (delete it to redo that stage)", path.display()))?,
        )),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(e).with_context(|| format!("reading {}", path.display())),
    }
}

fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let tmp = path.with_extension(format!("tmp{}", std::process::id()));
    std::fs::write(&tmp, bytes).with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("renaming {} to {}", tmp.display(), path.display()))
}
