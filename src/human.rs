//! Human feedback between iterations (`dycot run --human-feedback`, or the dashboard's button):
//! after an iteration's trainings the search waits for a person's note, which goes into that
//! iteration's Analysis prompt as the paper's and Eureka's human reward reflection does.
//!
//! A note is untrusted text: [`clean`] bounds it to [`MAX_NOTE_CHARS`], turns line breaks into
//! `\n` and shows every other control or invisible character as an escape. It only ever
//! becomes prompt text (and, escaped, page text); no code outside the sandbox reads it.
//!
//! [`Feedback`] is the channel a note comes through: the dashboard's page ([`Source::Page`],
//! given with [`Feedback::give`]) or the terminal ([`Source::Terminal`], one line on stdin).
//! What became of each request is a [`NoteRecord`], which the search keeps in the run
//! directory so that a resumed run reuses it without asking again.

use std::io::{BufRead, Write};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, OnceLock};
use std::time::Duration;

use serde::{Deserialize, Serialize};
use tokio::sync::{mpsc, oneshot, watch};

/// Longest note, in characters after cleaning.
pub const MAX_NOTE_CHARS: usize = 2000;

/// Longest line read from the terminal, bytes (a longer one is refused, not cut).
const MAX_LINE_BYTES: usize = 4 * MAX_NOTE_CHARS + 2;

/// Why a note was refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum NoteError {
    /// Longer than [`MAX_NOTE_CHARS`] once cleaned.
    #[error("a note is at most {MAX_NOTE_CHARS} characters; this one has {0}")]
    TooLong(usize),
    /// Nothing is waiting for a note.
    #[error("the run is not waiting for a note")]
    NotWaiting,
    /// Another iteration is waiting.
    #[error("the run waits for a note on iteration {waiting}, not on iteration {given}")]
    OtherIteration {
        /// The iteration waiting.
        waiting: u32,
        /// The iteration the note was for.
        given: u32,
    },
    /// This channel takes notes from the terminal, not from a page.
    #[error("this run takes its notes from the terminal")]
    NotFromPage,
}

/// `text` as a note: line breaks (`\r\n`, `\r`) as `\n`, surrounding blanks trimmed, every
/// other control or invisible character shown as an escape
/// ([`dycot_interface::text::escape_controls`]); `None` when nothing is left. Refused beyond
/// [`MAX_NOTE_CHARS`] characters (counted after escaping, so the bound holds for what a prompt
/// gets).
pub fn clean(text: &str) -> Result<Option<String>, NoteError> {
    // A cheap refusal first: a note many times the bound is not escaped at all.
    if text.len() > 16 * MAX_NOTE_CHARS {
        return Err(NoteError::TooLong(text.chars().count()));
    }
    let unified = text.replace("\r\n", "\n").replace('\r', "\n");
    let escaped = dycot_interface::text::escape_controls(unified.trim(), true);
    let n = escaped.chars().count();
    if n > MAX_NOTE_CHARS {
        return Err(NoteError::TooLong(n));
    }
    Ok(Some(escaped).filter(|s| !s.is_empty()))
}

/// How a request for a note ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum NoteFrom {
    /// A note from the dashboard's page.
    Page,
    /// A note typed on the terminal.
    Terminal,
    /// The person chose to go on without a note.
    Skipped,
    /// `--feedback-timeout` passed.
    TimedOut,
    /// The terminal's input ended (stdin closed): no note, and none is asked for again.
    Closed,
}

/// What became of one request for a note: `iter-KK/feedback.json` in the run directory.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NoteRecord {
    /// The iteration the note is on.
    pub k: u32,
    /// The note, cleaned ([`clean`]); `None`: the run went on without one.
    pub note: Option<String>,
    /// Where it came from, or why there is none.
    pub from: NoteFrom,
}

impl NoteRecord {
    /// The record read back from a run directory, checked: the iteration it says, and its note
    /// cleaned again (the directory may have been edited).
    pub fn checked(self, k: u32) -> Result<Self, String> {
        if self.k != k {
            return Err(format!("it says it is the note on iteration {}, not {k}", self.k));
        }
        let note = match &self.note {
            Some(n) => clean(n).map_err(|e| e.to_string())?,
            None => None,
        };
        Ok(NoteRecord { note, ..self })
    }
}

/// Where a run's notes come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Source {
    /// The dashboard's page (`POST /feedback`).
    Page,
    /// One line on stdin (without a dashboard).
    Terminal,
}

/// The run's request in flight.
struct Waiting {
    k: u32,
    reply: oneshot::Sender<(Option<String>, NoteFrom)>,
}

struct Inner {
    wanted: AtomicBool,
    timeout: Option<Duration>,
    source: Source,
    waiting: Mutex<Option<Waiting>>,
    /// The iteration waiting for a note, for the dashboard.
    shown: watch::Sender<Option<u32>>,
    /// Lines read from stdin by one reader thread, started at the first terminal request.
    lines: OnceLock<tokio::sync::Mutex<mpsc::Receiver<Option<String>>>>,
    /// The terminal's input ended.
    closed: AtomicBool,
}

/// The channel between a search and the person steering it; clones share it.
#[derive(Clone)]
pub struct Feedback(Arc<Inner>);

impl std::fmt::Debug for Feedback {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Feedback")
            .field("wanted", &self.wanted())
            .field("timeout", &self.0.timeout)
            .field("source", &self.0.source)
            .finish_non_exhaustive()
    }
}

impl Feedback {
    /// A channel taking notes from `source`; with `wanted` (`--human-feedback`) every
    /// iteration asks, else only once [`Feedback::set_wanted`] turned it on (the page's
    /// button). Without a `timeout` a request waits until a note or a skip comes.
    pub fn new(source: Source, wanted: bool, timeout: Option<Duration>) -> Self {
        Feedback(Arc::new(Inner {
            wanted: AtomicBool::new(wanted),
            timeout,
            source,
            waiting: Mutex::new(None),
            shown: watch::channel(None).0,
            lines: OnceLock::new(),
            closed: AtomicBool::new(false),
        }))
    }

    /// Whether the next iteration asks for a note.
    pub fn wanted(&self) -> bool {
        self.0.wanted.load(Ordering::Relaxed) && !self.0.closed.load(Ordering::Relaxed)
    }

    /// Turns asking on or off from the next request on.
    pub fn set_wanted(&self, on: bool) {
        self.0.wanted.store(on, Ordering::Relaxed);
    }

    /// Where notes come from.
    pub fn source(&self) -> Source {
        self.0.source
    }

    /// How long a request waits.
    pub fn timeout(&self) -> Option<Duration> {
        self.0.timeout
    }

    /// The iteration waiting for a note now.
    pub fn waiting(&self) -> Option<u32> {
        *self.0.shown.borrow()
    }

    /// Follows [`Feedback::waiting`].
    pub fn watch(&self) -> watch::Receiver<Option<u32>> {
        self.0.shown.subscribe()
    }

    /// Answers the request of iteration `k` from the page: a note (cleaned here), or `None`
    /// to go on without one.
    pub fn give(&self, k: u32, text: Option<&str>) -> Result<Option<String>, NoteError> {
        if self.0.source != Source::Page {
            return Err(NoteError::NotFromPage);
        }
        let note = match text {
            Some(t) => clean(t)?,
            None => None,
        };
        let mut slot = self.0.waiting.lock().unwrap_or_else(|p| p.into_inner());
        match slot.as_ref().map(|w| w.k) {
            None => return Err(NoteError::NotWaiting),
            Some(waiting) if waiting != k => return Err(NoteError::OtherIteration { waiting, given: k }),
            Some(_) => {}
        }
        let w = slot.take().expect("checked");
        let from = if note.is_some() { NoteFrom::Page } else { NoteFrom::Skipped };
        // A request that gave up (timed out) in the meantime took nothing: the note is dropped.
        let _ = w.reply.send((note.clone(), from));
        self.0.shown.send_replace(None);
        Ok(note)
    }

    /// Asks for a note on iteration `k` and waits for it (or the timeout). `question` is what
    /// the terminal shows.
    pub async fn ask(&self, k: u32, question: &str) -> NoteRecord {
        let (note, from) = match self.0.source {
            Source::Page => self.ask_page(k).await,
            Source::Terminal => self.ask_terminal(question).await,
        };
        NoteRecord { k, note, from }
    }

    async fn ask_page(&self, k: u32) -> (Option<String>, NoteFrom) {
        let (tx, rx) = oneshot::channel();
        *self.0.waiting.lock().unwrap_or_else(|p| p.into_inner()) = Some(Waiting { k, reply: tx });
        self.0.shown.send_replace(Some(k));
        let answer = match self.0.timeout {
            Some(t) => tokio::time::timeout(t, rx).await.ok(),
            None => Some(rx.await),
        };
        *self.0.waiting.lock().unwrap_or_else(|p| p.into_inner()) = None;
        self.0.shown.send_replace(None);
        match answer {
            Some(Ok(a)) => a,
            // The sender went away: only when the channel itself is dropped.
            Some(Err(_)) => (None, NoteFrom::Skipped),
            None => (None, NoteFrom::TimedOut),
        }
    }

    async fn ask_terminal(&self, question: &str) -> (Option<String>, NoteFrom) {
        let lines = self.0.lines.get_or_init(|| tokio::sync::Mutex::new(stdin_lines()));
        let mut lines = lines.lock().await;
        let deadline = self.0.timeout.map(|t| tokio::time::Instant::now() + t);
        loop {
            let _ = write!(std::io::stderr(), "{question}");
            let _ = std::io::stderr().flush();
            let line = match deadline {
                Some(d) => match tokio::time::timeout_at(d, lines.recv()).await {
                    Ok(l) => l,
                    Err(_) => {
                        let _ = writeln!(std::io::stderr(), "\n  (no note within the timeout; going on)");
                        return (None, NoteFrom::TimedOut);
                    }
                },
                None => lines.recv().await,
            };
            match line {
                None => {
                    self.0.closed.store(true, Ordering::Relaxed);
                    return (None, NoteFrom::Closed);
                }
                Some(None) => {
                    let _ = writeln!(
                        std::io::stderr(),
                        "  that line is too long (at most {MAX_NOTE_CHARS} characters) or not UTF-8"
                    );
                }
                Some(Some(text)) => match clean(&text) {
                    Ok(Some(note)) => return (Some(note), NoteFrom::Terminal),
                    Ok(None) => return (None, NoteFrom::Skipped),
                    Err(e) => {
                        let _ = writeln!(std::io::stderr(), "  {e}");
                    }
                },
            }
        }
    }
}

/// Starts the thread that reads stdin line by line, each at most [`MAX_LINE_BYTES`] (`None`
/// for a longer one, whose rest is skipped); the channel holds one line, so the thread waits
/// until a request takes it. The channel closes when stdin ends.
fn stdin_lines() -> mpsc::Receiver<Option<String>> {
    let (tx, rx) = mpsc::channel(1);
    std::thread::spawn(move || {
        let stdin = std::io::stdin();
        let mut input = stdin.lock();
        loop {
            match read_bounded_line(&mut input, MAX_LINE_BYTES) {
                Ok(Some(line)) => {
                    if tx.blocking_send(line).is_err() {
                        return;
                    }
                }
                Ok(None) | Err(_) => return,
            }
        }
    });
    rx
}

/// One line of at most `cap` bytes (without its newline): `Ok(Some(None))` for a longer line
/// (read to its end and dropped) or one that is not UTF-8, `Ok(None)` at the end of input.
fn read_bounded_line(input: &mut impl BufRead, cap: usize) -> std::io::Result<Option<Option<String>>> {
    let mut line = Vec::new();
    let mut over = false;
    loop {
        let buf = input.fill_buf()?;
        if buf.is_empty() {
            return Ok((!line.is_empty() || over).then(|| Some(line).filter(|_| !over).and_then(utf8)));
        }
        let (part, done) = match buf.iter().position(|&b| b == b'\n') {
            Some(i) => (&buf[..i], Some(i + 1)),
            None => (buf, None),
        };
        if line.len() + part.len() > cap {
            over = true;
            line.clear();
        } else if !over {
            line.extend_from_slice(part);
        }
        let used = done.unwrap_or(buf.len());
        input.consume(used);
        if done.is_some() {
            return Ok(Some(if over { None } else { utf8(line) }));
        }
    }
}

fn utf8(bytes: Vec<u8>) -> Option<String> {
    String::from_utf8(bytes).ok()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn notes_are_bounded_and_their_controls_escaped() {
        assert_eq!(clean("  \n "), Ok(None));
        assert_eq!(clean("knee\r\ndrags\rhere").unwrap().unwrap(), "knee\ndrags\nhere");
        assert_eq!(clean("a\u{1b}[2Jb\u{202e}c").unwrap().unwrap(), "a\\x1b[2Jb\\u{202e}c");
        assert!(clean(&"x".repeat(MAX_NOTE_CHARS)).unwrap().is_some());
        assert_eq!(clean(&"x".repeat(MAX_NOTE_CHARS + 1)), Err(NoteError::TooLong(MAX_NOTE_CHARS + 1)));
        // Escapes count: 400 ESC characters are 1600 characters shown.
        assert!(matches!(clean(&"\u{1b}".repeat(600)), Err(NoteError::TooLong(2400))));
        assert!(matches!(clean(&"y".repeat(1 << 20)), Err(NoteError::TooLong(_))));
    }

    #[test]
    fn terminal_lines_are_read_bounded() {
        let mut input = std::io::Cursor::new(b"first\nxxxxxxxxxx\nlast".to_vec());
        assert_eq!(read_bounded_line(&mut input, 5).unwrap(), Some(Some("first".into())));
        assert_eq!(read_bounded_line(&mut input, 5).unwrap(), Some(None));
        assert_eq!(read_bounded_line(&mut input, 5).unwrap(), Some(Some("last".into())));
        assert_eq!(read_bounded_line(&mut input, 5).unwrap(), None);
    }

    #[test]
    fn a_page_note_answers_the_iteration_waiting_and_nothing_else() {
        let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
        rt.block_on(async {
            let f = Feedback::new(Source::Page, true, None);
            assert_eq!(f.give(0, Some("early")), Err(NoteError::NotWaiting));
            let asked = tokio::spawn({
                let f = f.clone();
                async move { f.ask(2, "").await }
            });
            while f.waiting().is_none() {
                tokio::task::yield_now().await;
            }
            assert_eq!(f.give(1, Some("wrong")), Err(NoteError::OtherIteration { waiting: 2, given: 1 }));
            assert!(matches!(f.give(2, Some(&"z".repeat(MAX_NOTE_CHARS + 5))), Err(NoteError::TooLong(_))));
            assert_eq!(f.give(2, Some(" drag less ")).unwrap().as_deref(), Some("drag less"));
            let r = asked.await.unwrap();
            assert_eq!(r, NoteRecord { k: 2, note: Some("drag less".into()), from: NoteFrom::Page });
            assert_eq!(f.waiting(), None);
            let timed = Feedback::new(Source::Page, true, Some(Duration::from_millis(20)));
            assert_eq!(timed.ask(0, "").await.from, NoteFrom::TimedOut);
            assert_eq!(Feedback::new(Source::Terminal, true, None).give(0, None), Err(NoteError::NotFromPage));
        });
    }

    #[test]
    fn records_read_back_are_checked() {
        let r = NoteRecord { k: 1, note: Some("a\u{7}b".into()), from: NoteFrom::Page };
        assert_eq!(r.clone().checked(1).unwrap().note.as_deref(), Some("a\\x07b"));
        assert!(r.checked(2).is_err());
        let long = NoteRecord { k: 0, note: Some("q".repeat(MAX_NOTE_CHARS + 1)), from: NoteFrom::Page };
        assert!(long.checked(0).is_err());
    }
}
