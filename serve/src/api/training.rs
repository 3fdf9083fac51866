//! `POST /v1/rewards/{id}/train` and `/v1/jobs/{id}`: training jobs sized for a shared
//! service, their progress and cancellation.

use super::*;

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
pub(super) struct TrainRequest {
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

pub(super) async fn train(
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
            if *r.env != *env {
                let described = if r.meta.descriptor.is_some() { " (described by its client)" } else { "" };
                return Err(ApiError::bad(format!(
                    "reward {id} is for env `{}`{described}, not `{}`",
                    r.env.id, env.id
                )));
            }
            (RewardSource::Module(r.module.clone()), id.to_string())
        }
    };
    let mut cfg: dycot_ppo::PpoConfig = match req.ppo {
        Some(v) => serde_json::from_value(v).map_err(|e| ApiError::bad(format!("`ppo`: {e}")))?,
        None => dycot_ppo::PpoConfig::default(),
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
    let job = super::super::jobs::submit(&app, t, env, reward, name, cfg);
    Ok((StatusCode::ACCEPTED, Json(json!({"job": job}))).into_response())
}

/// Hidden layers a served training may have.
pub(super) const SERVE_MAX_LAYERS: usize = 4;
/// Widest hidden layer a served training may have.
pub(super) const SERVE_MAX_WIDTH: usize = 1024;
/// Most epochs per update a served training may run.
pub(super) const SERVE_MAX_EPOCHS: usize = 100;
/// Most transitions per rollout (`n_envs × n_steps`) a served training may collect.
pub(super) const SERVE_MAX_ROLLOUT: usize = 1 << 20;

/// The service's bounds on one training's cost, tighter than what `dycot train` accepts: a
/// request must not buy gigabytes or hours of a worker.
pub(super) fn serve_sized(cfg: &dycot_ppo::PpoConfig) -> Result<(), dycot_interface::InvalidSettings> {
    if cfg.hidden.len() > SERVE_MAX_LAYERS || cfg.hidden.iter().any(|w| *w > SERVE_MAX_WIDTH) {
        return Err(dycot_interface::InvalidSettings::one(format!(
            "at most {SERVE_MAX_LAYERS} hidden layers of at most {SERVE_MAX_WIDTH} units"
        )));
    }
    if cfg.n_epochs > SERVE_MAX_EPOCHS {
        return Err(dycot_interface::InvalidSettings::one(format!("n_epochs is at most {SERVE_MAX_EPOCHS}")));
    }
    if cfg.n_envs.saturating_mul(cfg.n_steps) > SERVE_MAX_ROLLOUT {
        return Err(dycot_interface::InvalidSettings::one(format!("n_envs × n_steps is at most {SERVE_MAX_ROLLOUT}")));
    }
    Ok(())
}

/// Tenant `t`'s job `id` (another tenant's job is not found, as an unknown one is).
fn job_of(app: &App, t: usize, id: &str) -> ApiResult<Arc<crate::jobs::Job>> {
    app.tenants[t].jobs.lock().unwrap_or_else(|e| e.into_inner()).get(id).ok_or_else(|| ApiError::not_found("job"))
}

pub(super) async fn get_job(
    State(app): State<Arc<App>>,
    Extension(Who(t)): Extension<Who>,
    Path(job): Path<String>,
) -> ApiResult<Json<Value>> {
    Ok(Json(serde_json::to_value(job_of(&app, t, &job)?.view()).expect("views serialise")))
}

pub(super) async fn cancel_job(
    State(app): State<Arc<App>>,
    Extension(Who(t)): Extension<Who>,
    Path(job): Path<String>,
) -> ApiResult<StatusCode> {
    job_of(&app, t, &job)?.cancel();
    Ok(StatusCode::NO_CONTENT)
}
