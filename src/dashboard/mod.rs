//! The live dashboard (`dycot run --dashboard`, `dycot dashboard RUN_DIR...`): one web page,
//! served by this process, that shows searches as they run and lets a person steer them.
//!
//! The page follows each run's event log (`events.jsonl`, [`watch`]) over Server-Sent Events
//! (`GET /events`: the whole history first, then each event as it is appended), so a page
//! opened late or reloaded shows everything; details (candidate code, attempts, fuzz findings,
//! curves, components, the Analysis) come from the run's files ([`view`]); `GET /state` gives
//! the same as JSON for scripts. A run started with its dashboard takes a person's notes from
//! the page (`POST /api/runs/{r}/feedback`, [`crate::human`]).
//!
//! Security ([`server`]): loopback by default, and then requests must name a loopback host (a
//! page elsewhere cannot reach it through DNS rebinding); any other address needs a token on
//! every request. Everything the page shows that came from an LLM or a run directory is set as
//! text, under a Content-Security-Policy that allows only the binary's own script and style
//! (`assets/`, built in with `include_str!`; no CDN). Run files are read bounded with no link
//! followed; each event stream sends only what its client reads (no buffer per client), and
//! their number is bounded.

pub mod server;
pub mod view;
pub mod watch;

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use crate::human::Feedback;

/// Most runs one dashboard shows.
pub const MAX_RUNS: usize = 16;

/// The environment variable a token for a non-loopback dashboard is read from.
pub const TOKEN_VAR: &str = "DYCOT_DASHBOARD_TOKEN";

/// Shortest token accepted.
pub const MIN_TOKEN_CHARS: usize = 16;

/// How often the run directories' event logs are read for what was appended.
pub const POLL_INTERVAL: Duration = Duration::from_millis(200);

/// One run the dashboard shows.
#[derive(Debug, Clone)]
pub struct Run {
    /// Its directory.
    pub dir: PathBuf,
    /// Where its notes go, for a run this process runs; `None`: the page only shows it.
    pub feedback: Option<Feedback>,
}

/// How to start a dashboard.
#[derive(Debug, Clone)]
pub struct Options {
    /// Address to listen on (`127.0.0.1:0` picks a free loopback port).
    pub listen: String,
    /// The runs shown, side by side.
    pub runs: Vec<Run>,
    /// The token a non-loopback address requires (from [`TOKEN_VAR`]); `None`: one is made
    /// and shown in the URL.
    pub token: Option<String>,
}

/// Why a dashboard could not start.
#[derive(Debug, thiserror::Error)]
pub enum DashboardError {
    /// The address is not `HOST:PORT` with an IP address.
    #[error("--dashboard/--listen `{0}`: not an address like 127.0.0.1:8090")]
    Address(String),
    /// Nothing to show, or too much.
    #[error("a dashboard shows 1 to {MAX_RUNS} runs, not {0}")]
    Runs(usize),
    /// The token given is too short or not printable ASCII.
    #[error("${TOKEN_VAR}: a token is at least {MIN_TOKEN_CHARS} printable ASCII characters without spaces")]
    Token,
    /// The address could not be listened on.
    #[error("listening on {addr}: {error}")]
    Listen {
        /// The address.
        addr: SocketAddr,
        /// The error.
        error: std::io::Error,
    },
}

/// A dashboard serving in the background of this process.
#[derive(Debug)]
pub struct Started {
    /// Where it listens.
    pub addr: SocketAddr,
    /// The URL to open (with the token where one was made).
    pub url: String,
    /// Whether requests need a token.
    pub token_required: bool,
    task: tokio::task::JoinHandle<()>,
}

impl Started {
    /// The line the commands print: `dashboard on http://…` (and where the token came from).
    pub fn line(&self, token_from_env: bool) -> String {
        let from =
            if self.token_required && token_from_env { format!(" (token from ${TOKEN_VAR})") } else { String::new() };
        format!("dashboard on {}{from}", self.url)
    }

    /// Waits until what the run wrote last has reached the pages open (a few log polls):
    /// for a command whose dashboard ends with it.
    pub async fn linger(&self) {
        tokio::time::sleep(POLL_INTERVAL * 4).await;
    }

    /// Stops serving.
    pub fn stop(self) {
        self.task.abort();
    }
}

/// Binds `opts.listen` and serves the dashboard on the current tokio runtime until the
/// process ends (or [`Started::stop`]).
pub async fn start(opts: Options) -> Result<Started, DashboardError> {
    let addr: SocketAddr = opts
        .listen
        .parse()
        .map_err(|_| DashboardError::Address(dycot_interface::text::escape_controls(&opts.listen, false)))?;
    if opts.runs.is_empty() || opts.runs.len() > MAX_RUNS {
        return Err(DashboardError::Runs(opts.runs.len()));
    }
    let token_required = !addr.ip().is_loopback();
    let (token, made) = match (token_required, opts.token) {
        (false, _) => (None, false),
        (true, Some(t)) => {
            if t.chars().count() < MIN_TOKEN_CHARS || !t.chars().all(|c| c.is_ascii_graphic()) {
                return Err(DashboardError::Token);
            }
            (Some(t), false)
        }
        (true, None) => (Some(hex::encode(rand::random::<[u8; 16]>())), true),
    };
    let listener = tokio::net::TcpListener::bind(addr).await.map_err(|error| DashboardError::Listen { addr, error })?;
    let local = listener.local_addr().map_err(|error| DashboardError::Listen { addr, error })?;
    let url = match (&token, made) {
        (Some(t), true) => format!("http://{local}/?token={t}"),
        _ => format!("http://{local}/"),
    };
    let app = Arc::new(server::App::new(opts.runs, token, local));
    let task = tokio::spawn(server::run(listener, app));
    Ok(Started { addr: local, url, token_required, task })
}
