//! The dashboard's HTTP surface: the page and its assets, `GET /state`, `GET /events` (SSE),
//! an iteration's details, the best episode's GIF, and the feedback endpoints; and the layer
//! every request passes (host or token check, same-origin check of writes, security headers).

use std::collections::HashMap;
use std::convert::Infallible;
use std::future::Future;
use std::net::{IpAddr, SocketAddr};
use std::pin::Pin;
use std::sync::{Arc, Mutex};
use std::task::{Context, Poll};
use std::time::Duration;

use axum::extract::{DefaultBodyLimit, Path, Query, Request, State};
use axum::http::{header, HeaderMap, HeaderValue, Method, StatusCode};
use axum::middleware::{self, Next};
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Extension, Json, Router};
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
/// Event streams open at once from one client address; more are answered `503`.
pub const MAX_STREAMS_PER_IP: usize = 8;
/// Connections open at once; more are closed at once.
pub const MAX_CONNECTIONS: usize = 256;
/// Connections open at once from one client address; more are closed at once.
pub const MAX_CONNECTIONS_PER_IP: usize = 32;
/// Requests that read run files (`/state`, an iteration) served at once; more are answered
/// `503` (each is bounded in memory, so this bounds them all together).
pub const MAX_HEAVY_REQUESTS: usize = 4;
/// Longest a request may take, its body read included (event streams excepted): `408`.
pub const REQUEST_TIMEOUT: Duration = Duration::from_secs(30);
/// Longest a client may leave what is sent to it unread before its connection is closed.
pub const WRITE_TIMEOUT: Duration = Duration::from_secs(30);
/// Largest request body, bytes.
pub const MAX_BODY_BYTES: usize = 64 << 10;
/// The cookie a token is kept in once a page opened the URL with it.
const COOKIE: &str = "dycot_dashboard";
/// What the page may load and run: its own script, style and images, nothing inline, nothing
/// from elsewhere.
pub const CSP: &str = "default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self'; \
                       connect-src 'self'; base-uri 'none'; form-action 'none'; frame-ancestors 'none'";

/// One run being shown.
struct Shown {
    log: RunLog,
    files: RunFiles,
    feedback: Option<Feedback>,
}

/// What one dashboard serves at once, and how long it waits.
#[derive(Debug, Clone)]
pub struct Limits {
    /// [`MAX_CONNECTIONS`].
    pub connections: usize,
    /// [`MAX_CONNECTIONS_PER_IP`].
    pub connections_per_ip: usize,
    /// [`MAX_STREAMS`].
    pub streams: usize,
    /// [`MAX_STREAMS_PER_IP`].
    pub streams_per_ip: usize,
    /// [`MAX_HEAVY_REQUESTS`].
    pub heavy: usize,
    /// [`REQUEST_TIMEOUT`].
    pub request_timeout: Duration,
    /// [`WRITE_TIMEOUT`].
    pub write_timeout: Duration,
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            connections: MAX_CONNECTIONS,
            connections_per_ip: MAX_CONNECTIONS_PER_IP,
            streams: MAX_STREAMS,
            streams_per_ip: MAX_STREAMS_PER_IP,
            heavy: MAX_HEAVY_REQUESTS,
            request_timeout: REQUEST_TIMEOUT,
            write_timeout: WRITE_TIMEOUT,
        }
    }
}

/// Counts per client address, each count released by dropping its [`Counted`].
#[derive(Default, Clone)]
struct PerIp(Arc<Mutex<HashMap<IpAddr, usize>>>);

/// One count of a [`PerIp`].
struct Counted(PerIp, IpAddr);

impl PerIp {
    /// One more for `ip`, unless it has `max` already.
    fn take(&self, ip: IpAddr, max: usize) -> Option<Counted> {
        let mut m = self.0.lock().unwrap_or_else(|p| p.into_inner());
        let n = m.entry(ip).or_insert(0);
        if *n >= max {
            return None;
        }
        *n += 1;
        Some(Counted(self.clone(), ip))
    }
}

impl Drop for Counted {
    fn drop(&mut self) {
        let mut m = (self.0).0.lock().unwrap_or_else(|p| p.into_inner());
        if let Some(n) = m.get_mut(&self.1) {
            *n -= 1;
            if *n == 0 {
                m.remove(&self.1);
            }
        }
    }
}

/// The client's address, set on each request by [`run`].
#[derive(Debug, Clone, Copy)]
struct Peer(IpAddr);

/// The dashboard's state, shared by every request.
pub struct App {
    runs: Vec<Shown>,
    token_digest: Option<[u8; 32]>,
    local: SocketAddr,
    changed: watch::Sender<u64>,
    limits: Limits,
    streams: Arc<Semaphore>,
    streams_per_ip: PerIp,
    heavy: Arc<Semaphore>,
}

impl App {
    /// The dashboard of `runs`; requests need `token` when one is given; `local` is the
    /// address it listens on (a loopback `Host` header must name its port).
    pub fn new(runs: Vec<Run>, token: Option<String>, local: SocketAddr) -> Self {
        let runs = runs
            .into_iter()
            .map(|r| Shown { log: RunLog::new(&r.dir), files: RunFiles::new(&r.dir), feedback: r.feedback })
            .collect();
        App {
            runs,
            token_digest: token.map(|t| Sha256::digest(t.as_bytes()).into()),
            local,
            changed: watch::channel(0).0,
            limits: Limits::default(),
            streams: Arc::new(Semaphore::new(MAX_STREAMS)),
            streams_per_ip: PerIp::default(),
            heavy: Arc::new(Semaphore::new(MAX_HEAVY_REQUESTS)),
        }
    }

    /// The same with other limits (tests use small ones).
    pub fn with_limits(mut self, limits: Limits) -> Self {
        self.streams = Arc::new(Semaphore::new(limits.streams));
        self.heavy = Arc::new(Semaphore::new(limits.heavy));
        self.limits = limits;
        self
    }

    /// Reads the run logs now (what the server's poller does every [`POLL_INTERVAL`]).
    pub fn poll_now(&self) {
        self.poll();
    }

    /// A slot for a request that reads run files, or `503`.
    fn heavy(&self) -> Result<OwnedSemaphorePermit, Response> {
        self.heavy
            .clone()
            .try_acquire_owned()
            .map_err(|_| error(StatusCode::SERVICE_UNAVAILABLE, "busy: too many requests read the runs now; try again"))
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
            let port = self.local.port();
            let allowed = [
                format!("127.0.0.1:{port}"),
                format!("localhost:{port}"),
                format!("[::1]:{port}"),
                self.local.to_string(),
            ];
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
        // An event stream lasts; every other request, its body read included, has a time.
        Ok(()) if req.uri().path() == "/events" => next.run(req).await,
        Ok(()) => match tokio::time::timeout(app.limits.request_timeout, next.run(req)).await {
            Ok(r) => r,
            Err(_) => {
                let mut r = error(StatusCode::REQUEST_TIMEOUT, "the request took too long");
                r.headers_mut().insert(header::CONNECTION, HeaderValue::from_static("close"));
                r
            }
        },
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
    let permit = match app.heavy() {
        Ok(p) => p,
        Err(e) => return e,
    };
    let blocking = app.clone();
    let built = tokio::task::spawn_blocking(move || {
        let _permit = permit;
        let mut rows = Vec::new();
        let runs: Vec<Value> = blocking
            .runs
            .iter()
            .enumerate()
            .map(|(i, r)| {
                let mut v = r.files.summary(&r.log.live());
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
    let permit = match app.heavy() {
        Ok(p) => p,
        Err(e) => return e,
    };
    let blocking = app.clone();
    // The permit goes with the work: a client that leaves does not free its slot early.
    let work = move || {
        let _permit = permit;
        blocking.runs[r].files.iteration(k)
    };
    match tokio::task::spawn_blocking(work).await {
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
    /// Where to go on from, as `Last-Event-ID` (for a page that opens a new stream itself).
    last: Option<String>,
}

/// Where one event stream stands: the next event of each run it follows.
struct Cursor {
    app: Arc<App>,
    only: Option<usize>,
    next: Vec<usize>,
    generations: Vec<u64>,
    turn: usize,
    rx: watch::Receiver<u64>,
    _permit: (OwnedSemaphorePermit, Option<Counted>),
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
async fn events(
    State(app): State<Arc<App>>,
    Query(q): Query<EventsQuery>,
    peer: Option<Extension<Peer>>,
    headers: HeaderMap,
) -> Response {
    if q.run.is_some_and(|r| r >= app.runs.len()) {
        return error(StatusCode::NOT_FOUND, "no such run");
    }
    let mine = match peer {
        Some(Extension(Peer(ip))) => match app.streams_per_ip.take(ip, app.limits.streams_per_ip) {
            Some(c) => Some(c),
            None => return error(StatusCode::SERVICE_UNAVAILABLE, "too many event streams are open from this address"),
        },
        None => None,
    };
    let Ok(permit) = app.streams.clone().try_acquire_owned() else {
        return error(StatusCode::SERVICE_UNAVAILABLE, "too many event streams are open");
    };
    let n = app.runs.len();
    let next = headers
        .get("last-event-id")
        .and_then(|h| h.to_str().ok())
        .or(q.last.as_deref())
        .map(|id| id.split('.').map(str::parse::<usize>).collect::<Result<Vec<_>, _>>())
        .and_then(Result::ok)
        .filter(|v| v.len() == n)
        .unwrap_or_else(|| vec![0; n]);
    let generations = app.runs.iter().map(|r| r.log.status().generation).collect();
    let cursor =
        Cursor { rx: app.changed.subscribe(), app, only: q.run, next, generations, turn: 0, _permit: (permit, mine) };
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
    let limits = app.limits.clone();
    let router = router(app);
    let connections = Arc::new(Semaphore::new(limits.connections));
    let per_ip = PerIp::default();
    loop {
        let (stream, peer): (_, SocketAddr) = match listener.accept().await {
            Ok(a) => a,
            Err(_) => {
                tokio::time::sleep(Duration::from_millis(50)).await;
                continue;
            }
        };
        // One address cannot take every slot: the others keep room.
        let Some(mine) = per_ip.take(peer.ip(), limits.connections_per_ip) else { continue };
        let Ok(permit) = connections.clone().try_acquire_owned() else { continue };
        let service = hyper_util::service::TowerToHyperService::new(router.clone().layer(Extension(Peer(peer.ip()))));
        let mut builder = hyper::server::conn::http1::Builder::new();
        builder.timer(TokioTimer::new()).header_read_timeout(Duration::from_secs(10)).max_buf_size(64 << 10);
        let io = WriteTimeout { io: stream, timeout: limits.write_timeout, stalled: None };
        let conn = builder.serve_connection(TokioIo::new(io), service);
        tokio::spawn(async move {
            let _ = conn.await;
            drop((permit, mine));
        });
    }
}

/// A connection whose writes fail once the client has left them waiting for
/// [`Limits::write_timeout`] (a client that does not read loses its connection, and its
/// event stream's slot).
struct WriteTimeout {
    io: tokio::net::TcpStream,
    timeout: Duration,
    stalled: Option<Pin<Box<tokio::time::Sleep>>>,
}

impl WriteTimeout {
    fn timed<T>(&mut self, cx: &mut Context<'_>, r: Poll<std::io::Result<T>>) -> Poll<std::io::Result<T>> {
        match r {
            Poll::Pending => {
                let timeout = self.timeout;
                let stalled = self.stalled.get_or_insert_with(|| Box::pin(tokio::time::sleep(timeout)));
                if stalled.as_mut().poll(cx).is_ready() {
                    return Poll::Ready(Err(std::io::Error::new(
                        std::io::ErrorKind::TimedOut,
                        "the client does not read what is sent",
                    )));
                }
                Poll::Pending
            }
            done => {
                self.stalled = None;
                done
            }
        }
    }
}

impl tokio::io::AsyncRead for WriteTimeout {
    fn poll_read(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut tokio::io::ReadBuf<'_>,
    ) -> Poll<std::io::Result<()>> {
        Pin::new(&mut self.io).poll_read(cx, buf)
    }
}

impl tokio::io::AsyncWrite for WriteTimeout {
    fn poll_write(mut self: Pin<&mut Self>, cx: &mut Context<'_>, buf: &[u8]) -> Poll<std::io::Result<usize>> {
        let r = Pin::new(&mut self.io).poll_write(cx, buf);
        self.timed(cx, r)
    }

    fn poll_write_vectored(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[std::io::IoSlice<'_>],
    ) -> Poll<std::io::Result<usize>> {
        let r = Pin::new(&mut self.io).poll_write_vectored(cx, bufs);
        self.timed(cx, r)
    }

    fn is_write_vectored(&self) -> bool {
        self.io.is_write_vectored()
    }

    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        let r = Pin::new(&mut self.io).poll_flush(cx);
        self.timed(cx, r)
    }

    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        Pin::new(&mut self.io).poll_shutdown(cx)
    }
}
