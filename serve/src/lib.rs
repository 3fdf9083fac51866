//! `dycot-serve`: the library behind `dycot serve`, the sandbox as an isolated, multi-tenant HTTP service.
//!
//! Tenants ([`tenants`]) submit reward snippets, which are compiled in the jailed compiler and
//! checked exactly as `dycot reward check` does, evaluate batches of transitions on them
//! (JSON, or the ABI's f32 records), and run PPO trainings as queued jobs ([`jobs`]). Each
//! tenant has its own compile cache, reward store ([`store`]) and sessions, so one tenant can
//! neither read nor detect another's rewards. Every request passes, outermost first: request
//! id, log line and metrics ([`metrics`]); the in-flight bound (`503`); the body limit and
//! read timeout (`413`, `408`); authentication (`401`) and the tenant's token bucket (`429`).
//! Header reads are bounded by hyper's header timeout; a shutdown signal stops accepting and
//! drains in-flight requests for at most the drain timeout.
//!
//! It owns the HTTP surface, tenants, quotas, stored rewards, sessions, the compile queue and
//! training jobs. Compiling and running reward code is `dycot-engine`'s, training is
//! `dycot-ppo`'s; it has no LLM and no search.

#![warn(missing_docs)]
// `!(x > 0.0)` is how settings refuse NaN along with non-positive values.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

pub mod api;
pub mod compile_queue;
mod error;
pub mod jobs;
pub mod metrics;
pub mod store;
pub mod tenants;

use std::collections::HashMap;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use dycot_engine::{CompileLimits, Compiler, Limits, Sandbox};
use dycot_interface::InvalidSettings;
use serde::{Deserialize, Serialize};

pub use error::ServeError;
use tenants::{Quotas, Tenant, Tenants};

/// The service's result.
pub type Result<T, E = ServeError> = std::result::Result<T, E>;

/// Server settings (`--config serve.toml`); command-line flags override them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ServeConfig {
    /// Address to listen on.
    pub listen: String,
    /// Largest request body, bytes (`413` above).
    pub max_body_bytes: usize,
    /// Seconds a client may take to send its request headers.
    pub header_timeout_s: f64,
    /// Seconds a client may take to send its body (`408` after).
    pub body_timeout_s: f64,
    /// Seconds in-flight requests get to finish after a shutdown signal.
    pub drain_timeout_s: f64,
    /// Compiles running at once across tenants (default: the cores).
    pub compile_workers: usize,
    /// Requests in flight at once; more are answered `503` at once.
    pub max_in_flight: usize,
    /// Training jobs running at once across tenants; others wait queued.
    pub job_workers: usize,
    /// Sessions (per-episode `State` kept between calls) per tenant; the least recently used
    /// is dropped beyond.
    pub max_sessions_per_tenant: usize,
    /// Finished jobs remembered per tenant.
    pub max_finished_jobs: usize,
    /// Hex SHA-256 of the token `/metrics` requires (without one, the local tenant's token in
    /// local mode; no access otherwise).
    pub metrics_token_sha256: Option<String>,
    /// The server's maxima: every tenant's quotas are capped by these, and the local tenant
    /// gets them.
    pub max: Quotas,
}

impl Default for ServeConfig {
    fn default() -> Self {
        ServeConfig {
            listen: "127.0.0.1:8080".into(),
            max_body_bytes: 8 << 20,
            header_timeout_s: 10.0,
            body_timeout_s: 30.0,
            drain_timeout_s: 30.0,
            compile_workers: std::thread::available_parallelism().map_or(2, |n| n.get()),
            max_in_flight: 256,
            job_workers: 1,
            max_sessions_per_tenant: 64,
            max_finished_jobs: 100,
            metrics_token_sha256: None,
            max: Quotas::default(),
        }
    }
}

impl ServeConfig {
    /// Reads a config file (TOML), refusing unknown keys and values that cannot work.
    pub fn load(path: &Path) -> Result<ServeConfig> {
        let cfg: ServeConfig =
            dycot_interface::untrusted::read_toml(path, dycot_interface::untrusted::MAX_CONFIG_BYTES)?;
        cfg.validate().map_err(|e| e.within(path.display()))?;
        Ok(cfg)
    }

    fn validate(&self) -> Result<(), InvalidSettings> {
        let secs = [
            ("header_timeout_s", self.header_timeout_s),
            ("body_timeout_s", self.body_timeout_s),
            ("drain_timeout_s", self.drain_timeout_s),
        ];
        for (name, v) in secs {
            if !(v.is_finite() && v > 0.0 && v <= 86_400.0) {
                return Err(InvalidSettings::one(format!("{name} must be between 0 and 86400 seconds, not {v}")));
            }
        }
        if self.max_body_bytes == 0 || self.compile_workers == 0 || self.max_in_flight == 0 || self.job_workers == 0 {
            return Err(InvalidSettings::one(
                "max_body_bytes, compile_workers, max_in_flight and job_workers must be at least 1",
            ));
        }
        if self.max.requests_per_second.is_nan() || self.max.requests_per_second <= 0.0 {
            return Err(InvalidSettings::one("max.requests_per_second must be positive"));
        }
        Ok(())
    }
}

/// One tenant's runtime state.
pub struct TenantState {
    /// Who.
    pub tenant: Tenant,
    /// Its own compiler (and compile cache: a cache hit must not reveal another tenant's code).
    pub compiler: Compiler,
    /// The sandbox its rewards run in (its fuel and memory quotas).
    pub sandbox: Sandbox,
    /// Its rewards by id.
    pub rewards: Mutex<HashMap<String, Arc<store::Reward>>>,
    /// Its sessions.
    pub sessions: Mutex<api::Sessions>,
    /// Its training jobs.
    pub jobs: Mutex<jobs::TenantJobs>,
    /// Its directory in the data dir.
    pub dir: Option<Arc<store::TenantDir>>,
}

/// Everything a request handler can reach.
pub struct App {
    /// Settings.
    pub cfg: ServeConfig,
    /// Tenants by position; [`App::tenant`] finds one by token.
    pub tenants: Vec<TenantState>,
    /// Compiles: per-tenant quotas, the worker pool, served to the tenants in turn.
    pub compiles: Arc<compile_queue::CompileQueue>,
    /// Requests in flight.
    pub in_flight: tokio::sync::Semaphore,
    /// Training jobs running at once.
    pub job_slots: Arc<tokio::sync::Semaphore>,
    /// Counters.
    pub metrics: metrics::Metrics,
    /// Digest of the `/metrics` token.
    pub metrics_digest: Option<String>,
    /// Set once shutdown began: running jobs stop.
    pub shutting_down: std::sync::atomic::AtomicBool,
    /// Where the compile caches live without a data directory: removed with the app.
    _scratch: Option<tempfile::TempDir>,
}

impl App {
    /// The tenant a bearer token belongs to. Every tenant's digest is compared, so the time
    /// taken does not tell which one (or how much of a digest) matched.
    pub fn tenant(&self, token: &str) -> Option<&TenantState> {
        let digest = tenants::digest_of(token);
        let mut found = None;
        for s in &self.tenants {
            if s.tenant.matches(&digest) {
                found = Some(s);
            }
        }
        found
    }
}

/// Where `dycot serve` gets its tenants and data.
#[derive(Debug, Clone, Default)]
pub struct ServeOptions {
    /// Settings.
    pub config: ServeConfig,
    /// The tenants file; `None`: one local tenant (loopback only).
    pub tenants: Option<PathBuf>,
    /// Persistent store.
    pub data_dir: Option<PathBuf>,
    /// The local tenant's token (`None`: a random one, printed).
    pub local_token: Option<String>,
}

/// Builds the application state: tenants, their compilers, sandboxes and stored rewards.
pub fn build(opts: &ServeOptions) -> Result<(Arc<App>, Option<String>)> {
    let cfg = &opts.config;
    cfg.validate()?;
    let (directory, local_token) = match &opts.tenants {
        Some(path) => (Tenants::load(path, &cfg.max)?, None),
        None => {
            let token = opts.local_token.clone().unwrap_or_else(|| {
                use rand::Rng;
                let bytes: [u8; 24] = rand::rng().random();
                hex::encode(bytes)
            });
            (Tenants::local(&token, &cfg.max), Some(token))
        }
    };
    // Without a data directory, compiled modules are cached in a directory of this process's
    // own, removed when the app is dropped.
    let scratch = match opts.data_dir {
        Some(_) => None,
        None => Some(
            tempfile::Builder::new()
                .prefix("dycot-serve-")
                .tempdir()
                .map_err(|error| ServeError::Io { what: "creating the compile cache directory".into(), error })?,
        ),
    };
    let mut states = Vec::new();
    let mut sandboxes: HashMap<(u64, usize), Sandbox> = HashMap::new();
    for t in directory.into_inner() {
        let q = &t.quotas;
        let limits = Limits {
            fuel_per_transition: Some(q.fuel_per_transition),
            memory_bytes: q.memory_bytes,
            ..Limits::default()
        };
        let sandbox = match sandboxes.get(&(q.fuel_per_transition, q.memory_bytes)) {
            Some(s) => s.clone(),
            None => {
                let s = Sandbox::with_pooling(limits, false)?;
                sandboxes.insert((q.fuel_per_transition, q.memory_bytes), s.clone());
                s
            }
        };
        let dir = match &opts.data_dir {
            Some(d) => Some(Arc::new(store::TenantDir::open(d, &t.key(), &t.name).map_err(|error| {
                ServeError::Io { what: format!("opening the data directory of tenant `{}`", t.name), error }
            })?)),
            None => None,
        };
        let cache = match &dir {
            Some(d) => d.cache(),
            // `scratch` exists whenever there is no data directory.
            None => scratch.as_ref().map(|s| s.path().join(t.key())).unwrap_or_default(),
        };
        // Cold AssemblyScript compiles: a warm worker would outlive one tenant's snippet.
        let compiler = Compiler::new(Some(cache), CompileLimits::default()).cold_asc();
        let mut rewards = HashMap::new();
        if let Some(d) = &dir {
            for (meta, wasm) in d.load_all() {
                let Some(env) = meta.env_descriptor() else { continue };
                match sandbox.load_wasm(&wasm, &env, Some(meta.line_map())) {
                    Ok(module) => {
                        rewards.insert(meta.id.clone(), Arc::new(store::Reward { meta, env, module }));
                    }
                    Err(e) => tracing::warn!(reward = %meta.id, error = %e, "skipping a stored reward"),
                }
            }
        }
        states.push(TenantState {
            tenant: t,
            compiler,
            sandbox,
            rewards: Mutex::new(rewards),
            sessions: Mutex::new(api::Sessions::default()),
            jobs: Mutex::new(jobs::TenantJobs::default()),
            dir,
        });
    }
    let metrics_digest = cfg.metrics_token_sha256.clone().or_else(|| local_token.as_deref().map(tenants::hash_token));
    let quotas: Vec<usize> = states.iter().map(|s| s.tenant.quotas.concurrent_compiles as usize).collect();
    let app = App {
        cfg: cfg.clone(),
        compiles: compile_queue::CompileQueue::new(cfg.compile_workers, &quotas),
        tenants: states,
        in_flight: tokio::sync::Semaphore::new(cfg.max_in_flight),
        job_slots: Arc::new(tokio::sync::Semaphore::new(cfg.job_workers)),
        metrics: metrics::Metrics::default(),
        metrics_digest,
        shutting_down: std::sync::atomic::AtomicBool::new(false),
        _scratch: scratch,
    };
    Ok((Arc::new(app), local_token))
}

/// Runs the server until SIGINT or SIGTERM, then drains and returns.
pub async fn serve(opts: ServeOptions) -> Result<()> {
    let addr: SocketAddr = opts.config.listen.parse().map_err(|_| {
        ServeError::Refused(format!(
            "--listen {}: not an address like 127.0.0.1:8080",
            dycot_interface::text::escape_controls(&opts.config.listen, false)
        ))
    })?;
    if opts.tenants.is_none() && !addr.ip().is_loopback() {
        return Err(ServeError::Refused(format!(
            "refusing to listen on {addr} without --tenants: with no tenants file the server has one local tenant \
             and listens on loopback only"
        )));
    }
    let (app, local_token) = build(&opts)?;
    let listener = tokio::net::TcpListener::bind(addr)
        .await
        .map_err(|error| ServeError::Io { what: format!("listening on {addr}"), error })?;
    let local =
        listener.local_addr().map_err(|error| ServeError::Io { what: format!("listening on {addr}"), error })?;
    println!("listening on http://{local}");
    if let Some(token) = &local_token {
        let shown = if opts.local_token.is_some() { "(from DYCOT_SERVE_TOKEN)".to_string() } else { token.clone() };
        println!("no --tenants: one local tenant `local`; bearer token {shown}");
    }
    use std::io::Write as _;
    let _ = std::io::stdout().flush();
    let stop = async {
        use tokio::signal::unix::{signal, SignalKind};
        let (Ok(mut int), Ok(mut term)) = (signal(SignalKind::interrupt()), signal(SignalKind::terminate())) else {
            return std::future::pending().await;
        };
        tokio::select! { _ = int.recv() => {}, _ = term.recv() => {} }
    };
    run(listener, app, stop).await
}

/// Serves `listener` until `stop` resolves, then stops accepting, lets in-flight requests
/// finish within the drain timeout and stops running jobs.
pub async fn run(
    listener: tokio::net::TcpListener,
    app: Arc<App>,
    stop: impl std::future::Future<Output = ()>,
) -> Result<()> {
    use hyper_util::rt::{TokioIo, TokioTimer};
    let router = api::router(app.clone());
    let graceful = hyper_util::server::graceful::GracefulShutdown::new();
    let header_timeout = Duration::from_secs_f64(app.cfg.header_timeout_s);
    tokio::pin!(stop);
    loop {
        let (stream, peer) = tokio::select! {
            accepted = listener.accept() => match accepted {
                Ok(a) => a,
                Err(e) => {
                    tracing::warn!(error = %e, "accept failed");
                    tokio::time::sleep(Duration::from_millis(50)).await;
                    continue;
                }
            },
            _ = &mut stop => break,
        };
        let service = hyper_util::service::TowerToHyperService::new(router.clone());
        let mut builder = hyper::server::conn::http1::Builder::new();
        builder.timer(TokioTimer::new()).header_read_timeout(header_timeout).max_buf_size(64 << 10);
        let conn = builder.serve_connection(TokioIo::new(stream), service);
        let watched = graceful.watch(conn);
        tokio::spawn(async move {
            // A connection that ends in an error (a client that stalls past the header timeout,
            // sends oversized or malformed headers, or resets) is one line, naming the peer;
            // hyper's message names the fault, not the bytes the client sent.
            if let Err(e) = watched.await {
                tracing::info!(%peer, error = %e, "connection ended with an error");
            }
        });
    }
    drop(listener);
    tracing::info!("shutting down: draining in-flight requests");
    app.shutting_down.store(true, std::sync::atomic::Ordering::Relaxed);
    app.compiles.close();
    jobs::stop_all(&app);
    let drain = Duration::from_secs_f64(app.cfg.drain_timeout_s);
    if tokio::time::timeout(drain, graceful.shutdown()).await.is_err() {
        tracing::warn!("drain timeout: closing the remaining connections");
    }
    Ok(())
}
