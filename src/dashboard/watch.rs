//! Following a run's event log (`events.jsonl`) as the run appends to it: every complete line
//! that is a JSON object with an `event` name is kept, in order, as the history a page opened
//! late or reloaded replays and the live stream continues.
//!
//! The file is hostile when read back: it is opened with no symbolic link followed below the
//! run directory, only a regular file is read, at most [`CHUNK_BYTES`] per read; a line longer
//! than [`MAX_EVENT_BYTES`] or one that is not such an object is skipped (and counted), and the
//! history stops growing at [`MAX_LOG_BYTES`] or [`MAX_EVENTS`] (it says so). A file that got
//! shorter was replaced: the history starts again (a new generation).

use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};
use std::sync::{Arc, RwLock};

use serde::Serialize;

use super::view::Live;
use crate::run::dir::RunFile;

/// Longest event line kept, bytes.
pub const MAX_EVENT_BYTES: usize = 256 << 10;
/// Most bytes of events kept per run.
pub const MAX_LOG_BYTES: usize = 64 << 20;
/// Most events kept per run.
pub const MAX_EVENTS: usize = 500_000;
/// Largest read of the file at once.
pub const CHUNK_BYTES: usize = 1 << 20;
/// Most chunks read per [`RunLog::poll`] (the rest comes at the next one).
const CHUNKS_PER_POLL: usize = 8;

/// How the log of one run stands.
#[derive(Debug, Clone, Default, Serialize)]
pub struct LogStatus {
    /// Events kept.
    pub events: usize,
    /// Lines skipped (too long, not JSON, not an event object).
    pub skipped: u64,
    /// The history reached its bound; later events are not kept.
    pub truncated: bool,
    /// How often the file was found replaced (shorter than what was read).
    pub generation: u64,
    /// Why the file cannot be read now (`None`: it can, or it does not exist yet).
    pub error: Option<String>,
}

#[derive(Default)]
struct Log {
    events: Vec<Arc<str>>,
    bytes: usize,
    offset: u64,
    partial: Vec<u8>,
    skipping: bool,
    status: LogStatus,
    live: Live,
}

/// The event history of one run directory.
pub struct RunLog {
    dir: PathBuf,
    log: RwLock<Log>,
}

impl RunLog {
    /// The log of the run in `dir` (nothing read yet).
    pub fn new(dir: &Path) -> Self {
        RunLog { dir: dir.to_path_buf(), log: RwLock::new(Log::default()) }
    }

    /// The run directory.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Reads what was appended since the last call; whether the history changed.
    pub fn poll(&self) -> bool {
        let mut log = self.log.write().unwrap_or_else(|p| p.into_inner());
        let before = (log.events.len(), log.status.generation);
        let file = match dycot_interface::files::open_in(&self.dir, &RunFile::Events.rel()) {
            Ok(f) => f,
            Err(e) if e.is_not_found() => {
                log.status.error = None;
                return false;
            }
            Err(e) => {
                log.status.error = Some(format!("{}: {e}", RunFile::Events.shown(&self.dir)));
                return false;
            }
        };
        let read = read_appended(file, &mut log);
        log.status.error = read.err().map(|e| format!("{}: {e}", RunFile::Events.shown(&self.dir)));
        (log.events.len(), log.status.generation) != before
    }

    /// Up to `max` events from position `from`, with the generation they belong to.
    pub fn events(&self, from: usize, max: usize) -> (u64, Vec<Arc<str>>) {
        let log = self.log.read().unwrap_or_else(|p| p.into_inner());
        let end = log.events.len().min(from.saturating_add(max));
        (log.status.generation, log.events.get(from..end).map(<[_]>::to_vec).unwrap_or_default())
    }

    /// The live summary of the events kept, folded in as each was read (bounded: see
    /// [`Live::fold`]), so a request never parses the history again.
    pub fn live(&self) -> Live {
        self.log.read().unwrap_or_else(|p| p.into_inner()).live.clone()
    }

    /// How the log stands.
    pub fn status(&self) -> LogStatus {
        let log = self.log.read().unwrap_or_else(|p| p.into_inner());
        LogStatus { events: log.events.len(), ..log.status.clone() }
    }
}

/// Reads the opened file from the log's offset on, at most [`CHUNKS_PER_POLL`] chunks.
fn read_appended(mut file: std::fs::File, log: &mut Log) -> Result<(), String> {
    let meta = file.metadata().map_err(|e| e.to_string())?;
    if !meta.is_file() {
        return Err("not a regular file".into());
    }
    if meta.len() < log.offset {
        let generation = log.status.generation + 1;
        *log = Log::default();
        log.status.generation = generation;
    }
    file.seek(SeekFrom::Start(log.offset)).map_err(|e| e.to_string())?;
    let mut buf = vec![0u8; CHUNK_BYTES];
    for _ in 0..CHUNKS_PER_POLL {
        let n = file.read(&mut buf).map_err(|e| e.to_string())?;
        if n == 0 {
            break;
        }
        log.offset += n as u64;
        take_lines(log, &buf[..n]);
    }
    Ok(())
}

/// Splits `bytes` (what followed the previous chunk) into lines and keeps the events.
fn take_lines(log: &mut Log, mut bytes: &[u8]) {
    while let Some(i) = bytes.iter().position(|&b| b == b'\n') {
        let (head, rest) = (&bytes[..i], &bytes[i + 1..]);
        if log.skipping {
            log.skipping = false;
        } else if log.partial.len() + head.len() > MAX_EVENT_BYTES {
            log.status.skipped += 1;
        } else {
            let mut line = std::mem::take(&mut log.partial);
            line.extend_from_slice(head);
            keep(log, &line);
        }
        log.partial.clear();
        bytes = rest;
    }
    if log.skipping {
        return;
    }
    if log.partial.len() + bytes.len() > MAX_EVENT_BYTES {
        log.partial.clear();
        log.skipping = true;
        log.status.skipped += 1;
    } else {
        log.partial.extend_from_slice(bytes);
    }
}

/// Keeps one line when it is a JSON object naming its event, serialised again (one line, no
/// raw control characters: fit for an SSE `data:` field).
fn keep(log: &mut Log, line: &[u8]) {
    let trimmed = line.strip_suffix(b"\r").unwrap_or(line);
    if trimmed.iter().all(u8::is_ascii_whitespace) {
        return;
    }
    let value: serde_json::Value = match serde_json::from_slice(trimmed) {
        Ok(v) => v,
        Err(_) => {
            log.status.skipped += 1;
            return;
        }
    };
    if !value.get("event").is_some_and(serde_json::Value::is_string) {
        log.status.skipped += 1;
        return;
    }
    let text = value.to_string();
    if log.status.truncated || log.events.len() >= MAX_EVENTS || log.bytes + text.len() > MAX_LOG_BYTES {
        log.status.truncated = true;
        return;
    }
    log.bytes += text.len();
    log.events.push(text.into());
    log.live.fold(&value);
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dashboard::view::{MAX_LIVE_CANDIDATES, MAX_LIVE_ITERATIONS, MAX_LIVE_TEXT_CHARS};
    use std::io::Write;

    #[test]
    fn the_log_keeps_events_skips_the_rest_and_follows_appends() {
        let d = tempfile::tempdir().unwrap();
        let log = RunLog::new(d.path());
        assert!(!log.poll(), "no file yet");
        let path = d.path().join("events.jsonl");
        let mut f = std::fs::File::create(&path).unwrap();
        let long = format!("{{\"event\":\"x\",\"pad\":\"{}\"}}\n", "p".repeat(MAX_EVENT_BYTES));
        write!(f, "{{\"event\":\"a\"}}\nnot json\n[1]\n{long}{{\"event\":\"b\",\"k\":1}}\n{{\"event\":\"c\"").unwrap();
        f.flush().unwrap();
        assert!(log.poll());
        let (_, got) = log.events(0, 10);
        assert_eq!(
            got.iter().map(|e| e.to_string()).collect::<Vec<_>>(),
            ["{\"event\":\"a\"}", "{\"event\":\"b\",\"k\":1}"]
        );
        assert_eq!(log.status().skipped, 3);
        writeln!(f, "}}").unwrap();
        assert!(log.poll());
        assert_eq!(log.events(2, 10).1.len(), 1, "the line finished by a later append");
        // A replaced (shorter) file starts a new generation.
        std::fs::write(&path, "{\"event\":\"fresh\"}\n").unwrap();
        assert!(log.poll());
        let (generation, got) = log.events(0, 10);
        assert_eq!((generation, got.len()), (1, 1));
    }

    #[test]
    fn the_live_summary_is_folded_as_events_come_and_stays_bounded() {
        let d = tempfile::tempdir().unwrap();
        let log = RunLog::new(d.path());
        let mut f = std::fs::File::create(d.path().join("events.jsonl")).unwrap();
        writeln!(f, "{{\"event\":\"iteration_start\",\"k\":0,\"temperature\":0.5}}").unwrap();
        assert!(log.poll());
        assert_eq!(log.live().iterations[&0].temperature, Some(0.5));
        // Hostile events: many iterations and candidates, long texts.
        let long = "m".repeat(100_000);
        let mut text = String::new();
        for k in 0..(MAX_LIVE_ITERATIONS as u64 + 50) {
            text.push_str(&format!(
                "{{\"event\":\"think\",\"k\":{k},\"model\":\"{}\"}}\n",
                &long[..(k as usize % 3) * 1000]
            ));
        }
        for j in 0..(MAX_LIVE_CANDIDATES as u64 + 10) {
            text.push_str(&format!("{{\"event\":\"repair\",\"k\":1,\"candidate\":{j},\"error\":\"e\"}}\n"));
        }
        text.push_str(&format!("{{\"event\":\"repair\",\"k\":2,\"candidate\":0,\"error\":\"{long}\"}}\n"));
        f.write_all(text.as_bytes()).unwrap();
        while log.poll() {}
        let live = log.live();
        assert_eq!(live.iterations.len(), MAX_LIVE_ITERATIONS);
        assert_eq!(live.candidates, MAX_LIVE_CANDIDATES);
        assert!(live.left_out >= 60, "{}", live.left_out);
        assert!(live.iterations[&2].models.values().all(|m| m.chars().count() <= MAX_LIVE_TEXT_CHARS + 1));
        let bytes = serde_json::to_string(&live).unwrap().len();
        assert!(bytes < 4 << 20, "the summary stays small: {bytes} bytes");
        // A replaced log starts the summary again.
        std::fs::write(d.path().join("events.jsonl"), "{\"event\":\"run_end\"}\n").unwrap();
        assert!(log.poll());
        assert!(log.live().finished && log.live().iterations.is_empty());
    }

    #[test]
    fn a_linked_log_is_not_followed() {
        let d = tempfile::tempdir().unwrap();
        let secret = d.path().join("secret");
        std::fs::write(&secret, "{\"event\":\"secret\"}\n").unwrap();
        let run = d.path().join("run");
        std::fs::create_dir(&run).unwrap();
        std::os::unix::fs::symlink(&secret, run.join("events.jsonl")).unwrap();
        let log = RunLog::new(&run);
        assert!(!log.poll());
        assert_eq!(log.status().events, 0);
        assert!(log.status().error.unwrap().contains("symbolic link"));
    }
}
