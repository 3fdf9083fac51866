//! The run directory: everything a search did, written as it happens.
//!
//! ```text
//! <run>/config.toml        the whole run config (what --resume reads back)
//! <run>/events.jsonl       append-only event log, one JSON object per line, flushed per event
//! <run>/transcript.jsonl   every LLM call (see dycot_llm::Transcript)
//! <run>/state.json         controllers and finished iterations, replaced atomically per iteration
//! <run>/iter-KK/           stage checkpoints of iteration KK: plan.json, candidates.json,
//!                          cand-JJ.rs (final snippet), train-JJ.json (metrics and curve),
//!                          remote-JJ.json (its cluster jobs, with the `ray` executor),
//!                          feedback.json (a person's note for its Analysis)
//! <run>/best/reward.rs     the best reward so far (.ts in AssemblyScript), with best/summary.json
//! <run>/report.html        written at the end (and by `dycot report`)
//! ```
//!
//! A killed run keeps every finished iteration and, inside the unfinished one, every finished
//! stage (plan, generated candidates) and every finished training; `--resume` reuses them.
//!
//! A run directory holds LLM output and can be edited by anyone who can write it, so it is
//! hostile when read back: every file is read through [`RunFile`] (its own cap, no symbolic
//! link followed below the run directory, regular files only), parse errors name the file,
//! line and column but never its bytes, and writes never go through a planted link (appends
//! refuse links, whole files are new files renamed into place, subdirectories must be real
//! directories).

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Mutex;

use serde::de::DeserializeOwned;
use serde::Serialize;

use super::RunError;
use dycot_interface::files::ReadError;
use dycot_interface::untrusted::{self, FileError};

/// A file of a run directory that the host reads back, with its path and its cap.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RunFile {
    /// `config.toml`.
    Config,
    /// `state.json`.
    State,
    /// `transcript.jsonl`.
    Transcript,
    /// `iter-KK/candidates.json`.
    Candidates(u32),
    /// `iter-KK/train-JJ.json`.
    Training(u32, u32),
    /// `iter-KK/policy-JJ.safetensors`.
    Policy(u32, u32),
    /// `iter-KK/remote-JJ.json`: the cluster jobs of a training on the `ray` executor.
    Remote(u32, u32),
    /// `best/summary.json`.
    BestSummary,
    /// `best/episode.gif`.
    BestEpisode,
    /// `env.json`: the descriptor of a gymnasium env, copied in when the run starts (a resumed
    /// run reads this copy, not the file it came from).
    Descriptor,
    /// `iter-KK/cand-JJ.json`: a candidate as its worker finished it.
    CandidateRecord(u32, u32),
    /// `iter-KK/feedback.json`: what became of the request for a person's note.
    Feedback(u32),
    /// `events.jsonl` (the dashboard follows it in bounded chunks).
    Events,
}

impl RunFile {
    /// The path below the run directory.
    pub fn rel(self) -> PathBuf {
        match self {
            RunFile::Config => "config.toml".into(),
            RunFile::State => "state.json".into(),
            RunFile::Transcript => "transcript.jsonl".into(),
            RunFile::Candidates(k) => format!("iter-{k:02}/candidates.json").into(),
            RunFile::Training(k, j) => format!("iter-{k:02}/train-{j:02}.json").into(),
            RunFile::Policy(k, j) => format!("iter-{k:02}/policy-{j:02}.safetensors").into(),
            RunFile::Remote(k, j) => format!("iter-{k:02}/remote-{j:02}.json").into(),
            RunFile::BestSummary => "best/summary.json".into(),
            RunFile::BestEpisode => "best/episode.gif".into(),
            RunFile::Descriptor => "env.json".into(),
            RunFile::CandidateRecord(k, j) => format!("iter-{k:02}/cand-{j:02}.json").into(),
            RunFile::Feedback(k) => format!("iter-{k:02}/feedback.json").into(),
            RunFile::Events => "events.jsonl".into(),
        }
    }

    /// The largest such file read, bytes: well above what a run writes (a transcript of
    /// thousands of calls, a state of hundreds of iterations), far below what could exhaust
    /// the host's memory.
    pub fn cap(self) -> u64 {
        match self {
            RunFile::Config | RunFile::BestSummary | RunFile::Remote(..) | RunFile::Feedback(_) => {
                untrusted::MAX_CONFIG_BYTES
            }
            RunFile::State => 64 << 20,
            RunFile::Transcript => dycot_llm::transcript::MAX_TRANSCRIPT_BYTES,
            RunFile::Candidates(_) | RunFile::Training(..) | RunFile::CandidateRecord(..) => 16 << 20,
            RunFile::Events => 64 << 20,
            RunFile::Policy(..) => dycot_ppo::checkpoint::MAX_CHECKPOINT_BYTES,
            RunFile::BestEpisode => 16 << 20,
            RunFile::Descriptor => dycot_interface::MAX_DESCRIPTOR_BYTES as u64,
        }
    }

    /// How messages name it: `<root>/<rel>`.
    pub fn shown(self, root: &Path) -> String {
        root.join(self.rel()).display().to_string()
    }

    /// Reads it from the run directory `root`.
    pub fn read(self, root: &Path) -> Result<Vec<u8>, FileError> {
        dycot_interface::files::read_in(root, self.rel(), self.cap())
            .map_err(|error| FileError::Read { file: self.shown(root), error })
    }

    /// Reads it as UTF-8 text.
    pub fn read_text(self, root: &Path) -> Result<String, FileError> {
        String::from_utf8(self.read(root)?)
            .map_err(|_| FileError::Read { file: self.shown(root), error: dycot_interface::files::ReadError::NotUtf8 })
    }

    /// Reads and parses it as JSON; `None` when it does not exist.
    pub fn read_json<T: DeserializeOwned>(self, root: &Path) -> Result<Option<T>, FileError> {
        match self.read_text(root) {
            Ok(text) => Ok(Some(untrusted::json(&self.shown(root), &text)?)),
            Err(e) if e.is_not_found() => Ok(None),
            Err(e) => Err(e),
        }
    }

    /// Reads and parses it as TOML.
    pub fn read_toml<T: DeserializeOwned>(self, root: &Path) -> Result<T, FileError> {
        let text = self.read_text(root)?;
        Ok(untrusted::toml(&self.shown(root), &text)?)
    }
}

/// A run directory.
#[derive(Debug)]
pub struct RunDir {
    root: PathBuf,
    dir: dycot_interface::files::Dir,
    events: Mutex<std::fs::File>,
}

impl RunDir {
    /// Opens `root`, creating it; the event log is appended to.
    pub fn open(root: &Path) -> Result<Self, RunError> {
        let dir = dycot_interface::files::Dir::create(root)
            .map_err(|e| RunError::io(format!("creating run directory {}", root.display()), e))?;
        let events = dir.open_append(Path::new("events.jsonl"), 0o644).map_err(|e| {
            RunError::io(
                format!("opening {} (a run appends only to its own files)", root.join("events.jsonl").display()),
                e,
            )
        })?;
        Ok(RunDir { root: root.to_path_buf(), dir, events: Mutex::new(events) })
    }

    /// The directory.
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// `iter-KK/` of iteration `k`, created.
    pub fn iter_dir(&self, k: u32) -> Result<PathBuf, RunError> {
        self.subdir(&format!("iter-{k:02}"))
    }

    /// The subdirectory `name`, created; one that is not a real directory (a link planted in
    /// its place) is an error, so nothing is written outside the run.
    pub fn subdir(&self, name: &str) -> Result<PathBuf, RunError> {
        let d = self.root.join(name);
        match self.dir.sub(name, 0o755) {
            Ok(_) => Ok(d),
            Err(ReadError::Link | ReadError::NotRegular(_)) => Err(RunError::Directory(format!(
                "{} is not a directory of the run (a link or a file stands there); remove it",
                d.display()
            ))),
            Err(e) => Err(RunError::Directory(format!("creating {}: {e}", d.display()))),
        }
    }

    /// The TensorBoard log directory `tb/<parts…>` (e.g. `["search"]`, `["iter-00",
    /// "candidate-01"]`), created one real directory at a time (a link on the way is an error).
    pub fn tb_dir(&self, parts: &[&str]) -> Result<dycot_interface::files::Dir, RunError> {
        let mut dir = self.dir.sub("tb", 0o755);
        let mut shown = self.root.join("tb");
        for p in parts {
            shown.push(p);
            dir = dir.and_then(|d| d.sub(p, 0o755));
        }
        dir.map_err(|e| match e {
            ReadError::Link | ReadError::NotRegular(_) => RunError::Directory(format!(
                "{} is not a directory of the run (a link or a file stands on its way); remove it",
                shown.display()
            )),
            e => RunError::Directory(format!("creating {}: {e}", shown.display())),
        })
    }

    /// Reads a file of this run.
    pub fn read_json<T: DeserializeOwned>(&self, file: RunFile) -> Result<Option<T>, FileError> {
        file.read_json(&self.root)
    }

    /// Removes a file of this run (a missing one is not an error; a link standing on its way
    /// is, and nothing outside the run is touched).
    pub fn remove(&self, file: RunFile) -> Result<(), RunError> {
        self.dir.remove(&file.rel()).map_err(|e| RunError::io(format!("removing {}", file.shown(&self.root)), e))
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
    pub fn write_json<T: Serialize>(&self, path: &Path, value: &T) -> Result<(), RunError> {
        let text = serde_json::to_string_pretty(value)
            .map_err(|e| RunError::io(format!("writing {}", path.display()), std::io::Error::other(e)))?;
        self.write_bytes(path, text.as_bytes())
    }

    /// Writes text to `path` atomically.
    pub fn write_text(&self, path: &Path, text: &str) -> Result<(), RunError> {
        self.write_bytes(path, text.as_bytes())
    }

    /// Writes bytes to `path` atomically. A path inside the run is written through the run's
    /// open directory with no link followed below it, so a subdirectory swapped for a link
    /// after [`RunDir::subdir`] checked it cannot lead the write out of the run.
    pub fn write_bytes(&self, path: &Path, bytes: &[u8]) -> Result<(), RunError> {
        match path.strip_prefix(&self.root) {
            Ok(rel) => self
                .dir
                .write_replacing(rel, bytes, 0o644)
                .map_err(|e| RunError::io(format!("writing {}", path.display()), e)),
            Err(_) => write_atomic(path, bytes),
        }
    }
}

/// Writes `bytes` to a new file beside `path` and renames it into place: whatever stood at
/// `path` (a link someone planted) is replaced, never written through.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), RunError> {
    dycot_interface::files::write_replacing(path, bytes, 0o644)
        .map_err(|e| RunError::io(format!("writing {}", path.display()), e))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn writes_replace_planted_links_and_appends_refuse_them() {
        let d = tempfile::tempdir().unwrap();
        let secret = d.path().join("secret");
        std::fs::write(&secret, "keep").unwrap();
        let run = d.path().join("run");
        std::fs::create_dir(&run).unwrap();
        std::os::unix::fs::symlink(&secret, run.join("state.json")).unwrap();
        write_atomic(&run.join("state.json"), b"{}").unwrap();
        assert_eq!(std::fs::read_to_string(&secret).unwrap(), "keep");
        assert!(std::fs::symlink_metadata(run.join("state.json")).unwrap().is_file());
        std::os::unix::fs::symlink(&secret, run.join("events.jsonl")).unwrap();
        let e = format!("{:#}", RunDir::open(&run).unwrap_err());
        assert!(e.contains("symbolic link"), "{e}");
        assert_eq!(std::fs::read_to_string(&secret).unwrap(), "keep");
        std::fs::remove_file(run.join("events.jsonl")).unwrap();
        let dir = RunDir::open(&run).unwrap();
        std::os::unix::fs::symlink(d.path(), run.join("iter-03")).unwrap();
        assert!(format!("{:#}", dir.iter_dir(3).unwrap_err()).contains("not a directory of the run"));
        assert!(dir.iter_dir(4).unwrap().is_dir());
    }
}
