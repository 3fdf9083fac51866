//! A client of Ray's Jobs REST API, the interface Ray's own `JobSubmissionClient` speaks to a
//! cluster's dashboard (`http://HEAD:8265`): the version, the cluster's CPUs, package upload
//! (a zip the job gets as its `runtime_env.working_dir`), submit, status, logs and stop.
//!
//! Owns: the HTTP exchanges, the token (Ray 2.52+'s bearer token, from `RAY_AUTH_TOKEN`,
//! `RAY_AUTH_TOKEN_PATH` or `~/.ray/auth_token`, never printed), content-addressed packages and
//! the typed errors. Everything a cluster answers is untrusted: bodies are read up to a cap,
//! parsed into typed values, and quoted in errors only as one short, escaped line. Redirects
//! are not followed (a redirect would carry the token elsewhere).
//!
//! [`local::LocalHead`] starts a one-node head on loopback for tests and benchmarks.
//!
//! Does not own: what a job runs or what its logs mean (the `dycot` host's executor), nor any
//! scheduling, retry or placement: Ray does those.

mod error;
pub mod local;
mod package;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Duration;

use serde::{Deserialize, Serialize};

pub use error::RayError;
pub use package::Package;

/// The environment variable Ray's CLI and SDK read the cluster's address from.
pub const ADDRESS_VAR: &str = "RAY_ADDRESS";

/// Cap of a JSON answer other than logs, bytes.
const MAX_ANSWER_BYTES: usize = 1 << 20;
/// Cap of a job's logs, bytes.
pub const MAX_LOG_BYTES: usize = 64 << 20;

/// A cluster's dashboard address, normalised to `scheme://host:port` without a trailing slash.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Address(String);

impl Address {
    /// Parses `http://HEAD:8265`, `https://…` or a bare `HEAD:8265` (taken as http).
    pub fn parse(text: &str) -> Result<Address, RayError> {
        let bad =
            |detail: &str| RayError::BadAddress { address: error::excerpt(text.as_bytes()), detail: detail.into() };
        let text = text.trim();
        if text.starts_with("ray://") {
            return Err(bad("that is a Ray Client address; the Jobs API is the dashboard's, http://HEAD:8265"));
        }
        let full = if text.contains("://") { text.to_string() } else { format!("http://{text}") };
        let url = reqwest::Url::parse(&full).map_err(|e| bad(&e.to_string()))?;
        if !matches!(url.scheme(), "http" | "https") {
            return Err(bad("the scheme must be http or https"));
        }
        if url.host_str().is_none() || !url.username().is_empty() || url.password().is_some() {
            return Err(bad("expected scheme://host:port (a token goes in RAY_AUTH_TOKEN, not the address)"));
        }
        if url.query().is_some() || url.fragment().is_some() || !matches!(url.path(), "" | "/") {
            return Err(bad("expected scheme://host:port with no path"));
        }
        Ok(Address(url.as_str().trim_end_matches('/').to_string()))
    }

    /// The address as text.
    pub fn as_str(&self) -> &str {
        &self.0
    }

    /// Whether requests go unencrypted (`http://`) to a host other than this machine's
    /// loopback, where a token can be read on the way.
    pub fn is_plain_http_to_another_host(&self) -> bool {
        let Ok(url) = reqwest::Url::parse(&self.0) else { return true };
        let host = url.host_str().unwrap_or_default().trim_start_matches('[').trim_end_matches(']');
        let loopback = host == "localhost" || host.parse::<std::net::IpAddr>().is_ok_and(|ip| ip.is_loopback());
        url.scheme() == "http" && !loopback
    }
}

impl std::fmt::Display for Address {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

/// A cluster's bearer token. Its `Debug` does not show it.
#[derive(Clone, PartialEq, Eq)]
pub struct Token(String);

impl std::fmt::Debug for Token {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Token(..)")
    }
}

impl Token {
    /// A token from its text.
    pub fn new(text: impl Into<String>) -> Token {
        Token(text.into().trim().to_string())
    }

    /// The token where Ray looks for it: `RAY_AUTH_TOKEN`, then the file `RAY_AUTH_TOKEN_PATH`
    /// names, then `~/.ray/auth_token`; `None` when none is set.
    pub fn from_env() -> Result<Option<Token>, RayError> {
        if let Some(t) = std::env::var("RAY_AUTH_TOKEN").ok().filter(|t| !t.trim().is_empty()) {
            return Ok(Some(Token::new(t)));
        }
        if let Some(p) = std::env::var_os("RAY_AUTH_TOKEN_PATH").filter(|p| !p.is_empty()) {
            return read_token(Path::new(&p)).map(Some);
        }
        let default = std::env::var_os("HOME").map(|h| PathBuf::from(h).join(".ray/auth_token"));
        match default {
            Some(p) if p.is_file() => read_token(&p).map(Some),
            _ => Ok(None),
        }
    }
}

fn read_token(path: &Path) -> Result<Token, RayError> {
    use std::io::Read;
    let bad = |detail: String| RayError::Token { file: path.display().to_string(), detail };
    let mut text = String::new();
    std::fs::File::open(path).and_then(|f| f.take(4096).read_to_string(&mut text)).map_err(|e| bad(e.to_string()))?;
    let t = text.trim();
    if t.is_empty() || t.len() >= 4096 || t.chars().any(|c| c.is_control()) {
        return Err(bad("expected one line holding the token".into()));
    }
    Ok(Token::new(t))
}

/// What `GET /api/version` says.
#[derive(Debug, Clone, Deserialize)]
pub struct Version {
    /// The Jobs API's version.
    pub version: String,
    /// Ray's version.
    pub ray_version: String,
}

/// A cluster's CPUs, from the autoscaler's load report.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Cpus {
    /// CPUs in use.
    pub used: f64,
    /// CPUs of all live nodes.
    pub total: f64,
}

impl Cpus {
    /// CPUs not in use.
    pub fn free(&self) -> f64 {
        (self.total - self.used).max(0.0)
    }
}

/// A job's state as Ray reports it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "SCREAMING_SNAKE_CASE")]
pub enum JobStatus {
    /// Waiting for resources or for its runtime env.
    Pending,
    /// Its entrypoint runs.
    Running,
    /// Stopped by a user.
    Stopped,
    /// Its entrypoint exited with status 0.
    Succeeded,
    /// Its entrypoint failed, or its runtime env or driver did.
    Failed,
}

impl JobStatus {
    /// Whether the job has ended.
    pub fn is_terminal(self) -> bool {
        matches!(self, JobStatus::Stopped | JobStatus::Succeeded | JobStatus::Failed)
    }
}

/// What `GET /api/jobs/{id}` says of a job (the fields this client reads).
#[derive(Debug, Clone, Deserialize)]
pub struct JobInfo {
    /// Its state.
    pub status: JobStatus,
    /// Ray's message about that state (cluster text: quote it only escaped).
    #[serde(default)]
    pub message: Option<String>,
    /// Ray's failure class (`runtime_env_setup_failed`, …).
    #[serde(default)]
    pub error_type: Option<String>,
    /// The entrypoint's exit status, once it exited.
    #[serde(default)]
    pub driver_exit_code: Option<i64>,
    /// The metadata it was submitted with.
    #[serde(default)]
    pub metadata: Option<BTreeMap<String, String>>,
    /// Its submission id.
    #[serde(default)]
    pub submission_id: Option<String>,
}

/// A job to submit (`POST /api/jobs/`).
#[derive(Debug, Clone, Serialize)]
pub struct JobRequest {
    /// The shell command the job runs, in its working dir.
    pub entrypoint: String,
    /// The job's id, chosen by the caller so that a retried submission finds the first.
    pub submission_id: String,
    /// The runtime env (the uploaded package as `working_dir`, environment variables).
    pub runtime_env: RuntimeEnv,
    /// Free-form labels, shown by Ray's dashboard.
    pub metadata: BTreeMap<String, String>,
    /// CPUs the entrypoint reserves.
    pub entrypoint_num_cpus: f64,
}

/// The part of Ray's runtime env a job uses.
#[derive(Debug, Clone, Serialize)]
pub struct RuntimeEnv {
    /// A package URI from [`JobsClient::upload`].
    pub working_dir: String,
    /// Environment variables of the entrypoint.
    #[serde(skip_serializing_if = "BTreeMap::is_empty")]
    pub env_vars: BTreeMap<String, String>,
}

/// A connection to one cluster's Jobs API.
#[derive(Debug, Clone)]
pub struct JobsClient {
    http: reqwest::Client,
    address: Address,
    token: Option<Token>,
}

impl JobsClient {
    /// A client of the cluster at `address`, authenticating with `token` when given.
    pub fn new(address: Address, token: Option<Token>) -> Result<JobsClient, RayError> {
        let http = reqwest::Client::builder()
            .connect_timeout(Duration::from_secs(5))
            .timeout(Duration::from_secs(120))
            .redirect(reqwest::redirect::Policy::none())
            .build()
            .map_err(|e| RayError::Unreachable { address: address.to_string(), detail: e.to_string() })?;
        Ok(JobsClient { http, address, token })
    }

    /// The cluster's address.
    pub fn address(&self) -> &Address {
        &self.address
    }

    /// `GET /api/version`.
    pub async fn version(&self) -> Result<Version, RayError> {
        let what = "GET /api/version";
        let body = self.send(self.http.get(self.url("/api/version")), what, MAX_ANSWER_BYTES).await?;
        self.parse(&body, what)
    }

    /// The cluster's CPUs (`GET /api/cluster_status`).
    pub async fn cpus(&self) -> Result<Cpus, RayError> {
        let what = "GET /api/cluster_status";
        let body = self.send(self.http.get(self.url("/api/cluster_status")), what, MAX_ANSWER_BYTES).await?;
        let v: serde_json::Value = self.parse(&body, what)?;
        let cpu = &v["data"]["clusterStatus"]["loadMetricsReport"]["usage"]["CPU"];
        match (cpu[0].as_f64(), cpu[1].as_f64()) {
            (Some(used), Some(total)) if used.is_finite() && total.is_finite() && total >= 0.0 => {
                Ok(Cpus { used, total })
            }
            _ => Err(self.malformed(what, "no CPU usage in the load report")),
        }
    }

    /// Uploads `package` unless the cluster holds it already; returns its URI for
    /// [`RuntimeEnv::working_dir`].
    pub async fn upload(&self, package: &Package) -> Result<String, RayError> {
        let path = format!("/api/packages/gcs/{}", package.name());
        let resp = self.request(self.http.get(self.url(&path)), "GET /api/packages").await?;
        if resp.status() != reqwest::StatusCode::OK {
            let what = "PUT /api/packages";
            self.send(self.http.put(self.url(&path)).body(package.bytes().to_vec()), what, MAX_ANSWER_BYTES).await?;
        }
        Ok(package.uri())
    }

    /// Submits `job` (`POST /api/jobs/`).
    pub async fn submit(&self, job: &JobRequest) -> Result<(), RayError> {
        let what = "POST /api/jobs/";
        self.send(self.http.post(self.url("/api/jobs/")).json(job), what, MAX_ANSWER_BYTES).await?;
        Ok(())
    }

    /// A job's state (`GET /api/jobs/{id}`); `None` when the cluster has no such job.
    pub async fn job(&self, id: &str) -> Result<Option<JobInfo>, RayError> {
        let what = "GET /api/jobs/{id}";
        let path = format!("/api/jobs/{}", segment(id)?);
        let resp = self.request(self.http.get(self.url(&path)), what).await?;
        if resp.status() == reqwest::StatusCode::NOT_FOUND {
            return Ok(None);
        }
        let body = self.body(resp, what, MAX_ANSWER_BYTES).await?;
        self.parse(&body, what).map(Some)
    }

    /// Every job the cluster knows (`GET /api/jobs/`).
    pub async fn jobs(&self) -> Result<Vec<JobInfo>, RayError> {
        let what = "GET /api/jobs/";
        let body = self.send(self.http.get(self.url("/api/jobs/")), what, MAX_LOG_BYTES).await?;
        self.parse(&body, what)
    }

    /// A job's logs so far (`GET /api/jobs/{id}/logs`), up to [`MAX_LOG_BYTES`].
    pub async fn logs(&self, id: &str) -> Result<String, RayError> {
        #[derive(Deserialize)]
        struct Logs {
            logs: String,
        }
        let what = "GET /api/jobs/{id}/logs";
        let path = format!("/api/jobs/{}/logs", segment(id)?);
        let body = self.send(self.http.get(self.url(&path)), what, MAX_LOG_BYTES + 4096).await?;
        self.parse::<Logs>(&body, what).map(|l| l.logs)
    }

    /// Asks Ray to stop a job (`POST /api/jobs/{id}/stop`); whether it was running.
    pub async fn stop(&self, id: &str) -> Result<bool, RayError> {
        #[derive(Deserialize)]
        struct Stopped {
            stopped: bool,
        }
        let what = "POST /api/jobs/{id}/stop";
        let path = format!("/api/jobs/{}/stop", segment(id)?);
        let body = self.send(self.http.post(self.url(&path)), what, MAX_ANSWER_BYTES).await?;
        self.parse::<Stopped>(&body, what).map(|s| s.stopped)
    }

    fn url(&self, path: &str) -> String {
        format!("{}{path}", self.address)
    }

    /// Sends a request with the token; a transport failure or a refused token is an error.
    async fn request(&self, rb: reqwest::RequestBuilder, what: &str) -> Result<reqwest::Response, RayError> {
        let rb = match &self.token {
            Some(t) => rb.bearer_auth(&t.0),
            None => rb,
        };
        let resp = rb.send().await.map_err(|e| RayError::Unreachable {
            address: self.address.to_string(),
            detail: format!("{what}: {}", error::root_cause(&e)),
        })?;
        if matches!(resp.status().as_u16(), 401 | 403) {
            return Err(RayError::Unauthorized { address: self.address.to_string(), with_token: self.token.is_some() });
        }
        Ok(resp)
    }

    /// [`JobsClient::request`], then the body of a 2xx answer (up to `cap` bytes).
    async fn send(&self, rb: reqwest::RequestBuilder, what: &str, cap: usize) -> Result<Vec<u8>, RayError> {
        let resp = self.request(rb, what).await?;
        let status = resp.status();
        let body = self.body(resp, what, cap).await?;
        if !status.is_success() {
            return Err(RayError::Refused {
                address: self.address.to_string(),
                what: what.into(),
                status: status.as_u16(),
                excerpt: error::excerpt(&body),
            });
        }
        Ok(body)
    }

    async fn body(&self, mut resp: reqwest::Response, what: &str, cap: usize) -> Result<Vec<u8>, RayError> {
        let mut out = Vec::new();
        loop {
            let chunk = resp.chunk().await.map_err(|e| RayError::Unreachable {
                address: self.address.to_string(),
                detail: format!("{what}: reading the answer: {}", error::root_cause(&e)),
            })?;
            let Some(chunk) = chunk else { return Ok(out) };
            if out.len() + chunk.len() > cap {
                return Err(self.malformed(what, &format!("the answer is over {cap} bytes")));
            }
            out.extend_from_slice(&chunk);
        }
    }

    /// Parses an answer; the error says where and what the format expected, never the
    /// answer's own text ([`dycot_interface::files::ParseError`]).
    fn parse<T: serde::de::DeserializeOwned>(&self, body: &[u8], what: &str) -> Result<T, RayError> {
        serde_json::from_slice(body).map_err(|e| {
            let e = dycot_interface::files::ParseError::json("the answer", &e);
            self.malformed(what, &format!("not the expected JSON ({e})"))
        })
    }

    fn malformed(&self, what: &str, detail: &str) -> RayError {
        RayError::Malformed { address: self.address.to_string(), what: what.into(), detail: detail.into() }
    }
}

/// A job id as one URL path segment: ids this client builds are `[A-Za-z0-9_-]`, and nothing
/// else is sent.
fn segment(id: &str) -> Result<&str, RayError> {
    if !id.is_empty() && id.len() <= 128 && id.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'-' || b == b'_') {
        Ok(id)
    } else {
        Err(RayError::BadJobId { id: error::excerpt(id.as_bytes()) })
    }
}

#[cfg(test)]
mod tests;
