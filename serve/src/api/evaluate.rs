//! `POST /v1/rewards/{id}/evaluate`: a batch of transitions (JSON or the binary layout) through
//! a fresh or a named session's instance.

use super::*;

/// A tenant's sessions: an instance per (reward, session name), the least recently used
/// dropped beyond the bound.
#[derive(Default)]
pub struct Sessions {
    map: HashMap<(String, String), (RewardInstance, u64)>,
    clock: u64,
}

impl Sessions {
    pub(super) fn take(&mut self, key: &(String, String)) -> Option<RewardInstance> {
        self.map.remove(key).map(|(i, _)| i)
    }

    pub(super) fn put(&mut self, key: (String, String), inst: RewardInstance, max: usize) {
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

    pub(super) fn drop_reward(&mut self, id: &str) {
        self.map.retain(|(r, _), _| r != id);
    }
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
pub(super) struct EvalQuery {
    session: Option<String>,
}

pub(super) fn check_session(name: &str) -> ApiResult<()> {
    if name.is_empty() || name.len() > 128 || name.chars().any(|c| c.is_control()) {
        return Err(ApiError::bad("`session` must be 1 to 128 characters without control characters"));
    }
    Ok(())
}

/// Builds the batch of a binary evaluate request: little-endian f32 records as the ABI lays
/// them out, each checked like a JSON transition.
pub(super) fn binary_batch(r: &Reward, body: &[u8]) -> ApiResult<TransitionBatch> {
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
        let action = &record[layout.action_offset()..layout.next_obs_offset()];
        dycot_engine::transition::check_action(r.module.env(), action)
            .map_err(|e| ApiError::bad(format!("transition {i}: {e}")))?;
        batch.push_record(&record);
    }
    Ok(batch)
}

pub(super) async fn evaluate(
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
        Err(super::UnsupportedMedia(ct)) => {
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
        let req = dycot_engine::transition::parse_request(text, &r.env, r.module.layout())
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
                // Only a call that started fresh can be replayed to find a trap's transition.
                let at = match &e {
                    RewardError::Trap { .. } if !fresh => None,
                    e => worker.module.failing_transition(e, &batch),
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
pub(super) struct EvalAnswer<'a> {
    rewards: &'a [f32],
    components: NamedColumns<'a>,
    fuel: Option<u64>,
}

/// Component columns as a JSON object in component order.
pub(super) struct NamedColumns<'a>(&'a [String], &'a [Vec<f32>]);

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
