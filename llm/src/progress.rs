//! What a person sees while a model generates: on a terminal, one live line per call in
//! flight (stage, tokens so far of the most, tokens/s; for servers, which report no tokens
//! until they answer, the seconds waited); otherwise one line per finished call.

use std::io::IsTerminal;
use std::sync::Arc;
use std::time::{Duration, Instant};

use indicatif::{MultiProgress, ProgressBar, ProgressDrawTarget, ProgressStyle};

use super::{Request, Response};

/// Called from the generating thread with the number of tokens generated so far.
#[derive(Clone)]
pub struct TokenObserver(Arc<dyn Fn(u32) + Send + Sync>);

impl TokenObserver {
    /// Reports `n` tokens generated so far.
    pub fn tokens(&self, n: u32) {
        (self.0)(n)
    }
}

impl std::fmt::Debug for TokenObserver {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("TokenObserver")
    }
}

/// The progress display of one run (shared by its concurrent calls).
#[derive(Debug)]
pub struct Progress {
    live: Option<MultiProgress>,
}

impl Progress {
    /// Live lines when stderr is a terminal, finished-call lines otherwise.
    pub fn for_stderr() -> Arc<Self> {
        let live =
            std::io::stderr().is_terminal().then(|| MultiProgress::with_draw_target(ProgressDrawTarget::stderr()));
        Arc::new(Progress { live })
    }

    /// Lines only (no live display), whatever stderr is.
    pub fn lines() -> Arc<Self> {
        Arc::new(Progress { live: None })
    }

    /// Prints a line above the live display (or plainly without one).
    pub fn say(&self, line: &str) {
        match &self.live {
            Some(m) => {
                let _ = m.println(line);
            }
            None => {
                use std::io::Write;
                let _ = writeln!(std::io::stderr(), "{line}");
            }
        }
    }

    /// A call starting; `counts_tokens` when the backend reports tokens as they come.
    pub fn start(self: &Arc<Self>, req: &Request, counts_tokens: bool) -> Call {
        let label = label(req);
        let bar = self.live.as_ref().map(|m| {
            let bar = if counts_tokens {
                let b = ProgressBar::new(u64::from(req.max_tokens));
                b.set_style(
                    ProgressStyle::with_template("  {prefix:<16} {bar:24} {pos}/{len} tokens, {per_sec} ({elapsed})")
                        .expect("template"),
                );
                b
            } else {
                let b = ProgressBar::new_spinner();
                b.set_style(
                    ProgressStyle::with_template("  {prefix:<16} {spinner} waiting for {msg} ({elapsed})")
                        .expect("template"),
                );
                b.set_message(req.model.clone());
                b.enable_steady_tick(Duration::from_millis(200));
                b
            };
            b_prefix(&bar, &label);
            m.add(bar)
        });
        Call { progress: self.clone(), bar, label, started: Instant::now() }
    }
}

fn b_prefix(bar: &ProgressBar, label: &str) {
    bar.set_prefix(label.to_string());
}

/// `think`, `code 2`, `repair 1` (stage and candidate).
fn label(req: &Request) -> String {
    let stage = req.role.as_str();
    match req.tag.candidate {
        Some(j) => format!("{stage} {j}"),
        None => stage.to_string(),
    }
}

/// One call in flight.
#[derive(Debug)]
pub struct Call {
    progress: Arc<Progress>,
    bar: Option<ProgressBar>,
    label: String,
    started: Instant,
}

impl Call {
    /// The observer a backend that counts tokens reports to.
    pub fn observer(&self) -> TokenObserver {
        let bar = self.bar.clone();
        TokenObserver(Arc::new(move |n| {
            if let Some(b) = &bar {
                b.set_position(u64::from(n));
            }
        }))
    }

    /// The call ended: the live line goes; without one, a line says what it took.
    pub fn finish(self, result: Result<&Response, &super::LlmError>) {
        let secs = self.started.elapsed().as_secs_f64();
        if let Some(b) = &self.bar {
            b.finish_and_clear();
            return;
        }
        let line = match result {
            Ok(r) => format!(
                "    {}: {} tokens in {secs:.1} s ({:.1} tokens/s, {})",
                self.label,
                r.completion_tokens,
                f64::from(r.completion_tokens) / secs.max(1e-9),
                r.model
            ),
            Err(e) => format!("    {}: failed after {secs:.1} s ({})", self.label, e.kind()),
        };
        self.progress.say(&line);
    }
}
