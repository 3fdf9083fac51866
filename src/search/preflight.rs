//! Checks made before a run directory exists: that the LLM backend answers and offers the
//! models the run will ask for, that the `ray` executor's cluster answers, and that a
//! gymnasium env's worker starts. A run that cannot start fails once, with what to do,
//! instead of creating its directory and failing at its first call.

use std::time::Duration;

use super::{Method, Result, RunConfig, SearchError};
use dycot_llm::config::BackendKind;
use dycot_llm::Stage;

/// How long the reachability check waits for a server.
const REACH_TIMEOUT: Duration = Duration::from_secs(5);

/// The roles a method asks models for.
fn roles(method: Method) -> &'static [Stage] {
    match method {
        Method::Dycot => &[Stage::Think, Stage::Code, Stage::Repair, Stage::Analysis],
        Method::Eureka => &[Stage::Code],
        Method::ZeroShot => &[Stage::Code, Stage::Repair],
        Method::Human => &[],
    }
}

/// Fails with what to do when the run's backend cannot serve it: a server that does not
/// answer, or one without a model the pools (or `--fixed-model`) name. The embedded and replay
/// backends are checked when they load (a missing model file, a transcript that is not one).
pub async fn check(cfg: &RunConfig) -> Result<()> {
    if crate::gym::is_gym(&cfg.env) {
        // The descriptor and one env made, reset and shape-checked by a worker, before the run
        // directory exists.
        let d = cfg.gym.load(&cfg.env).map_err(|e| SearchError::Refused(e.to_string()))?;
        dycot_envs::vec_env(d, 1, 0).map_err(|e| SearchError::Refused(format!("`{}`: {e}", cfg.env)))?;
    }
    if cfg.executor.kind == crate::executor::ExecutorKind::Ray {
        crate::executor::ray::RayExecutor::connect(&cfg.executor, Default::default())
            .await
            .map_err(|e| SearchError::Cluster(format!("{e}\nthe run did not start (--executor ray)")))?;
    }
    if cfg.search.method == Method::Human || !matches!(cfg.llm.backend, BackendKind::Ollama | BackendKind::Openai) {
        return Ok(());
    }
    let mut quick = cfg.llm.clone();
    quick.timeout_s = REACH_TIMEOUT.as_secs_f64();
    quick.attempts = 1;
    let client = quick.client(None)?;
    let backend = client.backend();
    let url = backend.url().unwrap_or_default();
    let (name, start) = match cfg.llm.backend {
        BackendKind::Ollama => ("Ollama", "start it with `ollama serve`"),
        _ => ("OpenAI-compatible", "start the server"),
    };
    let offered = match backend.list_models().await {
        Ok(m) => m,
        Err(e) => {
            return Err(SearchError::Llm(format!(
                "the {name} server at {url} does not answer ({e}); {start}, pass --url for another address, or run with the embedded model (--llm embedded)"
            )))
        }
    };
    let wanted: Vec<String> = match &cfg.search.fixed_model {
        Some(m) => vec![m.clone()],
        None => {
            let mut w: Vec<String> =
                roles(cfg.search.method).iter().flat_map(|r| cfg.llm.pools.of(*r).iter().cloned()).collect();
            w.sort();
            w.dedup();
            w
        }
    };
    let has = |m: &str| offered.iter().any(|o| o == m || *o == format!("{m}:latest"));
    let missing: Vec<&String> = wanted.iter().filter(|m| !has(m)).collect();
    if missing.is_empty() {
        return Ok(());
    }
    let names = missing.iter().map(|m| format!("`{m}`")).collect::<Vec<_>>().join(", ");
    let listed = if offered.is_empty() { "none".to_string() } else { offered.join(", ") };
    Err(SearchError::Llm(match cfg.llm.backend {
        BackendKind::Ollama => format!(
            "the Ollama server at {url} has no {names} (it has: {listed}); pull them (`ollama pull {}`) or name the models to use in [llm.pools] of a run.toml (see README: Using a real model server)",
            missing[0]
        ),
        _ => format!(
            "the server at {url} offers {listed}, not {names}; name the models to use in [llm.pools] of a run.toml (think, code, repair, analysis; see README: Using a real model server), or --fixed-model <one of them>"
        ),
    }))
}
