//! `/v1/rewards`: create (compile, smoke-check, store), list, get, delete.

use super::*;

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
pub(super) struct CreateReward {
    /// A built-in env's id, or
    #[serde(default)]
    env: Option<String>,
    /// the descriptor of an env the client describes (validated like a descriptor file).
    #[serde(default)]
    descriptor: Option<serde_json::Value>,
    #[serde(default = "default_lang")]
    lang: String,
    code: String,
}

/// The env a `"descriptor"` describes, validated like a descriptor file, and whether it is a
/// described one (`false` where it is exactly a built-in env's descriptor).
fn described_env(v: &serde_json::Value) -> ApiResult<(Arc<EnvDescriptor>, bool)> {
    let d = EnvDescriptor::from_json(&v.to_string())
        .map_err(|e| ApiError::reward(&RewardError::Descriptor { detail: format!("`descriptor`: {e}") }, None))?;
    Ok(match dycot_envs::built_in(&d) {
        Some(b) => (Arc::new(b.clone()), false),
        None => (Arc::new(d), true),
    })
}

pub(super) fn default_lang() -> String {
    "rust".into()
}

pub(super) fn summary(r: &Reward) -> Value {
    json!({"id": r.meta.id, "env": r.meta.env, "described": r.meta.descriptor.is_some(), "lang": r.meta.lang.as_str(), "components": r.meta.components, "created": r.meta.created})
}

pub(super) async fn create_reward(
    State(app): State<Arc<App>>,
    Extension(Who(t)): Extension<Who>,
    headers: HeaderMap,
    body: Bytes,
) -> ApiResult<Response> {
    let req: CreateReward = parse(&headers, &body)?;
    let (env, described) = match (&req.env, &req.descriptor) {
        (Some(id), None) => (Arc::new(env_of(id)?.clone()), false),
        (None, Some(d)) => described_env(d)?,
        _ => return Err(ApiError::bad("give exactly one of `env` (a built-in env id) and `descriptor`")),
    };
    let lang = lang_of(&req.lang)?;
    let ts = &app.tenants[t];
    let env_key = super::super::store::env_key(&env, described);
    let id = super::super::store::reward_id(&ts.tenant.name, &env_key, lang, &req.code);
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
    let checked_env = env.clone();
    // The slot goes with the compile: a client that disconnects does not free the worker
    // its compiler still occupies.
    let (report, module) = tokio::task::spawn_blocking(move || {
        let _slot = slot;
        let ts = &worker.tenants[t];
        let snippet = Snippet { lang, source: code };
        dycot_ppo::smoke::check_keeping(
            &ts.compiler,
            &ts.sandbox,
            &snippet,
            &checked_env,
            dycot_ppo::smoke::CheckOptions::default(),
        )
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
        wasm_sha256: super::super::store::module_digest(&compiled.wasm),
        lines: line_map.lines,
        descriptor: described.then(|| (*env).clone()),
    };
    // Escaped control characters in the code and a descriptor near its bound can make the
    // metadata larger than a restart reads back: refuse it rather than store it unreadable.
    let limit = super::super::store::MAX_META_BYTES;
    if meta.stored_len() > limit {
        return Err(ApiError::new(
            StatusCode::PAYLOAD_TOO_LARGE,
            "too_large",
            format!(
                "the reward with its descriptor takes over {limit} bytes to store; shorten the code or the descriptor"
            ),
        ));
    }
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
pub(super) fn reward_of(ts: &TenantState, id: &str) -> ApiResult<Arc<Reward>> {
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

pub(super) fn load_stored(ts: &TenantState, id: &str) -> Option<Arc<Reward>> {
    let (meta, wasm) = ts.dir.as_ref()?.load_one(id)?;
    let env = meta.env_descriptor()?;
    let module = ts.sandbox.load_wasm(&wasm, &env, Some(meta.line_map())).ok()?;
    let r = Arc::new(Reward { meta, env, module });
    ts.rewards.lock().unwrap_or_else(|e| e.into_inner()).insert(id.to_string(), r.clone());
    Some(r)
}

pub(super) async fn list_rewards(State(app): State<Arc<App>>, Extension(Who(t)): Extension<Who>) -> Json<Value> {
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

pub(super) async fn get_reward(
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

pub(super) async fn delete_reward(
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
