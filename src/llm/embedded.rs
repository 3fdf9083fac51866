//! The embedded backend: a GGUF model run in-process by llama.cpp (`dycot-embedded`), the
//! default when no server is configured. Generation runs on tokio's blocking pool.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use dycot_embedded::{EmbeddedError, EmbeddedModel, Sampling};

use super::{LlmError, Request, Response};

/// File name of the default model in the model cache.
pub const DEFAULT_MODEL_FILE: &str = "SmolLM2-135M-Instruct.Q4_1.gguf";

/// The default model's path: `$DYCOT_MODEL`, else `$DYCOT_CACHE_DIR/models/…`, else
/// `~/.cache/dycot/models/…` (where `scripts/bootstrap.sh` puts it).
pub fn default_model_path() -> PathBuf {
    if let Some(p) = std::env::var_os("DYCOT_MODEL") {
        return PathBuf::from(p);
    }
    let base = std::env::var_os("DYCOT_CACHE_DIR").map(PathBuf::from).unwrap_or_else(|| {
        std::env::var_os("HOME").map(PathBuf::from).unwrap_or_else(std::env::temp_dir).join(".cache/dycot")
    });
    base.join("models").join(DEFAULT_MODEL_FILE)
}

/// An in-process model.
#[derive(Debug, Clone)]
pub struct Embedded {
    model: Arc<EmbeddedModel>,
    name: String,
    threads: i32,
}

fn err(model: &str, e: EmbeddedError) -> LlmError {
    match e {
        EmbeddedError::Missing(_) | EmbeddedError::Load { .. } => LlmError::Config { detail: e.to_string() },
        other => LlmError::BadOutput { backend: "embedded".into(), model: model.into(), detail: other.to_string() },
    }
}

impl Embedded {
    /// Loads the GGUF at `path`; `threads` CPU threads per generation.
    pub fn load(path: &Path, threads: i32) -> Result<Self, LlmError> {
        let name = path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_else(|| "model".into());
        let model = EmbeddedModel::load(path).map_err(|e| err(&name, e))?;
        Ok(Embedded { model: Arc::new(model), name, threads: threads.max(1) })
    }

    /// The model's name (its file stem), which is what every pool holds for this backend.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// The context length the model was trained for.
    pub fn trained_context(&self) -> u32 {
        self.model.trained_context()
    }

    /// `(prompt tokens, trained context)` of `messages` rendered with the chat template, as
    /// [`Self::complete`] would feed them.
    pub fn measure(&self, messages: &[super::Message]) -> (u32, u32) {
        let pairs: Vec<(String, String)> = messages.iter().map(|m| (m.role.clone(), m.content.clone())).collect();
        let tokens = match self.model.render(&pairs) {
            Ok(p) => self.model.count_tokens(&p),
            // Rendering fails only on a NUL byte; generation then reports it.
            Err(_) => 0,
        };
        (tokens as u32, self.model.trained_context())
    }

    /// One completion (the request's model name is informational: one model is loaded);
    /// `on_token` hears how many tokens are generated as they come.
    pub async fn complete(
        &self,
        req: &Request,
        on_token: Option<super::progress::TokenObserver>,
    ) -> Result<Response, LlmError> {
        let messages: Vec<(String, String)> =
            req.messages.iter().map(|m| (m.role.clone(), m.content.clone())).collect();
        let sampling = Sampling {
            temperature: req.temperature,
            seed: req.seed.map(|s| s as u32).unwrap_or(0),
            max_tokens: req.max_tokens,
            stop: req.stop.clone(),
            grammar: req.grammar.clone(),
            json_schema: req.json_schema.as_ref().map(|s| s.to_string()),
            threads: self.threads,
            n_ctx: req.num_ctx.unwrap_or_else(|| self.model.trained_context()),
        };
        let (model, name) = (self.model.clone(), self.name.clone());
        let t0 = std::time::Instant::now();
        let generation = tokio::task::spawn_blocking(move || {
            let prompt = model.render(&messages)?;
            model.generate_observed(&prompt, &sampling, &mut |n| {
                if let Some(o) = &on_token {
                    o.tokens(n)
                }
            })
        })
        .await
        .map_err(|e| LlmError::BadOutput {
            backend: "embedded".into(),
            model: name.clone(),
            detail: format!("generation thread failed: {e}"),
        })?
        .map_err(|e| err(&name, e))?;
        if generation.truncated && req.json_schema.is_some() {
            return Err(LlmError::BadOutput {
                backend: "embedded".into(),
                model: name,
                detail: format!("output truncated at {} tokens", req.max_tokens),
            });
        }
        Ok(Response {
            text: generation.text,
            prompt_tokens: generation.prompt_tokens,
            completion_tokens: generation.completion_tokens,
            latency_ms: t0.elapsed().as_secs_f64() * 1e3,
            backend: "embedded".into(),
            model: self.name.clone(),
        })
    }
}
