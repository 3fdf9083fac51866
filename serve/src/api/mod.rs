//! The HTTP API: routes, the layers every request passes, and the handlers.

mod evaluate;
mod rewards;
mod training;

pub use evaluate::Sessions;
use evaluate::*;
use rewards::*;
use training::*;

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
use dycot_engine::{Lang, RewardError, RewardInstance, Snippet, TransitionBatch};
use dycot_envs::EnvDescriptor;
use serde::Deserialize;
use serde_json::{json, Value};

use super::compile_queue::Refused;
use super::store::{Meta, Reward};
use super::{App, TenantState};
use dycot_ppo::reward::RewardSource;

use dycot_engine::abi::MAX_ENV_INDEX;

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
        let mut body = e.to_json();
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
async fn observe(State(app): State<Arc<App>>, mut req: Request, next: Next) -> Response {
    let start = Instant::now();
    let id = {
        use rand::Rng;
        format!("{:016x}", rand::rng().random::<u64>())
    };
    let route = req.extensions().get::<MatchedPath>().map_or("unmatched".to_string(), |p| p.as_str().to_string());
    let method = req.method().clone();
    // Authentication names the tenant here, so that a request whose client went away is
    // still logged with it.
    let slot = TenantSlot::default();
    req.extensions_mut().insert(slot.clone());
    // A client that disconnects drops this future: the guard still logs the request.
    let mut gone = ClientGone {
        app: Some(app.clone()),
        id: id.clone(),
        route: route.clone(),
        method: method.clone(),
        start,
        tenant: slot,
    };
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
    tenant: TenantSlot,
}

/// The tenant of a request once authentication knew it, shared with [`ClientGone`].
#[derive(Clone, Default)]
struct TenantSlot(Arc<std::sync::OnceLock<String>>);

impl Drop for ClientGone {
    fn drop(&mut self) {
        let Some(app) = self.app.take() else { return };
        let secs = self.start.elapsed().as_secs_f64();
        app.metrics.request(&self.route, CLIENT_GONE, secs);
        let (id, method, route) = (&self.id, &self.method, &self.route);
        let tenant = self.tenant.0.get().map_or("-", String::as_str);
        tracing::info!(request_id = %id, %tenant, %method, %route, status = CLIENT_GONE, latency_ms = secs * 1e3, "request ended: the client disconnected");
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
    if let Some(slot) = req.extensions().get::<TenantSlot>() {
        let _ = slot.0.set(t.tenant.name.clone());
    }
    req.extensions_mut().insert(Who(index));
    let mut res = next.run(req).await;
    res.extensions_mut().insert(TenantName(t.tenant.name.clone()));
    res
}

/// A `Content-Type` the service does not read, as a message may show it (at most 80
/// characters, control characters as `?`).
struct UnsupportedMedia(String);

/// The body's media type: `Content-Type` up to its parameters, in lower case (no header
/// counts as JSON).
fn media_type(headers: &HeaderMap) -> Result<&'static str, UnsupportedMedia> {
    let Some(v) = headers.get(header::CONTENT_TYPE) else { return Ok("application/json") };
    let raw = v.to_str().unwrap_or("");
    let media = raw.split(';').next().unwrap_or("").trim().to_ascii_lowercase();
    match media.as_str() {
        "application/json" => Ok("application/json"),
        "application/octet-stream" => Ok("application/octet-stream"),
        _ => Err(UnsupportedMedia(raw.chars().take(80).map(|c| if c.is_control() { '?' } else { c }).collect())),
    }
}

/// A JSON body as `T`, with a 400 naming what is wrong.
fn parse<T: serde::de::DeserializeOwned>(headers: &HeaderMap, body: &[u8]) -> ApiResult<T> {
    match media_type(headers) {
        Ok("application/json") => {}
        found => {
            let other = found.map_or_else(|UnsupportedMedia(raw)| raw, str::to_string);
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
