//! The dashboard's HTTP surface: the page and its assets, `GET /state`, `GET /events` (SSE),
//! an iteration's details, the best episode's GIF, and the feedback endpoints; and the layer
//! every request passes (host or token check, same-origin check of writes, security headers).

use std::convert::Infallible;
use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

use axum::extract::{DefaultBodyLimit, Path, Query, Request, State};
use axum::http::{header, HeaderMap, HeaderValue, Method, StatusCode};
use axum::middleware::{self, Next};
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use serde::Deserialize;
use serde_json::{json, Value};
use sha2::{Digest, Sha256};
use tokio::sync::{watch, OwnedSemaphorePermit, Semaphore};

use super::view::RunFiles;
use super::watch::RunLog;
use super::{Run, POLL_INTERVAL};
use crate::human::{Feedback, NoteError, Source, MAX_NOTE_CHARS};

const INDEX_HTML: &str = include_str!("assets/index.html");
const APP_JS: &str = include_str!("assets/app.js");
const APP_CSS: &str = include_str!("assets/app.css");

/// Event streams open at once; more are answered `503`.
pub const MAX_STREAMS: usize = 32;
/// Connections open at once; more are closed at once.
pub const MAX_CONNECTIONS: usize = 256;
/// Largest request body, bytes.
pub const MAX_BODY_BYTES: usize = 64 << 10;
/// The cookie a token is kept in once a page opened the URL with it.
const COOKIE: &str = "dycot_dashboard";
/// What the page may load and run: its own script, style and images, nothing inline, nothing
/// from elsewhere.
pub const CSP: &str = "default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' data:; \
                       connect-src 'self'; base-uri 'none'; form-action 'none'; frame-ancestors 'none'";

/// One run being shown.
struct Shown {
    log: RunLog,
    files: RunFiles,
    feedback: Option<Feedback>,
}

/// The dashboard's state, shared by every request.
pub struct App {
    runs: Vec<Shown>,
    token_digest: Option<[u8; 32]>,
    port: u16,
    changed: watch::Sender<u64>,
    streams: Arc<Semaphore>,
}

impl App {
    /// The dashboard of `runs`; requests need `token` when one is given; `port` is the port
    /// it listens on (what a loopback `Host` header must name).
    pub fn new(runs: Vec<Run>, token: Option<String>, port: u16) -> Self {
        let runs = runs
            .into_iter()
            .map(|r| Shown { log: RunLog::new(&r.dir), files: RunFiles::new(&r.dir), feedback: r.feedback })
            .collect();
        App {
            runs,
            token_digest: token.map(|t| Sha256::digest(t.as_bytes()).into()),
            port,
            changed: watch::channel(0).0,
            streams: Arc::new(Semaphore::new(MAX_STREAMS)),
        }
    }

    /// Reads every run's log for what was appended; wakes the streams when anything was.
    fn poll(&self) {
        let mut any = false;
        for r in &self.runs {
            any |= r.log.poll();
        }
        if any {
            self.changed.send_modify(|n| *n += 1);
        }
    }

    fn token_ok(&self, presented: &str) -> bool {
        let Some(want) = &self.token_digest else { return true };
        let got: [u8; 32] = Sha256::digest(presented.as_bytes()).into();
        got.iter().zip(want).fold(0u8, |acc, (a, b)| acc | (a ^ b)) == 0
    }

    /// Whether the request may go on: the token (off loopback) or a loopback `Host` (on
    /// it), and, for writes, the same origin.
    fn admit(&self, req: &Request) -> Result<(), Response> {
        let headers = req.headers();
        let host = headers.get(header::HOST).and_then(|h| h.to_str().ok()).unwrap_or("");
        if self.token_digest.is_some() {
            let bearer = headers
                .get(header::AUTHORIZATION)
                .and_then(|h| h.to_str().ok())
                .and_then(|h| h.strip_prefix("Bearer "));
            let cookie = headers
                .get_all(header::COOKIE)
                .iter()
                .filter_map(|h| h.to_str().ok())
                .flat_map(|h| h.split(';'))
                .filter_map(|c| c.trim().strip_prefix(COOKIE).and_then(|v| v.strip_prefix('=')))
                .any(|t| self.token_ok(t));
            let opening = req.method() == Method::GET && req.uri().path() == "/" && query_token(req).is_some();
            if !(cookie || opening || bearer.is_some_and(|t| self.token_ok(t))) {
                let mut r = error(
                    StatusCode::UNAUTHORIZED,
                    "this dashboard needs its token (the URL it printed, or `Authorization: Bearer`)",
                );
                r.headers_mut().insert(header::WWW_AUTHENTICATE, HeaderValue::from_static("Bearer"));
                return Err(r);
            }
        } else {
            let port = self.port;
            let allowed = [format!("127.0.0.1:{port}"), format!("localhost:{port}"), format!("[::1]:{port}")];
            if !allowed.iter().any(|a| a.eq_ignore_ascii_case(host)) {
                return Err(error(
                    StatusCode::FORBIDDEN,
                    "a loopback dashboard answers only requests for a loopback host",
                ));
            }
        }
        if req.method() != Method::GET && req.method() != Method::HEAD {
            let origin_ok = headers
                .get(header::ORIGIN)
                .and_then(|h| h.to_str().ok())
                .is_none_or(|o| o.eq_ignore_ascii_case(&format!("http://{host}")));
            let site_ok = headers
                .get("sec-fetch-site")
                .and_then(|h| h.to_str().ok())
                .is_none_or(|s| s == "same-origin" || s == "none");
            if !(origin_ok && site_ok) {
                return Err(error(StatusCode::FORBIDDEN, "writes come only from the dashboard's own page"));
            }
        }
        Ok(())
    }

    fn run(&self, r: usize) -> Result<&Shown, Response> {
        self.runs.get(r).ok_or_else(|| error(StatusCode::NOT_FOUND, "no such run"))
    }
}

fn query_token(req: &Request) -> Option<String> {
    req.uri().query()?.split('&').find_map(|p| p.strip_prefix("token=")).map(str::to_string)
}

fn error(status: StatusCode, message: &str) -> Response {
    (status, Json(json!({"ok": false, "error": message}))).into_response()
}

/// The router of `app`, with its layer.
pub fn router(app: Arc<App>) -> Router {
    Router::new()
        .route("/", get(index))
        .route("/assets/app.js", get(|| async { asset("text/javascript; charset=utf-8", APP_JS) }))
        .route("/assets/app.css", get(|| async { asset("text/css; charset=utf-8", APP_CSS) }))
        .route("/state", get(state))
        .route("/events", get(events))
        .route("/api/runs/{r}/iterations/{k}", get(iteration))
        .route("/api/runs/{r}/best.gif", get(best_gif))
        .route("/api/runs/{r}/feedback", post(feedback))
        .route("/api/runs/{r}/feedback/wanted", post(wanted))
        .layer(DefaultBodyLimit::max(MAX_BODY_BYTES))
        .layer(middleware::from_fn_with_state(app.clone(), guard))
        .with_state(app)
}

async fn guard(State(app): State<Arc<App>>, req: Request, next: Next) -> Response {
    let mut r = match app.admit(&req) {
        Ok(()) => next.run(req).await,
        Err(r) => r,
    };
    let h = r.headers_mut();
    h.insert(header::CONTENT_SECURITY_POLICY, HeaderValue::from_static(CSP));
    h.insert(header::X_CONTENT_TYPE_OPTIONS, HeaderValue::from_static("nosniff"));
    h.insert(header::X_FRAME_OPTIONS, HeaderValue::from_static("DENY"));
    h.insert(header::REFERRER_POLICY, HeaderValue::from_static("no-referrer"));
    h.insert("cross-origin-resource-policy", HeaderValue::from_static("same-origin"));
    h.entry(header::CACHE_CONTROL).or_insert(HeaderValue::from_static("no-store"));
    r
}

fn asset(kind: &'static str, body: &'static str) -> Response {
    ([(header::CONTENT_TYPE, kind)], body).into_response()
}

#[derive(Deserialize)]
struct IndexQuery {
    token: Option<String>,
}

/// The page; opened with `?token=`, it keeps the token in a cookie and drops it from the URL.
async fn index(State(app): State<Arc<App>>, Query(q): Query<IndexQuery>) -> Response {
    match q.token {
        Some(t) if app.token_digest.is_some() => {
            if !app.token_ok(&t) {
                return error(StatusCode::UNAUTHORIZED, "wrong token");
            }
            let cookie = format!("{COOKIE}={t}; Path=/; HttpOnly; SameSite=Strict");
            let mut r = (StatusCode::SEE_OTHER, [(header::LOCATION, "/")]).into_response();
            if let Ok(v) = HeaderValue::from_str(&cookie) {
                r.headers_mut().insert(header::SET_COOKIE, v);
            }
            r
        }
        _ => asset("text/html; charset=utf-8", INDEX_HTML),
    }
}

/// Every run's summary, `compare`'s table, and where each run's notes stand.
async fn state(State(app): State<Arc<App>>) -> Response {
    let blocking = app.clone();
    let built = tokio::task::spawn_blocking(move || {
        let mut rows = Vec::new();
        let runs: Vec<Value> = blocking
            .runs
            .iter()
            .enumerate()
            .map(|(i, r)| {
                let mut v = r.files.summary(&r.log.values());
                rows.extend(r.files.compare());
                v["index"] = i.into();
                v["log"] = serde_json::to_value(r.log.status()).unwrap_or(Value::Null);
                v["feedback"] = r.feedback.as_ref().map_or(Value::Null, |f| {
                    json!({"accepts": f.source() == Source::Page, "wanted": f.wanted(), "waiting": f.waiting(),
                           "timeout_s": f.timeout().map(|t| t.as_secs_f64())})
                });
                v
            })
            .collect();
        json!({"runs": runs, "compare_table": crate::report::compare_table(&rows), "max_note_chars": MAX_NOTE_CHARS})
    })
    .await;
    match built {
        Ok(v) => Json(v).into_response(),
        Err(_) => error(StatusCode::INTERNAL_SERVER_ERROR, "reading the runs failed"),
    }
}

async fn iteration(State(app): State<Arc<App>>, Path((r, k)): Path<(usize, u32)>) -> Response {
    if let Err(e) = app.run(r) {
        return e;
    }
    let blocking = app.clone();
    match tokio::task::spawn_blocking(move || blocking.runs[r].files.iteration(k)).await {
        Ok(Some(v)) => Json(v).into_response(),
        Ok(None) => error(StatusCode::NOT_FOUND, "no such iteration (yet)"),
        Err(_) => error(StatusCode::INTERNAL_SERVER_ERROR, "reading the iteration failed"),
    }
}

async fn best_gif(State(app): State<Arc<App>>, Path(r): Path<usize>) -> Response {
    let dir = match app.run(r) {
        Ok(s) => s.log.dir().to_path_buf(),
        Err(e) => return e,
    };
    match tokio::task::spawn_blocking(move || crate::report::episode_gif(&dir)).await {
        Ok(Some(gif)) => ([(header::CONTENT_TYPE, "image/gif")], gif).into_response(),
        _ => error(StatusCode::NOT_FOUND, "no episode GIF (yet)"),
    }
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct NoteBody {
    k: u32,
    note: Option<String>,
}

/// A person's note for the iteration waiting (`note: null` goes on without one).
async fn feedback(State(app): State<Arc<App>>, Path(r): Path<usize>, Json(body): Json<NoteBody>) -> Response {
    let run = match app.run(r) {
        Ok(s) => s,
        Err(e) => return e,
    };
    let Some(f) = &run.feedback else {
        return error(
            StatusCode::CONFLICT,
            "this dashboard only shows this run; its notes go to the dashboard of the `dycot run` that runs it",
        );
    };
    match f.give(body.k, body.note.as_deref()) {
        Ok(note) => Json(json!({"ok": true, "note": note})).into_response(),
        Err(e @ NoteError::TooLong(_)) => error(StatusCode::PAYLOAD_TOO_LARGE, &e.to_string()),
        Err(e) => error(StatusCode::CONFLICT, &e.to_string()),
    }
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct WantedBody {
    on: bool,
}

/// Turns asking for a note after each iteration on or off (the page's button).
async fn wanted(State(app): State<Arc<App>>, Path(r): Path<usize>, Json(body): Json<WantedBody>) -> Response {
    let run = match app.run(r) {
        Ok(s) => s,
        Err(e) => return e,
    };
    match &run.feedback {
        Some(f) if f.source() == Source::Page => {
            f.set_wanted(body.on);
            Json(json!({"ok": true, "wanted": f.wanted()})).into_response()
        }
        _ => error(StatusCode::CONFLICT, "this run takes no notes from this page"),
    }
}

#[derive(Deserialize)]
struct EventsQuery {
    run: Option<usize>,
}

/// Where one event stream stands: the next event of each run it follows.
struct Cursor {
    app: Arc<App>,
    only: Option<usize>,
    next: Vec<usize>,
    generations: Vec<u64>,
    turn: usize,
    rx: watch::Receiver<u64>,
    _permit: OwnedSemaphorePermit,
}

impl Cursor {
    fn id(&self) -> String {
        self.next.iter().map(usize::to_string).collect::<Vec<_>>().join(".")
    }

    /// The next event of the runs followed, taking turns between them.
    fn take(&mut self) -> Option<Event> {
        let n = self.app.runs.len();
        for step in 0..n {
            let r = (self.turn + step) % n;
            if self.only.is_some_and(|o| o != r) {
                continue;
            }
            let (generation, got) = self.app.runs[r].log.events(self.next[r], 1);
            if generation != self.generations[r] {
                self.generations[r] = generation;
                self.next[r] = 0;
                self.turn = r + 1;
                return Some(Event::default().event("reset").id(self.id()).data(format!("{{\"run\":{r}}}")));
            }
            if let Some(e) = got.first() {
                let seq = self.next[r];
                self.next[r] += 1;
                self.turn = r + 1;
                return Some(
                    Event::default()
                        .event("run")
                        .id(self.id())
                        .data(format!("{{\"run\":{r},\"seq\":{seq},\"e\":{e}}}")),
                );
            }
        }
        None
    }
}

/// `GET /events`: every event of every run (or of `?run=R`) from the start, or from the
/// `Last-Event-ID` the browser sends when it reconnects, then each new one.
async fn events(State(app): State<Arc<App>>, Query(q): Query<EventsQuery>, headers: HeaderMap) -> Response {
    if q.run.is_some_and(|r| r >= app.runs.len()) {
        return error(StatusCode::NOT_FOUND, "no such run");
    }
    let Ok(permit) = app.streams.clone().try_acquire_owned() else {
        return error(StatusCode::SERVICE_UNAVAILABLE, "too many event streams are open");
    };
    let n = app.runs.len();
    let next = headers
        .get("last-event-id")
        .and_then(|h| h.to_str().ok())
        .map(|id| id.split('.').map(str::parse::<usize>).collect::<Result<Vec<_>, _>>())
        .and_then(Result::ok)
        .filter(|v| v.len() == n)
        .unwrap_or_else(|| vec![0; n]);
    let generations = app.runs.iter().map(|r| r.log.status().generation).collect();
    let cursor = Cursor { rx: app.changed.subscribe(), app, only: q.run, next, generations, turn: 0, _permit: permit };
    let stream = futures_util::stream::unfold(cursor, |mut c| async move {
        loop {
            c.rx.borrow_and_update();
            if let Some(e) = c.take() {
                return Some((Ok::<_, Infallible>(e), c));
            }
            if c.rx.changed().await.is_err() {
                return None;
            }
        }
    });
    Sse::new(stream).keep_alive(KeepAlive::new().interval(Duration::from_secs(10))).into_response()
}

/// Aborts a task when dropped (the log poller ends with the server).
struct AbortOnDrop(tokio::task::JoinHandle<()>);

impl Drop for AbortOnDrop {
    fn drop(&mut self) {
        self.0.abort();
    }
}

/// Serves `listener` (and reads the run logs) until the task is dropped.
pub async fn run(listener: tokio::net::TcpListener, app: Arc<App>) {
    use hyper_util::rt::{TokioIo, TokioTimer};
    let poller = app.clone();
    let _poller = AbortOnDrop(tokio::spawn(async move {
        loop {
            let a = poller.clone();
            if tokio::task::spawn_blocking(move || a.poll()).await.is_err() {
                return;
            }
            tokio::time::sleep(POLL_INTERVAL).await;
        }
    }));
    let router = router(app);
    let connections = Arc::new(Semaphore::new(MAX_CONNECTIONS));
    loop {
        let (stream, _peer): (_, SocketAddr) = match listener.accept().await {
            Ok(a) => a,
            Err(_) => {
                tokio::time::sleep(Duration::from_millis(50)).await;
                continue;
            }
        };
        let Ok(permit) = connections.clone().try_acquire_owned() else { continue };
        let service = hyper_util::service::TowerToHyperService::new(router.clone());
        let mut builder = hyper::server::conn::http1::Builder::new();
        builder.timer(TokioTimer::new()).header_read_timeout(Duration::from_secs(10)).max_buf_size(64 << 10);
        let conn = builder.serve_connection(TokioIo::new(stream), service);
        tokio::spawn(async move {
            let _ = conn.await;
            drop(permit);
        });
    }
}
