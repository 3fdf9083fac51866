//! LLM settings: which backend, where, limits, and the model pool of each role.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use serde::{Deserialize, Serialize};

use super::{ollama, openai, replay, Backend, Client, LlmError, RetryPolicy, Role, Transcript};

/// The backend kinds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum BackendKind {
    /// A GGUF model in-process (the default: needs no server).
    Embedded,
    /// Ollama's native API.
    Ollama,
    /// An OpenAI-compatible server.
    Openai,
    /// Answers from a recorded transcript.
    Replay,
}

impl BackendKind {
    /// Parses `embedded`, `ollama`, `openai`, `replay`.
    pub fn parse(s: &str) -> Result<Self, LlmError> {
        match s {
            "ollama" => Ok(BackendKind::Ollama),
            "openai" => Ok(BackendKind::Openai),
            "replay" => Ok(BackendKind::Replay),
            "embedded" => Ok(BackendKind::Embedded),
            other => Err(LlmError::Config { detail: format!("unknown backend `{other}` (embedded, ollama, openai, replay)") }),
        }
    }
}

/// Model pools per role (appendix Table 1), tags included.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Pools {
    /// Environment understanding (Think).
    pub think: Vec<String>,
    /// Reward design (Code).
    pub code: Vec<String>,
    /// Error debugging (Repair).
    pub repair: Vec<String>,
    /// Performance analysis (Analysis).
    pub analysis: Vec<String>,
}

impl Default for Pools {
    fn default() -> Self {
        let v = |a: &[&str]| a.iter().map(|s| s.to_string()).collect();
        Pools {
            think: v(&["deepseek-r1:8b", "deepseek-coder:6.7b"]),
            code: v(&["qwen2.5-coder:7b", "codegemma:7b"]),
            repair: v(&["deepseek-coder:6.7b", "qwen2.5:7b"]),
            analysis: v(&["gemma3:4b", "llama3.1:8b"]),
        }
    }
}

impl Pools {
    /// Every pool holding just `model` (the embedded backend's pools).
    pub fn single(model: &str) -> Self {
        let v = vec![model.to_string()];
        Pools { think: v.clone(), code: v.clone(), repair: v.clone(), analysis: v }
    }

    /// The pool of `role` (ping uses the code pool).
    pub fn of(&self, role: Role) -> &[String] {
        match role {
            Role::Think => &self.think,
            Role::Code | Role::Ping => &self.code,
            Role::Repair => &self.repair,
            Role::Analysis => &self.analysis,
        }
    }
}

/// LLM configuration (the `[llm]` table of a run config).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LlmConfig {
    /// Backend kind.
    pub backend: BackendKind,
    /// Base URL (default: Ollama's `http://127.0.0.1:11434`, OpenAI's `http://127.0.0.1:8080`).
    pub url: Option<String>,
    /// API key for OpenAI-compatible servers (default `$OPENAI_API_KEY`); never written out.
    #[serde(skip_serializing)]
    pub api_key: Option<String>,
    /// Transcript to replay, for the replay backend.
    pub replay: Option<PathBuf>,
    /// GGUF file for the embedded backend (default: the bootstrapped SmolLM2-135M).
    pub model_path: Option<PathBuf>,
    /// CPU threads per embedded generation.
    pub threads: i32,
    /// Per-request timeout, seconds.
    pub timeout_s: f64,
    /// Requests in flight at once.
    pub max_in_flight: usize,
    /// Attempts per request (retryable failures only).
    pub attempts: u32,
    /// Model pools per role (for the embedded backend every pool holds the loaded model).
    pub pools: Pools,
}

impl Default for LlmConfig {
    fn default() -> Self {
        LlmConfig {
            backend: BackendKind::Embedded,
            url: None,
            api_key: None,
            replay: None,
            model_path: None,
            threads: 1,
            timeout_s: 300.0,
            max_in_flight: 4,
            attempts: 3,
            pools: Pools::default(),
        }
    }
}

impl LlmConfig {
    /// Builds the client this config describes.
    pub fn client(&self, transcript: Option<Arc<Transcript>>) -> Result<Client, LlmError> {
        if !(self.timeout_s > 0.0) || self.max_in_flight == 0 || self.attempts == 0 {
            return Err(LlmError::Config { detail: "timeout_s, max_in_flight and attempts must be positive".into() });
        }
        let timeout = Duration::from_secs_f64(self.timeout_s);
        let backend = match self.backend {
            BackendKind::Embedded => {
                let path = self.model_path.clone().unwrap_or_else(super::embedded::default_model_path);
                Backend::Embedded(super::embedded::Embedded::load(&path, self.threads)?)
            }
            BackendKind::Ollama => Backend::Ollama(ollama::Ollama::new(self.url.as_deref().unwrap_or(ollama::DEFAULT_URL), timeout)?),
            BackendKind::Openai => Backend::OpenAi(openai::OpenAi::new(self.url.as_deref().unwrap_or("http://127.0.0.1:8080"), self.api_key.clone(), timeout)?),
            BackendKind::Replay => {
                let path = self.replay.as_ref().ok_or_else(|| LlmError::Config { detail: "the replay backend needs a transcript (llm.replay or --replay)".into() })?;
                Backend::Replay(replay::Replay::from_file(path)?)
            }
        };
        Ok(Client::new(backend, self.max_in_flight, RetryPolicy { attempts: self.attempts, ..RetryPolicy::default() }, transcript))
    }
}
