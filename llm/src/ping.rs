//! `dycot llm ping`: one short request that shows a backend answers, and which model.

use crate::config::{BackendKind, LlmConfig};
use crate::{Backend, LlmError, Message, Request, Role};

/// The config of a ping of `backend` (one attempt, `timeout_s`); for the embedded backend a
/// `model` that names an existing file is the GGUF file to load.
pub fn config(
    backend: BackendKind,
    url: Option<String>,
    replay: Option<std::path::PathBuf>,
    timeout_s: f64,
    model: Option<&str>,
) -> LlmConfig {
    let mut cfg = LlmConfig { backend, url, replay, timeout_s, attempts: 1, ..LlmConfig::default() };
    if cfg.backend == BackendKind::Embedded {
        if let Some(m) = model.filter(|m| std::path::Path::new(m).is_file()) {
            cfg.model_path = Some(std::path::PathBuf::from(m));
        }
    }
    cfg
}

/// The model a ping asks for: the embedded backend's loaded model, a replay's recorded one,
/// `requested`, or the first of the Code pool.
pub fn model(cfg: &LlmConfig, backend: &Backend, requested: Option<String>) -> Result<String, LlmError> {
    let refuse = |detail: String| Err(LlmError::Config { detail });
    match (requested, backend) {
        #[cfg(feature = "embedded")]
        (Some(m), Backend::Embedded(e)) if m != e.name() && cfg.model_path.is_none() => {
            refuse(format!("--model `{m}`: no such GGUF file; the embedded backend's default model is `{}`", e.name()))
        }
        #[cfg(feature = "embedded")]
        (_, Backend::Embedded(e)) => Ok(e.name().to_string()),
        (Some(m), Backend::Replay(r)) if !r.models().contains(&m) => {
            refuse(format!("--model `{m}`: the transcript has no answers of it; it has: {}", r.models().join(", ")))
        }
        (Some(m), _) => Ok(m),
        (None, _) => Ok(cfg.pools.code.first().cloned().unwrap_or_default()),
    }
}

/// The ping request to `model`: one sentence, at most 48 tokens.
pub fn request(model: &str) -> Request {
    let mut req = Request::new(
        Role::Ping,
        model,
        vec![Message::user("Reply with one short sentence: what is a reward function?")],
    );
    req.max_tokens = 48;
    req
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::replay::Replay;

    #[test]
    fn a_ping_asks_the_named_or_the_first_code_model_and_refuses_one_a_replay_lacks() {
        let cfg = config(BackendKind::Replay, None, None, 5.0, None);
        let replay = Backend::Replay(Replay::from_entries(Vec::new()));
        assert_eq!(model(&cfg, &replay, None).unwrap(), cfg.pools.code[0]);
        let e = model(&cfg, &replay, Some("gpt-x".into())).unwrap_err().to_string();
        assert!(e.contains("--model `gpt-x`") && e.contains("no answers"), "{e}");
        let req = request("m");
        assert_eq!((req.role, req.max_tokens, req.model.as_str()), (Role::Ping, 48, "m"));
        // A model name that is not a file is not taken as the embedded backend's GGUF file.
        assert_eq!(config(BackendKind::Embedded, None, None, 5.0, Some("no/such.gguf")).model_path, None);
    }
}
