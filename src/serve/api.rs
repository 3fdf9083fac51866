//! The HTTP API: routes, the layers every request passes, and the handlers.

use std::collections::HashMap;
use std::sync::Arc;
use std::time::{Duration, Instant, SystemTime};

use axum::body::{Body, Bytes};
use axum::extract::{MatchedPath, Path, Query, Request, State};
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Extension, Json, Router};
use dycot_engine::{Lang, RewardError, RewardInstance, RewardModule, Snippet, TransitionBatch};
use dycot_envs::EnvDescriptor;
use serde::Deserialize;
use serde_json::{json, Value};

use super::compile_queue::Refused;
use super::store::{Meta, Reward};
use super::{App, TenantState};
use crate::reward::RewardSource;

use super::transitions::MAX_ENV_INDEX;

/// An error answer: a status and `{"ok": false, "error": {"kind", "message", ...}}`.
#[derive(Debug)]
pub struct ApiError {
    status: StatusCode,
    body: Value,
    retry_after: Option<u64>,
}

impl ApiError {
    fn new(status: StatusCode, kind: &str, message: impl Into<String>) -> Self {
        ApiError { status, body: json!({"kind": kind, "message": message.into()}), retry_after: None }
    }

    fn bad(message: impl Into<String>) -> Self {
        Self::new(StatusCode::BAD_REQUEST, "invalid_input", message)
    }

    fn not_found(what: &str) -> Self {
        Self::new(StatusCode::NOT_FOUND, "not_found", format!("no such {what}"))
    }

    fn quota(message: impl Into<String>) -> Self {
        Self::new(StatusCode::TOO_MANY_REQUESTS, "quota", message)
    }

    /// A reward's failure, as `reward check --json` shows it.
    fn reward(e: &RewardError, transition: Option<usize>) -> Self {
        let mut body = serde_json::to_value(e).expect("errors serialise");
        body["message"] = e.to_string().into();
        if let Some(i) = transition {
            body["transition"] = i.into();
        }
        ApiError { status: StatusCode::UNPROCESSABLE_ENTITY, body, retry_after: None }
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let mut r = (self.status, Json(json!({"ok": false, "error": self.body}))).into_response();
        if let Some(s) = self.retry_after {
            r.headers_mut().insert(header::RETRY_AFTER, HeaderValue::from(s));
        }
        r
    }
}

type ApiResult<T> = Result<T, ApiError>;

/// The tenant a request was authenticated as (an index into [`App::tenants`]).
#[derive(Debug, Clone, Copy)]
struct Who(usize);

/// The tenant's name, carried on the response for the log line.
#[derive(Debug, Clone)]
struct TenantName(String);

/// The router with every layer.
pub fn router(app: Arc<App>) -> Router {
    let authed = Router::new()
        .route("/v1/envs", get(envs))
        .route("/v1/envs/{env}", get(env_describe))
        .route("/v1/envs/{env}/prelude", get(env_prelude))
        .route("/v1/rewards", post(create_reward).get(list_rewards))
        .route("/v1/rewards/{id}", get(get_reward).delete(delete_reward))
        .route("/v1/rewards/{id}/evaluate", post(evaluate))
        .route("/v1/train", post(train))
        .route("/v1/jobs/{job}", get(get_job).delete(cancel_job))
        .route_layer(middleware::from_fn_with_state(app.clone(), authenticate));
    Router::new()
        .route("/v1/health", get(health))
        .route("/metrics", get(metrics))
        .merge(authed)
        .fallback(|| async { ApiError::new(StatusCode::NOT_FOUND, "not_found", "no such route") })
        // `buffer_body` enforces `max_body_bytes` (with a JSON 413); axum's own 2 MiB default
        // on the `Bytes` extractor would cut below it with a plain-text answer.
        .layer(axum::extract::DefaultBodyLimit::disable())
        .layer(middleware::from_fn_with_state(app.clone(), buffer_body))
        .layer(middleware::from_fn_with_state(app.clone(), bound_in_flight))
        .layer(middleware::from_fn_with_state(app.clone(), observe))
        .with_state(app)
}

/// Request id, one log line, metrics.
async fn observe(State(app): State<Arc<App>>, req: Request, next: Next) -> Response {
    let start = Instant::now();
    let id = {
        use rand::Rng;
        format!("{:016x}", rand::rng().random::<u64>())
    };
    let route = req.extensions().get::<MatchedPath>().map_or("unmatched".to_string(), |p| p.as_str().to_string());
    let method = req.method().clone();
    // A client that disconnects drops this future: the guard still logs the request.
    let mut gone =
        ClientGone { app: Some(app.clone()), id: id.clone(), route: route.clone(), method: method.clone(), start };
    let mut res = next.run(req).await;
    gone.app = None;
    let status = res.status().as_u16();
    let secs = start.elapsed().as_secs_f64();
    app.metrics.request(&route, status, secs);
    let tenant = res.extensions().get::<TenantName>().map_or("-".to_string(), |t| t.0.clone());
    tracing::info!(request_id = %id, %tenant, %method, %route, status, latency_ms = secs * 1e3, "request");
    if let Ok(v) = HeaderValue::from_str(&id) {
        res.headers_mut().insert("x-request-id", v);
    }
    res
}

/// Status logged for a request whose client went away before the answer (nginx's 499).
pub const CLIENT_GONE: u16 = 499;

/// Logs and counts a request dropped before it was answered (the client disconnected).
struct ClientGone {
    app: Option<Arc<App>>,
    id: String,
    route: String,
    method: axum::http::Method,
    start: Instant,
}

impl Drop for ClientGone {
    fn drop(&mut self) {
        let Some(app) = self.app.take() else { return };
        let secs = self.start.elapsed().as_secs_f64();
        app.metrics.request(&self.route, CLIENT_GONE, secs);
        let (id, method, route) = (&self.id, &self.method, &self.route);
        tracing::info!(request_id = %id, %method, %route, status = CLIENT_GONE, latency_ms = secs * 1e3, "request ended: the client disconnected");
    }
}

/// The token of an `Authorization: Bearer <token>` header (the scheme in any case, RFC 9110).
fn bearer(headers: &HeaderMap) -> Option<&str> {
    let v = headers.get(header::AUTHORIZATION)?.to_str().ok()?.trim_start();
    let (scheme, token) = v.split_once(' ')?;
    scheme.eq_ignore_ascii_case("bearer").then(|| token.trim()).filter(|t| !t.is_empty())
}

/// At most `max_in_flight` requests at once; the rest are `503` at once.
async fn bound_in_flight(State(app): State<Arc<App>>, req: Request, next: Next) -> Response {
    let Ok(_permit) = app.in_flight.try_acquire() else {
        app.metrics.rejected("busy");
        let mut e = ApiError::new(StatusCode::SERVICE_UNAVAILABLE, "busy", "the server is at its request limit; retry");
        e.retry_after = Some(1);
        return e.into_response();
    };
    next.run(req).await
}

/// Reads the whole body within the size limit and the body timeout.
async fn buffer_body(State(app): State<Arc<App>>, req: Request, next: Next) -> Response {
    let (parts, body) = req.into_parts();
    let limit = app.cfg.max_body_bytes;
    if let Some(len) = parts.headers.get(header::CONTENT_LENGTH).and_then(|v| v.to_str().ok()?.parse::<u64>().ok()) {
        if len > limit as u64 {
            app.metrics.rejected("body_too_large");
            return too_large(limit).into_response();
        }
    }
    let timeout = Duration::from_secs_f64(app.cfg.body_timeout_s);
    let bytes = match tokio::time::timeout(timeout, axum::body::to_bytes(body, limit)).await {
        Err(_) => {
            app.metrics.rejected("body_timeout");
            let e = ApiError::new(StatusCode::REQUEST_TIMEOUT, "timeout", "the request body was not received in time");
            return e.into_response();
        }
        Ok(Err(e)) => {
            let too_big = std::error::Error::source(&e).is_some_and(|s| s.to_string().contains("length limit"))
                || e.to_string().contains("length limit");
            if too_big {
                app.metrics.rejected("body_too_large");
                return too_large(limit).into_response();
            }
            app.metrics.rejected("body_read");
            return ApiError::bad(format!("reading the request body: {e}")).into_response();
        }
        Ok(Ok(b)) => b,
    };
    next.run(Request::from_parts(parts, Body::from(bytes))).await
}

fn too_large(limit: usize) -> ApiError {
    ApiError::new(StatusCode::PAYLOAD_TOO_LARGE, "too_large", format!("the request body is over {limit} bytes"))
}

/// `Authorization: Bearer <token>` → the tenant, then its token bucket.
async fn authenticate(State(app): State<Arc<App>>, mut req: Request, next: Next) -> Response {
    let token = bearer(req.headers()).map(str::to_owned);
    let Some(token) = token.as_deref() else {
        app.metrics.rejected("unauthenticated");
        return ApiError::new(StatusCode::UNAUTHORIZED, "unauthorized", "missing `Authorization: Bearer <token>`")
            .into_response();
    };
    let Some(index) = app.tenant(token).map(|t| app.tenants.iter().position(|s| std::ptr::eq(s, t)).expect("ours"))
    else {
        app.metrics.rejected("unauthenticated");
        return ApiError::new(StatusCode::UNAUTHORIZED, "unauthorized", "unknown token").into_response();
    };
    let t = &app.tenants[index];
    if let Err(wait) = t.tenant.admit() {
        app.metrics.rejected("rate_limited");
        let mut e =
            ApiError::quota(format!("over {} requests per second; retry later", t.tenant.quotas.requests_per_second));
        e.retry_after = Some(wait.ceil().max(1.0) as u64);
        let mut r = e.into_response();
        r.extensions_mut().insert(TenantName(t.tenant.name.clone()));
        return r;
    }
    req.extensions_mut().insert(Who(index));
    let mut res = next.run(req).await;
    res.extensions_mut().insert(TenantName(t.tenant.name.clone()));
    res
}

/// The body's media type: `Content-Type` up to its parameters, in lower case (no header
/// counts as JSON); the header as a message may show it otherwise.
fn media_type(headers: &HeaderMap) -> Result<&'static str, String> {
    let Some(v) = headers.get(header::CONTENT_TYPE) else { return Ok("application/json") };
    let raw = v.to_str().unwrap_or("");
    let media = raw.split(';').next().unwrap_or("").trim().to_ascii_lowercase();
    match media.as_str() {
        "application/json" => Ok("application/json"),
        "application/octet-stream" => Ok("application/octet-stream"),
        _ => Err(raw.chars().take(80).map(|c| if c.is_control() { '?' } else { c }).collect()),
    }
}

/// A JSON body as `T`, with a 400 naming what is wrong.
fn parse<T: serde::de::DeserializeOwned>(headers: &HeaderMap, body: &[u8]) -> ApiResult<T> {
    match media_type(headers) {
        Ok("application/json") => {}
        found => {
            let other = found.map_or_else(|raw| raw, str::to_string);
            return Err(ApiError::new(
                StatusCode::UNSUPPORTED_MEDIA_TYPE,
                "invalid_input",
                format!("expected Content-Type: application/json, got {other}"),
            ));
        }
    }
    let text = std::str::from_utf8(body).map_err(|e| ApiError::bad(format!("the body is not UTF-8: {e}")))?;
    serde_json::from_str(text).map_err(|e| ApiError::bad(format!("malformed request: {e}")))
}

fn env_of(id: &str) -> ApiResult<&'static EnvDescriptor> {
    dycot_envs::descriptor(id).ok_or_else(|| {
        ApiError::bad(format!("unknown env `{}`; known: {}", dycot_envs::shown_id(id), dycot_envs::ids().join(", ")))
    })
}

fn lang_of(s: &str) -> ApiResult<Lang> {
    Lang::parse(s).ok_or_else(|| ApiError::bad(format!("unknown language `{s}`: rust or as")))
}

async fn health() -> Json<Value> {
    Json(json!({"ok": true, "version": env!("CARGO_PKG_VERSION")}))
}

async fn metrics(State(app): State<Arc<App>>, headers: HeaderMap) -> ApiResult<Response> {
    let token = bearer(&headers);
    let allowed = match (&app.metrics_digest, token) {
        (Some(d), Some(t)) => {
            let want: Option<[u8; 32]> = hex::decode(d).ok().and_then(|v| v.try_into().ok());
            want.is_some_and(|w| {
                let got = super::tenants::digest_of(t.trim());
                w.iter().zip(got).fold(0u8, |a, (x, y)| a | (x ^ y)) == 0
            })
        }
        _ => false,
    };
    if !allowed {
        return Err(ApiError::new(StatusCode::UNAUTHORIZED, "unauthorized", "/metrics needs the metrics token"));
    }
    let mut jobs = std::collections::BTreeMap::new();
    for t in &app.tenants {
        t.jobs.lock().unwrap_or_else(|e| e.into_inner()).count(&mut jobs);
    }
    let text = app.metrics.render(&jobs);
    Ok(([(header::CONTENT_TYPE, "text/plain; version=0.0.4")], text).into_response())
}

async fn envs() -> Json<Value> {
    Json(json!({"envs": dycot_envs::ids()}))
}

async fn env_describe(Path(env): Path<String>) -> ApiResult<Json<Value>> {
    let d = dycot_envs::descriptor(&env).ok_or_else(|| ApiError::not_found("env"))?;
    Ok(Json(serde_json::to_value(d).expect("descriptors serialise")))
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct PreludeQuery {
    lang: Option<String>,
}

async fn env_prelude(Path(env): Path<String>, Query(q): Query<PreludeQuery>) -> ApiResult<Response> {
    let d = dycot_envs::descriptor(&env).ok_or_else(|| ApiError::not_found("env"))?;
    let lang = lang_of(q.lang.as_deref().unwrap_or("rust"))?;
    let text = dycot_engine::snippet::prelude(d, lang, &[]);
    Ok(([(header::CONTENT_TYPE, "text/plain; charset=utf-8")], text).into_response())
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct CreateReward {
    env: String,
    #[serde(default = "default_lang")]
    lang: String,
    code: String,
}

fn default_lang() -> String {
    "rust".into()
}

fn summary(r: &Reward) -> Value {
    json!({"id": r.meta.id, "env": r.meta.env, "lang": r.meta.lang.as_str(), "components": r.meta.components, "created": r.meta.created})
}

async fn create_reward(
    State(app): State<Arc<App>>,
    Extension(Who(t)): Extension<Who>,
    headers: HeaderMap,
    body: Bytes,
) -> ApiResult<Response> {
    let req: CreateReward = parse(&headers, &body)?;
    let env = env_of(&req.env)?;
    let lang = lang_of(&req.lang)?;
    let ts = &app.tenants[t];
    let id = super::store::reward_id(&ts.tenant.name, &env.id, lang, &req.code);
    if let Ok(r) = reward_of(ts, &id) {
        app.metrics.compile(0.0, true);
        let body = json!({"id": id, "ok": true, "existing": true, "check": r.meta.check});
        return Ok((StatusCode::CREATED, Json(body)).into_response());
    }
    if ts.rewards.lock().unwrap_or_else(|e| e.into_inner()).len() >= ts.tenant.quotas.max_rewards {
        return Err(ApiError::quota(format!("at most {} stored rewards; delete some", ts.tenant.quotas.max_rewards)));
    }
    let slot = match app.compiles.acquire(t).await {
        Ok(slot) => slot,
        Err(Refused::Quota) => {
            let mut e = ApiError::quota(format!("at most {} compiles at once", ts.tenant.quotas.concurrent_compiles));
            e.retry_after = Some(1);
            return Err(e);
        }
        Err(Refused::Closed) => return Err(ApiError::new(StatusCode::SERVICE_UNAVAILABLE, "busy", "shutting down")),
    };
    let worker = app.clone();
    let code = req.code.clone();
    // The slot goes with the compile: a client that disconnects does not free the worker
    // its compiler still occupies.
    let (report, module) = tokio::task::spawn_blocking(move || {
        let _slot = slot;
        let ts = &worker.tenants[t];
        let snippet = Snippet { lang, source: code };
        crate::smoke::check_keeping(&ts.compiler, &ts.sandbox, &snippet, env, crate::smoke::CheckOptions::default())
    })
    .await
    .map_err(|_| ApiError::new(StatusCode::INTERNAL_SERVER_ERROR, "host", "the check worker failed"))?;
    app.metrics.compile(report.compile_seconds, report.cache_hit);
    let check = report.to_json();
    let Some((module, compiled)) = module else {
        let e = report.error.as_ref().map_or_else(
            || ApiError::new(StatusCode::UNPROCESSABLE_ENTITY, "check", "the reward failed its checks"),
            |e| ApiError::reward(e, None),
        );
        let mut e = e;
        e.body["check"] = check;
        return Err(e);
    };
    let created = SystemTime::now().duration_since(SystemTime::UNIX_EPOCH).map_or(0, |d| d.as_secs());
    let line_map = compiled.line_map;
    let meta = Meta {
        id: id.clone(),
        env: env.id.clone(),
        lang,
        code: req.code,
        components: module.components().to_vec(),
        check: check.clone(),
        created,
        first_line: line_map.first_line,
        lines: line_map.lines,
    };
    if let Some(dir) = &ts.dir {
        let wasm = compiled.wasm.clone();
        let dir = dir.clone();
        let m = meta.clone();
        tokio::task::spawn_blocking(move || dir.save(&m, &wasm))
            .await
            .map_err(|_| ApiError::new(StatusCode::INTERNAL_SERVER_ERROR, "host", "the store failed"))?
            .map_err(|e| ApiError::new(StatusCode::INTERNAL_SERVER_ERROR, "io", format!("storing the reward: {e}")))?;
    }
    ts.rewards.lock().unwrap_or_else(|e| e.into_inner()).insert(id.clone(), Arc::new(Reward { meta, env, module }));
    Ok((StatusCode::CREATED, Json(json!({"id": id, "ok": true, "check": check}))).into_response())
}

/// Reward `id` of tenant `ts`. With a data dir the disk is the truth (replicas may share it):
/// a reward another replica removed is gone here too, one it stored is loaded.
fn reward_of(ts: &TenantState, id: &str) -> ApiResult<Arc<Reward>> {
    let in_memory = ts.rewards.lock().unwrap_or_else(|e| e.into_inner()).get(id).cloned();
    let Some(dir) = &ts.dir else { return in_memory.ok_or_else(|| ApiError::not_found("reward")) };
    if !dir.exists(id) {
        if in_memory.is_some() {
            ts.rewards.lock().unwrap_or_else(|e| e.into_inner()).remove(id);
        }
        return Err(ApiError::not_found("reward"));
    }
    if let Some(r) = in_memory {
        return Ok(r);
    }
    load_stored(ts, id).ok_or_else(|| ApiError::not_found("reward"))
}

fn load_stored(ts: &TenantState, id: &str) -> Option<Arc<Reward>> {
    let (meta, wasm) = ts.dir.as_ref()?.load_one(id)?;
    let env = dycot_envs::descriptor(&meta.env)?;
    let module = ts.sandbox.load_wasm(&wasm, env, Some(meta.line_map())).ok()?;
    let r = Arc::new(Reward { meta, env, module });
    ts.rewards.lock().unwrap_or_else(|e| e.into_inner()).insert(id.to_string(), r.clone());
    Some(r)
}

async fn list_rewards(State(app): State<Arc<App>>, Extension(Who(t)): Extension<Who>) -> Json<Value> {
    let ts = &app.tenants[t];
    if let Some(dir) = &ts.dir {
        let on_disk = dir.ids();
        ts.rewards.lock().unwrap_or_else(|e| e.into_inner()).retain(|id, _| on_disk.contains(id));
        for id in on_disk {
            let known = ts.rewards.lock().unwrap_or_else(|e| e.into_inner()).contains_key(&id);
            if !known {
                load_stored(ts, &id);
            }
        }
    }
    let mut list: Vec<Value> =
        ts.rewards.lock().unwrap_or_else(|e| e.into_inner()).values().map(|r| summary(r)).collect();
    list.sort_by_key(|v| (v["created"].as_u64(), v["id"].as_str().map(String::from)));
    Json(json!({"rewards": list}))
}

async fn get_reward(
    State(app): State<Arc<App>>,
    Extension(Who(t)): Extension<Who>,
    Path(id): Path<String>,
) -> ApiResult<Json<Value>> {
    let r = reward_of(&app.tenants[t], &id)?;
    let mut v = summary(&r);
    v["code"] = r.meta.code.clone().into();
    v["check"] = r.meta.check.clone();
    Ok(Json(v))
}

async fn delete_reward(
    State(app): State<Arc<App>>,
    Extension(Who(t)): Extension<Who>,
    Path(id): Path<String>,
) -> ApiResult<StatusCode> {
    let ts = &app.tenants[t];
    reward_of(ts, &id)?;
    ts.rewards.lock().unwrap_or_else(|e| e.into_inner()).remove(&id);
    ts.sessions.lock().unwrap_or_else(|e| e.into_inner()).drop_reward(&id);
    if let Some(dir) = &ts.dir {
        dir.remove(&id)
            .map_err(|e| ApiError::new(StatusCode::INTERNAL_SERVER_ERROR, "io", format!("removing: {e}")))?;
    }
    Ok(StatusCode::NO_CONTENT)
}

/// A tenant's sessions: an instance per (reward, session name), the least recently used
/// dropped beyond the bound.
#[derive(Default)]
pub struct Sessions {
    map: HashMap<(String, String), (RewardInstance, u64)>,
    clock: u64,
}

impl Sessions {
    fn take(&mut self, key: &(String, String)) -> Option<RewardInstance> {
        self.map.remove(key).map(|(i, _)| i)
    }

    fn put(&mut self, key: (String, String), inst: RewardInstance, max: usize) {
        self.clock += 1;
        self.map.insert(key, (inst, self.clock));
        while self.map.len() > max.max(1) {
            let oldest = self.map.iter().min_by_key(|(_, (_, at))| *at).map(|(k, _)| k.clone());
            match oldest {
                Some(k) => self.map.remove(&k),
                None => break,
            };
        }
    }

    fn drop_reward(&mut self, id: &str) {
        self.map.retain(|(r, _), _| r != id);
    }
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct EvalQuery {
    session: Option<String>,
}

fn check_session(name: &str) -> ApiResult<()> {
    if name.is_empty() || name.len() > 128 || name.chars().any(|c| c.is_control()) {
        return Err(ApiError::bad("`session` must be 1 to 128 characters without control characters"));
    }
    Ok(())
}

/// Builds the batch of a binary evaluate request: little-endian f32 records as the ABI lays
/// them out, each checked like a JSON transition.
fn binary_batch(r: &Reward, body: &[u8]) -> ApiResult<TransitionBatch> {
    let layout = r.module.layout();
    let stride = layout.stride();
    if !body.len().is_multiple_of(stride * 4) {
        return Err(ApiError::bad(format!(
            "the body is {} bytes; records are {stride} little-endian f32 ({} bytes) each",
            body.len(),
            stride * 4
        )));
    }
    let mut batch = TransitionBatch::new(layout);
    let mut record = vec![0f32; stride];
    for (i, chunk) in body.chunks_exact(stride * 4).enumerate() {
        for (w, b) in record.iter_mut().zip(chunk.chunks_exact(4)) {
            *w = f32::from_le_bytes([b[0], b[1], b[2], b[3]]);
        }
        if let Some(k) = record.iter().position(|x| !x.is_finite()) {
            return Err(ApiError::bad(format!("transition {i}: word {k} is not a finite f32")));
        }
        let env_index = record[0];
        if env_index < 0.0 || env_index.fract() != 0.0 || env_index > MAX_ENV_INDEX as f32 {
            return Err(ApiError::bad(format!(
                "transition {i}: env_index {env_index} is not an integer 0..={MAX_ENV_INDEX}"
            )));
        }
        if let Some(f) = record[1..4].iter().position(|x| *x != 0.0 && *x != 1.0) {
            let name = ["episode_start", "terminated", "truncated"][f];
            return Err(ApiError::bad(format!("transition {i}: flag {name} must be 0 or 1")));
        }
        batch.push_record(&record);
    }
    Ok(batch)
}

/// The transition a fresh instance fails at, replaying the batch one transition per call (the
/// instance keeps its state across calls as it does within a batch, and only the failing call
/// traps); `None` when the replay does not fail.
fn failing_index(module: &RewardModule, batch: &TransitionBatch) -> Option<usize> {
    let mut inst = module.instantiate().ok()?;
    let mut one = TransitionBatch::new(batch.layout());
    for (i, record) in batch.words().chunks_exact(batch.layout().stride()).enumerate() {
        one.clear();
        one.push_record(record);
        if inst.evaluate(&one).is_err() {
            return Some(i);
        }
    }
    None
}

async fn evaluate(
    State(app): State<Arc<App>>,
    Extension(Who(t)): Extension<Who>,
    Path(id): Path<String>,
    Query(q): Query<EvalQuery>,
    headers: HeaderMap,
    body: Bytes,
) -> ApiResult<Response> {
    let ts = &app.tenants[t];
    let r = reward_of(ts, &id)?;
    let binary = match media_type(&headers) {
        Ok(m) => m == "application/octet-stream",
        Err(ct) => {
            return Err(ApiError::new(
                StatusCode::UNSUPPORTED_MEDIA_TYPE,
                "invalid_input",
                format!("expected application/json or application/octet-stream, got {ct}"),
            ))
        }
    };
    let (batch, session) = if binary {
        (binary_batch(&r, &body)?, q.session)
    } else {
        let text = std::str::from_utf8(&body).map_err(|e| ApiError::bad(format!("the body is not UTF-8: {e}")))?;
        let req = super::transitions::parse(text, r.env, r.module.layout())
            .map_err(|e| ApiError::bad(format!("malformed request: {e}")))?;
        (req.batch, req.session.or(q.session))
    };
    if let Some(s) = &session {
        check_session(s)?;
    }
    let max = ts.tenant.quotas.max_transitions_per_request.min(ts.sandbox.limits().max_batch);
    if batch.len() > max {
        return Err(ApiError::bad(format!("{} transitions; at most {max} per request", batch.len())));
    }
    let named_session = session.is_some();
    let key = session.map(|s| (id.clone(), s));
    let kept = key.as_ref().and_then(|k| ts.sessions.lock().unwrap_or_else(|e| e.into_inner()).take(k));
    let worker = r.clone();
    // Only a call that started fresh can be replayed to find the failing transition.
    let fresh = kept.is_none();
    let result = tokio::task::spawn_blocking(move || {
        let mut inst = match kept {
            Some(i) => i,
            None => worker.module.instantiate().map_err(|e| (e, None))?,
        };
        let out = match inst.evaluate(&batch) {
            Ok(o) => {
                let n = o.len();
                let c = worker.meta.components.len();
                let mut rewards = Vec::with_capacity(n);
                let mut comps = vec![Vec::with_capacity(n); c];
                for i in 0..n {
                    rewards.push(o.reward(i));
                    for (k, v) in o.components(i).iter().enumerate() {
                        comps[k].push(*v);
                    }
                }
                Ok((rewards, comps))
            }
            Err(e) => Err(e),
        };
        match out {
            // The answer is encoded here, off the async threads.
            Ok((rewards, comps)) => {
                let bytes = if binary {
                    let mut out = Vec::with_capacity(4 * rewards.len() * (1 + comps.len()));
                    for v in rewards.iter().chain(comps.iter().flatten()) {
                        out.extend_from_slice(&v.to_le_bytes());
                    }
                    out
                } else {
                    let answer = EvalAnswer {
                        rewards: &rewards,
                        components: NamedColumns(&worker.meta.components, &comps),
                        fuel: inst.last_fuel(),
                    };
                    serde_json::to_vec(&answer).expect("finite f32 columns serialise")
                };
                Ok((bytes, rewards.len(), Some(inst)))
            }
            Err(e) => {
                let at = match &e {
                    RewardError::InvalidOutput { transition, .. } => Some(*transition),
                    RewardError::Trap { .. } if fresh => failing_index(&worker.module, &batch),
                    _ => None,
                };
                Err((e, at))
            }
        }
    })
    .await
    .map_err(|_| ApiError::new(StatusCode::INTERNAL_SERVER_ERROR, "host", "the evaluation worker failed"))?;
    match result {
        Ok((bytes, n, inst)) => {
            app.metrics.transitions(n);
            if let (Some(k), Some(inst)) = (key, inst) {
                ts.sessions.lock().unwrap_or_else(|e| e.into_inner()).put(k, inst, app.cfg.max_sessions_per_tenant);
            }
            let ct = if binary { "application/octet-stream" } else { "application/json" };
            let mut res = ([(header::CONTENT_TYPE, ct)], bytes).into_response();
            // Sessions are bounded per tenant (least recently used go first): say whether this
            // call continued one or started it afresh.
            if named_session {
                let v = HeaderValue::from_static(if fresh { "new" } else { "continued" });
                res.headers_mut().insert("x-dycot-session", v);
            }
            Ok(res)
        }
        // A failed instance is dropped here: nothing of it reaches another request.
        Err((e, at)) => {
            let kind = match &e {
                RewardError::Trap { trap, .. } => format!("trap:{}", trap.as_str()),
                other => other.kind().to_string(),
            };
            app.metrics.trap(kind);
            Err(ApiError::reward(&e, at))
        }
    }
}

/// The JSON answer of an evaluation: rewards, each component's column by name, fuel.
#[derive(serde::Serialize)]
struct EvalAnswer<'a> {
    rewards: &'a [f32],
    components: NamedColumns<'a>,
    fuel: Option<u64>,
}

/// Component columns as a JSON object in component order.
struct NamedColumns<'a>(&'a [String], &'a [Vec<f32>]);

impl serde::Serialize for NamedColumns<'_> {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        use serde::ser::SerializeMap;
        let mut m = s.serialize_map(Some(self.0.len()))?;
        for (name, column) in self.0.iter().zip(self.1) {
            m.serialize_entry(name, column)?;
        }
        m.end()
    }
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct TrainRequest {
    env: String,
    #[serde(default)]
    reward_id: Option<String>,
    #[serde(default)]
    builtin: bool,
    #[serde(default)]
    steps: Option<u64>,
    #[serde(default)]
    seed: Option<u64>,
    #[serde(default)]
    ppo: Option<Value>,
}

async fn train(
    State(app): State<Arc<App>>,
    Extension(Who(t)): Extension<Who>,
    headers: HeaderMap,
    body: Bytes,
) -> ApiResult<Response> {
    let req: TrainRequest = parse(&headers, &body)?;
    let env = env_of(&req.env)?;
    let ts = &app.tenants[t];
    let (reward, name) = match (req.reward_id.as_deref(), req.builtin) {
        (Some(_), true) | (None, false) => {
            return Err(ApiError::bad("give exactly one of `reward_id` and `\"builtin\": true`"));
        }
        (None, true) => (RewardSource::Builtin, "builtin".to_string()),
        (Some(id), false) => {
            let r = reward_of(ts, id)?;
            if r.env.id != env.id {
                return Err(ApiError::bad(format!("reward {id} is for env `{}`, not `{}`", r.env.id, env.id)));
            }
            (RewardSource::Module(r.module.clone()), id.to_string())
        }
    };
    let mut cfg: crate::ppo::PpoConfig = match req.ppo {
        Some(v) => serde_json::from_value(v).map_err(|e| ApiError::bad(format!("`ppo`: {e}")))?,
        None => crate::ppo::PpoConfig::default(),
    };
    if let Some(s) = req.steps {
        cfg.total_timesteps = s;
    }
    if let Some(s) = req.seed {
        cfg.seed = s;
    }
    let max_steps = ts.tenant.quotas.max_train_steps;
    if cfg.total_timesteps == 0 || cfg.total_timesteps > max_steps {
        return Err(ApiError::bad(format!("`steps` must be 1 to {max_steps}")));
    }
    cfg.validate().map_err(|e| ApiError::bad(format!("`ppo`: {e}")))?;
    serve_sized(&cfg).map_err(|e| ApiError::bad(format!("`ppo`: {e}")))?;
    if ts.jobs.lock().unwrap_or_else(|e| e.into_inner()).active() >= ts.tenant.quotas.max_running_jobs {
        return Err(ApiError::quota(format!("at most {} jobs queued or running", ts.tenant.quotas.max_running_jobs)));
    }
    let job = super::jobs::submit(&app, t, env, reward, name, cfg);
    Ok((StatusCode::ACCEPTED, Json(json!({"job": job}))).into_response())
}

/// Hidden layers a served training may have.
const SERVE_MAX_LAYERS: usize = 4;
/// Widest hidden layer a served training may have.
const SERVE_MAX_WIDTH: usize = 1024;
/// Most epochs per update a served training may run.
const SERVE_MAX_EPOCHS: usize = 100;
/// Most transitions per rollout (`n_envs × n_steps`) a served training may collect.
const SERVE_MAX_ROLLOUT: usize = 1 << 20;

/// The service's bounds on one training's cost, tighter than what `dycot train` accepts: a
/// request must not buy gigabytes or hours of a worker.
fn serve_sized(cfg: &crate::ppo::PpoConfig) -> Result<(), String> {
    if cfg.hidden.len() > SERVE_MAX_LAYERS || cfg.hidden.iter().any(|w| *w > SERVE_MAX_WIDTH) {
        return Err(format!("at most {SERVE_MAX_LAYERS} hidden layers of at most {SERVE_MAX_WIDTH} units"));
    }
    if cfg.n_epochs > SERVE_MAX_EPOCHS {
        return Err(format!("n_epochs is at most {SERVE_MAX_EPOCHS}"));
    }
    if cfg.n_envs.saturating_mul(cfg.n_steps) > SERVE_MAX_ROLLOUT {
        return Err(format!("n_envs × n_steps is at most {SERVE_MAX_ROLLOUT}"));
    }
    Ok(())
}

async fn get_job(
    State(app): State<Arc<App>>,
    Extension(Who(t)): Extension<Who>,
    Path(job): Path<String>,
) -> ApiResult<Json<Value>> {
    let j = app.tenants[t]
        .jobs
        .lock()
        .unwrap_or_else(|e| e.into_inner())
        .get(&job)
        .ok_or_else(|| ApiError::not_found("job"))?;
    Ok(Json(serde_json::to_value(j.view()).expect("views serialise")))
}

async fn cancel_job(
    State(app): State<Arc<App>>,
    Extension(Who(t)): Extension<Who>,
    Path(job): Path<String>,
) -> ApiResult<StatusCode> {
    let j = app.tenants[t]
        .jobs
        .lock()
        .unwrap_or_else(|e| e.into_inner())
        .get(&job)
        .ok_or_else(|| ApiError::not_found("job"))?;
    j.cancel();
    Ok(StatusCode::NO_CONTENT)
}
