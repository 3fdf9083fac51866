//! The run's transcript: one JSON line per LLM call, appended and flushed as it happens, so a
//! killed run keeps every finished call. It is the input of the replay backend and of reports.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use serde::{Deserialize, Serialize};

use super::{LlmError, Message, Request, Response, Role, Tag};

/// One recorded call.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Entry {
    /// Seconds since the Unix epoch when the call finished.
    pub time: f64,
    /// The stage asked (or `ping`); a `stage` key that older transcripts repeat it in is
    /// ignored.
    pub role: Role,
    /// Iteration and candidate.
    #[serde(flatten)]
    pub tag: Tag,
    /// Backend name.
    pub backend: String,
    /// Model asked for.
    pub model: String,
    /// Temperature.
    pub temperature: f32,
    /// Seed.
    pub seed: Option<u64>,
    /// The messages sent.
    pub messages: Vec<Message>,
    /// Whether the answer was constrained by a JSON schema or a grammar (structured mode).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub constrained: bool,
    /// The answer's text (absent on error).
    pub response: Option<String>,
    /// Prompt tokens.
    pub prompt_tokens: u32,
    /// Generated tokens.
    pub completion_tokens: u32,
    /// Latency of the whole call, retries included.
    pub latency_ms: f64,
    /// The error, if the call failed.
    pub error: Option<String>,
}

/// A transcript that cannot be read or repaired: the file and what is wrong (a line's number
/// and what was expected, never its bytes).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{file}: {detail}")]
pub struct TranscriptError {
    /// The file, as named in messages.
    pub file: String,
    /// What is wrong.
    pub detail: String,
}

impl TranscriptError {
    fn new(path: &Path, detail: impl std::fmt::Display) -> Self {
        TranscriptError { file: path.display().to_string(), detail: detail.to_string() }
    }
}

/// An append-only JSONL transcript.
#[derive(Debug)]
pub struct Transcript {
    path: PathBuf,
    file: Mutex<std::fs::File>,
}

impl Transcript {
    /// Opens (creating or appending to) the transcript at `path`.
    pub fn open(path: &Path) -> std::io::Result<Self> {
        let file = dycot_interface::files::open_append(path, 0o644)?;
        Ok(Transcript { path: path.to_path_buf(), file: Mutex::new(file) })
    }

    /// The file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Appends one call. A write failure is reported on stderr and does not fail the call.
    pub fn record(&self, req: &Request, backend: &str, result: &Result<Response, LlmError>, elapsed: Duration) {
        let (response, prompt_tokens, completion_tokens, error) = match result {
            Ok(r) => (Some(r.text.clone()), r.prompt_tokens, r.completion_tokens, None),
            Err(e) => (None, 0, 0, Some(e.to_string())),
        };
        let entry = Entry {
            time: SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_secs_f64()).unwrap_or(0.0),
            role: req.role,
            tag: req.tag.clone(),
            backend: backend.to_string(),
            model: req.model.clone(),
            temperature: req.temperature,
            seed: req.seed,
            messages: req.messages.clone(),
            constrained: req.json_schema.is_some() || req.grammar.is_some(),
            response,
            prompt_tokens,
            completion_tokens,
            latency_ms: elapsed.as_secs_f64() * 1e3,
            error,
        };
        let line = serde_json::to_string(&entry).expect("entry serialises");
        let mut f = self.file.lock().unwrap_or_else(|p| p.into_inner());
        if let Err(e) = writeln!(f, "{line}").and_then(|_| f.flush()) {
            eprintln!("warning: cannot append to transcript {}: {e}", self.path.display());
        }
    }

    /// Cuts a last line left unfinished by a kill, so that appending continues on a line of
    /// its own.
    pub fn drop_unfinished_tail(path: &Path) -> Result<(), TranscriptError> {
        let text = match read_bounded(path) {
            Ok(t) => t,
            Err(e) if e.is_not_found() => return Ok(()),
            Err(e) => return Err(TranscriptError::new(path, e)),
        };
        if text.is_empty() || text.ends_with(b"\n") {
            return Ok(());
        }
        let keep = text.iter().rposition(|b| *b == b'\n').map_or(0, |i| i + 1);
        dycot_interface::files::open_append(path, 0o644)
            .and_then(|f| f.set_len(keep as u64))
            .map_err(|e| TranscriptError::new(path, e))
    }

    /// Reads the entries of a resumed run's transcript, skipping a last line cut short by a
    /// kill; any other malformed line is an error naming its number.
    pub fn read_for_resume(path: &Path) -> Result<Vec<Entry>, TranscriptError> {
        let text = match read_bounded(path) {
            Ok(t) => String::from_utf8(t).map_err(|_| TranscriptError::new(path, "not UTF-8 text"))?,
            Err(e) if e.is_not_found() => return Ok(Vec::new()),
            Err(e) => return Err(TranscriptError::new(path, e)),
        };
        let lines: Vec<(usize, &str)> = text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty()).collect();
        let mut out = Vec::with_capacity(lines.len());
        for (n, (i, l)) in lines.iter().enumerate() {
            match serde_json::from_str(l) {
                Ok(e) => out.push(e),
                Err(_) if n + 1 == lines.len() && !text.ends_with('\n') => {}
                Err(e) => return Err(line_error(path, *i, &e)),
            }
        }
        Ok(out)
    }

    /// Reads every entry of a transcript file a person named (`--replay`); a malformed line is
    /// an error naming its number.
    pub fn read(path: &Path) -> Result<Vec<Entry>, TranscriptError> {
        let bytes =
            dycot_interface::files::read_file(path, MAX_TRANSCRIPT_BYTES).map_err(|e| TranscriptError::new(path, e))?;
        let text = String::from_utf8(bytes).map_err(|_| TranscriptError::new(path, "not UTF-8 text"))?;
        text.lines()
            .enumerate()
            .filter(|(_, l)| !l.trim().is_empty())
            .map(|(i, l)| serde_json::from_str(l).map_err(|e| line_error(path, i, &e)))
            .collect()
    }
}

/// The largest transcript read back, bytes (thousands of calls fit many times over).
pub const MAX_TRANSCRIPT_BYTES: u64 = 256 << 20;

/// A run's own transcript: its last name is not followed (a planted link is refused).
fn read_bounded(path: &Path) -> Result<Vec<u8>, dycot_interface::files::ReadError> {
    let dir = path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    dycot_interface::files::read_in(dir, path.file_name().unwrap_or_default(), MAX_TRANSCRIPT_BYTES)
}

/// A malformed line `i` (0-based): its number and what was expected, none of its bytes.
fn line_error(path: &Path, i: usize, e: &serde_json::Error) -> TranscriptError {
    let p = dycot_interface::files::ParseError::json(format!("{} line {}", path.display(), i + 1), e);
    TranscriptError { file: p.file, detail: p.message }
}
