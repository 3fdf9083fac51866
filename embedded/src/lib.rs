//! `dycot-embedded`: in-process inference of a GGUF model with llama.cpp, so DyCoT-RE runs on
//! a fresh machine with no LLM server at all.
//!
//! This crate owns loading a model, rendering chat messages with the template stored in the
//! GGUF (or a plain completion prompt when the model has none), temperature/seed sampling, and
//! grammar- or JSON-schema-constrained sampling. llama.cpp's own logs are silenced. It is kept
//! apart from the host because building llama.cpp is slow and it rarely changes.

#![warn(missing_docs)]

use std::num::NonZeroU32;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;
use std::time::Instant;

use llama_cpp_2::context::params::LlamaContextParams;
use llama_cpp_2::llama_backend::LlamaBackend;
use llama_cpp_2::llama_batch::LlamaBatch;
use llama_cpp_2::model::params::LlamaModelParams;
use llama_cpp_2::model::{LlamaChatMessage, LlamaChatTemplate, LlamaModel};
use llama_cpp_2::sampling::LlamaSampler;

/// Why loading or generating failed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum EmbeddedError {
    /// The model file is missing.
    #[error("model file {0} does not exist; run `bash scripts/bootstrap.sh` to fetch the default model")]
    Missing(PathBuf),
    /// llama.cpp could not load the file.
    #[error("cannot load GGUF model {path}: {detail}")]
    Load {
        /// The file.
        path: PathBuf,
        /// llama.cpp's reason.
        detail: String,
    },
    /// The prompt does not fit the context window.
    #[error("prompt of {tokens} tokens does not fit the {ctx}-token context")]
    PromptTooLong {
        /// Prompt tokens.
        tokens: usize,
        /// Context size.
        ctx: u32,
    },
    /// The grammar or JSON schema could not be compiled.
    #[error("invalid grammar: {0}")]
    Grammar(String),
    /// llama.cpp failed while generating.
    #[error("generation failed: {0}")]
    Generate(String),
}

/// Sampling settings for one generation.
#[derive(Debug, Clone, PartialEq)]
pub struct Sampling {
    /// Temperature; 0 or below samples greedily.
    pub temperature: f32,
    /// Seed of the sampler.
    pub seed: u32,
    /// Most tokens to generate.
    pub max_tokens: u32,
    /// Stop sequences (the output ends before the first one).
    pub stop: Vec<String>,
    /// A GBNF grammar the output must follow (root rule `root`).
    pub grammar: Option<String>,
    /// A JSON schema the output must follow (compiled to a grammar); ignored with `grammar`.
    pub json_schema: Option<String>,
    /// CPU threads (1 by default: generation collapses with OpenMP spinning when other work,
    /// such as RL rollouts, shares the cores).
    pub threads: i32,
    /// Most tokens of context (prompt + answer) the generation may use.
    pub n_ctx: u32,
}

impl Default for Sampling {
    fn default() -> Self {
        Sampling {
            temperature: 0.7,
            seed: 0,
            max_tokens: 256,
            stop: Vec::new(),
            grammar: None,
            json_schema: None,
            threads: 1,
            n_ctx: 8192,
        }
    }
}

/// One generation's text and timing.
#[derive(Debug, Clone, PartialEq)]
pub struct Generation {
    /// Generated text.
    pub text: String,
    /// Tokens in the prompt.
    pub prompt_tokens: u32,
    /// Tokens generated.
    pub completion_tokens: u32,
    /// Seconds spent on the prompt.
    pub prompt_seconds: f64,
    /// Seconds spent generating.
    pub generate_seconds: f64,
    /// The output hit `max_tokens` before ending on its own.
    pub truncated: bool,
}

fn backend() -> Result<&'static LlamaBackend, EmbeddedError> {
    static BACKEND: OnceLock<Result<LlamaBackend, String>> = OnceLock::new();
    BACKEND
        .get_or_init(|| {
            llama_cpp_2::send_logs_to_tracing(llama_cpp_2::LogOptions::default().with_logs_enabled(false));
            LlamaBackend::init().map_err(|e| e.to_string())
        })
        .as_ref()
        .map_err(|e| EmbeddedError::Load { path: PathBuf::new(), detail: e.clone() })
}

/// A loaded GGUF model.
pub struct EmbeddedModel {
    model: LlamaModel,
    /// llama.cpp may adjust the model while a context is created, so contexts are created one
    /// at a time; generations then run in parallel.
    new_context: std::sync::Mutex<()>,
    template: Option<LlamaChatTemplate>,
    path: PathBuf,
}

impl std::fmt::Debug for EmbeddedModel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("EmbeddedModel")
            .field("path", &self.path)
            .field("chat_template", &self.template.is_some())
            .finish()
    }
}

impl EmbeddedModel {
    /// Loads the model at `path` (CPU only, memory-mapped).
    pub fn load(path: &Path) -> Result<Self, EmbeddedError> {
        if !path.is_file() {
            return Err(EmbeddedError::Missing(path.to_path_buf()));
        }
        let backend = backend()?;
        let model = LlamaModel::load_from_file(backend, path, &LlamaModelParams::default())
            .map_err(|e| EmbeddedError::Load { path: path.to_path_buf(), detail: e.to_string() })?;
        let template = model.chat_template(None).ok();
        Ok(EmbeddedModel { model, new_context: std::sync::Mutex::new(()), template, path: path.to_path_buf() })
    }

    /// The file it was loaded from.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The context length the model was trained for (GGUF `<arch>.context_length`).
    pub fn trained_context(&self) -> u32 {
        self.model.n_ctx_train()
    }

    /// Tokens of `prompt` (a rendered prompt, special tokens parsed), as [`Self::generate`]
    /// will feed it.
    pub fn count_tokens(&self, prompt: &str) -> usize {
        self.model.vocab().tokenize(prompt.as_bytes(), true, true).len()
    }

    /// Whether the GGUF carries a chat template.
    pub fn has_chat_template(&self) -> bool {
        self.template.is_some()
    }

    /// Renders `(role, content)` messages with the model's chat template, or as a plain
    /// completion prompt when it has none.
    pub fn render(&self, messages: &[(String, String)]) -> Result<String, EmbeddedError> {
        if let Some(t) = &self.template {
            let chat: Result<Vec<LlamaChatMessage>, _> =
                messages.iter().map(|(r, c)| LlamaChatMessage::new(r.clone(), c.clone())).collect();
            let chat = chat.map_err(|e| EmbeddedError::Generate(format!("message holds a NUL byte: {e}")))?;
            if let Ok(text) = self.model.apply_chat_template(t, &chat, true) {
                return Ok(text);
            }
        }
        let mut text = String::new();
        for (role, content) in messages {
            text.push_str(&format!("{}: {}\n\n", capitalise(role), content));
        }
        text.push_str("Assistant: ");
        Ok(text)
    }

    /// Generates a continuation of `prompt`, in a context of at most `s.n_ctx` tokens sized
    /// to the prompt and `s.max_tokens` (a smaller context allocates less and starts faster).
    pub fn generate(&self, prompt: &str, s: &Sampling) -> Result<Generation, EmbeddedError> {
        self.generate_observed(prompt, s, &mut |_| {})
    }

    /// [`Self::generate`], calling `on_token` with the number of tokens generated so far after
    /// each one (for progress displays).
    pub fn generate_observed(
        &self,
        prompt: &str,
        s: &Sampling,
        on_token: &mut dyn FnMut(u32),
    ) -> Result<Generation, EmbeddedError> {
        let backend = backend()?;
        let threads = s.threads.max(1);
        let vocab = self.model.vocab();
        let tokens = vocab.tokenize(prompt.as_bytes(), true, true);
        let limit = s.n_ctx.max(64);
        if tokens.is_empty() || tokens.len() + 1 >= limit as usize {
            return Err(EmbeddedError::PromptTooLong { tokens: tokens.len(), ctx: limit });
        }
        let needed = (tokens.len() as u32 + s.max_tokens + 1).div_ceil(256) * 256;
        let n_ctx = needed.min(limit);
        let params = LlamaContextParams::default()
            .with_n_ctx(NonZeroU32::new(n_ctx))
            .with_n_batch(n_ctx)
            .with_n_threads(threads)
            .with_n_threads_batch(threads);
        let mut ctx = {
            let _one_at_a_time = self.new_context.lock().unwrap_or_else(|p| p.into_inner());
            self.model.new_context(backend, params).map_err(|e| EmbeddedError::Generate(e.to_string()))?
        };
        let ctx_size = ctx.n_ctx();
        let t0 = Instant::now();
        let mut batch = LlamaBatch::new(ctx_size as usize, 1);
        let last = tokens.len() - 1;
        for (i, t) in tokens.iter().enumerate() {
            batch.add(*t, i as i32, &[0], i == last).map_err(|e| EmbeddedError::Generate(e.to_string()))?;
        }
        ctx.decode(&mut batch).map_err(|e| EmbeddedError::Generate(e.to_string()))?;
        let prompt_seconds = t0.elapsed().as_secs_f64();

        let grammar = match (&s.grammar, &s.json_schema) {
            (Some(g), _) => Some(g.clone()),
            (None, Some(schema)) => {
                Some(llama_cpp_2::json_schema_to_grammar(schema).map_err(|e| EmbeddedError::Grammar(e.to_string()))?)
            }
            (None, None) => None,
        };
        let mut stages = Vec::new();
        if let Some(g) = &grammar {
            stages.push(
                LlamaSampler::grammar(&self.model, g, "root").map_err(|e| EmbeddedError::Grammar(e.to_string()))?,
            );
        }
        if s.temperature > 0.0 {
            stages.push(LlamaSampler::temp(s.temperature));
            stages.push(LlamaSampler::dist(s.seed));
        } else {
            stages.push(LlamaSampler::greedy());
        }
        let mut sampler = LlamaSampler::chain_simple(stages);

        let t1 = Instant::now();
        let mut bytes: Vec<u8> = Vec::new();
        let mut n_cur = tokens.len() as i32;
        let mut generated = 0u32;
        let mut truncated = true;
        while generated < s.max_tokens && (n_cur as u32) < ctx_size {
            let token = sampler.sample(&ctx, batch.n_tokens() - 1);
            if vocab.is_eog(token) {
                truncated = false;
                break;
            }
            bytes.extend(vocab.token_to_piece(token, false, None));
            generated += 1;
            on_token(generated);
            if let Some(cut) = first_stop(&bytes, &s.stop) {
                bytes.truncate(cut);
                truncated = false;
                break;
            }
            batch.clear();
            batch.add(token, n_cur, &[0], true).map_err(|e| EmbeddedError::Generate(e.to_string()))?;
            n_cur += 1;
            ctx.decode(&mut batch).map_err(|e| EmbeddedError::Generate(e.to_string()))?;
        }
        Ok(Generation {
            text: String::from_utf8_lossy(&bytes).into_owned(),
            prompt_tokens: tokens.len() as u32,
            completion_tokens: generated,
            prompt_seconds,
            generate_seconds: t1.elapsed().as_secs_f64(),
            truncated,
        })
    }
}

fn first_stop(bytes: &[u8], stops: &[String]) -> Option<usize> {
    stops.iter().filter(|s| !s.is_empty()).filter_map(|s| bytes.windows(s.len()).position(|w| w == s.as_bytes())).min()
}

fn capitalise(s: &str) -> String {
    let mut c = s.chars();
    match c.next() {
        Some(f) => f.to_uppercase().collect::<String>() + c.as_str(),
        None => String::new(),
    }
}
