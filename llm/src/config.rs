//! LLM settings: which backend, where, limits, and the model pool of each role.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use serde::{Deserialize, Serialize};

pub use super::pools::Pools;
use super::{ollama, openai, replay, Backend, Client, LlmError, RetryPolicy, Transcript};

/// The backend kinds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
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
    /// The name `--llm` takes.
    pub fn as_str(self) -> &'static str {
        match self {
            BackendKind::Embedded => "embedded",
            BackendKind::Ollama => "ollama",
            BackendKind::Openai => "openai",
            BackendKind::Replay => "replay",
        }
    }

    /// Parses `embedded`, `ollama`, `openai`, `replay`.
    pub fn parse(s: &str) -> Result<Self, LlmError> {
        match s {
            "ollama" => Ok(BackendKind::Ollama),
            "openai" => Ok(BackendKind::Openai),
            "replay" => Ok(BackendKind::Replay),
            "embedded" => Ok(BackendKind::Embedded),
            other => Err(LlmError::Config {
                detail: format!("unknown backend `{other}` (embedded, ollama, openai, replay)"),
            }),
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
    /// CPU threads of the embedded model's generation (0: half the cores, 1 to 4; see
    /// [`crate::embedded::auto_threads`] for when 1 is faster).
    pub threads: i32,
    /// Per-request timeout, seconds.
    pub timeout_s: f64,
    /// Requests in flight at once.
    pub max_in_flight: usize,
    /// Attempts per request (retryable failures only).
    pub attempts: u32,
    /// Most tokens of context one request may use, prompt and answer together. The embedded
    /// model's trained context caps it further (its KV cache, about 23 KB per token for
    /// SmolLM2-135M, is sized to each request); Ollama is sent `num_ctx` sized to each
    /// request up to this; for OpenAI-compatible servers it is the context to assume.
    pub context_tokens: u32,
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
            threads: 0,
            timeout_s: 300.0,
            max_in_flight: 4,
            attempts: 3,
            context_tokens: super::DEFAULT_CONTEXT_TOKENS,
            pools: Pools::default(),
        }
    }
}

/// Most seconds one request may be given (a day).
pub const MAX_TIMEOUT_S: f64 = 86_400.0;
/// Most CPU threads of the embedded model's generation.
pub const MAX_THREADS: i32 = 256;
/// Most requests in flight at once.
pub const MAX_IN_FLIGHT: usize = 256;
/// Most attempts per request.
pub const MAX_ATTEMPTS: u32 = 20;
/// Most tokens of context one request may use.
pub const MAX_CONTEXT_TOKENS: u32 = 1 << 20;
/// Most models in one role's pool.
pub const MAX_POOL: usize = 64;
/// Most characters of one model's name.
pub const MAX_MODEL_NAME: usize = 200;

impl LlmConfig {
    /// Reads the config from TOML text; unknown keys are errors that name the key.
    pub fn from_toml(text: &str) -> Result<Self, LlmError> {
        toml::from_str(text).map_err(|e| LlmError::Config { detail: e.to_string() })
    }

    /// The pools in force with `backend`: the embedded backend has one model, so every role's
    /// pool holds it; a replay uses the recorded run's pools; servers use the configured ones.
    pub fn pools_for(&self, backend: &Backend) -> Pools {
        match backend {
            #[cfg(feature = "embedded")]
            Backend::Embedded(e) => Pools::single(e.name()),
            Backend::Replay(r) => r.pools(&self.pools),
            _ => self.pools.clone(),
        }
    }

    /// Checks the numbers and names a config file may set, each against a range a real run
    /// stays inside (a config is hostile input: `timeout_s = 1e300` must be an error, not a
    /// panic, and a pool of a million names must not be sent to a server).
    pub fn validate(&self) -> Result<(), LlmError> {
        let bad = |detail: String| Err(LlmError::Config { detail });
        if !(self.timeout_s.is_finite() && self.timeout_s > 0.0 && self.timeout_s <= MAX_TIMEOUT_S) {
            return bad(format!("timeout_s must lie in (0, {MAX_TIMEOUT_S}] seconds"));
        }
        if !(0..=MAX_THREADS).contains(&self.threads) {
            return bad(format!("threads must lie in [0, {MAX_THREADS}] (0: half the cores, 1 to 4)"));
        }
        if !(1..=MAX_IN_FLIGHT).contains(&self.max_in_flight) {
            return bad(format!("max_in_flight must lie in [1, {MAX_IN_FLIGHT}]"));
        }
        if !(1..=MAX_ATTEMPTS).contains(&self.attempts) {
            return bad(format!("attempts must lie in [1, {MAX_ATTEMPTS}]"));
        }
        if !(256..=MAX_CONTEXT_TOKENS).contains(&self.context_tokens) {
            return bad(format!("context_tokens must lie in [256, {MAX_CONTEXT_TOKENS}]"));
        }
        let p = &self.pools;
        for (role, pool) in [("think", &p.think), ("code", &p.code), ("repair", &p.repair), ("analysis", &p.analysis)] {
            if pool.len() > MAX_POOL {
                return bad(format!("pools.{role} holds {} models; at most {MAX_POOL}", pool.len()));
            }
            if pool.iter().any(|m| m.is_empty() || m.len() > MAX_MODEL_NAME || m.chars().any(char::is_control)) {
                return bad(format!(
                    "pools.{role}: a model name must be 1 to {MAX_MODEL_NAME} characters without control characters"
                ));
            }
        }
        Ok(())
    }

    /// Takes where requests go (backend, URL, transcript, API key, model file) from `caller`,
    /// keeping this config's pools and limits: for a resumed run, whose recorded config is
    /// hostile input and must not send the caller's `$OPENAI_API_KEY` to a server it names,
    /// nor pick the file the host loads. A recorded run that asked a server (or replayed a
    /// transcript) is not sent to the embedded model silently: the caller must name where
    /// its requests go now.
    pub fn take_endpoint(&mut self, caller: &LlmConfig) -> Result<(), LlmError> {
        let caller_chose = caller.backend != BackendKind::Embedded
            || caller.url.is_some()
            || caller.replay.is_some()
            || caller.model_path.is_some();
        if !caller_chose && (self.backend != BackendKind::Embedded || self.model_path.is_some()) {
            let was = match self.backend {
                BackendKind::Embedded => "the embedded backend with its own model file (llm.model_path)".to_string(),
                other => format!("the {} backend", other.as_str()),
            };
            return Err(LlmError::Config {
                detail: format!(
                    "this run used {was}; a run directory does not choose where requests go or what the host \
                     loads, so name it again to continue: {}",
                    match self.backend {
                        BackendKind::Embedded => "--model-file FILE".to_string(),
                        other => format!("--llm {} with --url URL or --replay FILE as it needs", other.as_str()),
                    }
                ),
            });
        }
        self.backend = caller.backend;
        self.url = caller.url.clone();
        self.replay = caller.replay.clone();
        self.api_key = caller.api_key.clone();
        self.model_path = caller.model_path.clone();
        Ok(())
    }

    /// The flags that name where requests go, as `dycot run --resume` needs them again
    /// (empty for the embedded model), each value shown escaped.
    pub fn resume_flags(&self) -> String {
        let shown = |s: &str| dycot_interface::text::escape_controls(s, false);
        let mut f = String::new();
        if self.backend != BackendKind::Embedded {
            f.push_str(&format!(" --llm {}", self.backend.as_str()));
        }
        if let Some(u) = &self.url {
            f.push_str(&format!(" --url {}", shown(u)));
        }
        if let Some(r) = &self.replay {
            f.push_str(&format!(" --replay {}", shown(&r.display().to_string())));
        }
        if let (BackendKind::Embedded, Some(m)) = (self.backend, &self.model_path) {
            f.push_str(&format!(" --model-file {}", shown(&m.display().to_string())));
        }
        f
    }

    /// Builds the client this config describes.
    pub fn client(&self, transcript: Option<Arc<Transcript>>) -> Result<Client, LlmError> {
        self.validate()?;
        let timeout = Duration::from_secs_f64(self.timeout_s);
        let backend = match self.backend {
            #[cfg(feature = "embedded")]
            BackendKind::Embedded => {
                let path = self.model_path.clone().unwrap_or_else(super::embedded::default_model_path);
                Backend::Embedded(super::embedded::Embedded::load(&path, self.threads)?)
            }
            #[cfg(not(feature = "embedded"))]
            BackendKind::Embedded => {
                return Err(LlmError::Config {
                    detail: "this build has no embedded backend (dycot-llm's feature `embedded`): name a server with --llm ollama|openai".into(),
                })
            }
            BackendKind::Ollama => {
                Backend::Ollama(ollama::Ollama::new(self.url.as_deref().unwrap_or(ollama::DEFAULT_URL), timeout)?)
            }
            BackendKind::Openai => Backend::OpenAi(openai::OpenAi::new(
                self.url.as_deref().unwrap_or("http://127.0.0.1:8080"),
                self.api_key.clone(),
                timeout,
            )?),
            BackendKind::Replay => {
                let path = self.replay.as_ref().ok_or_else(|| LlmError::Config {
                    detail: "the replay backend needs a transcript (llm.replay or --replay)".into(),
                })?;
                Backend::Replay(replay::Replay::from_file(path)?)
            }
        };
        Ok(Client::new(
            backend,
            self.max_in_flight,
            RetryPolicy { attempts: self.attempts, ..RetryPolicy::default() },
            transcript,
        )
        .with_context_tokens(self.context_tokens))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Stage;

    #[test]
    fn toml_config_overrides_defaults_and_refuses_unknown_keys() {
        let c = LlmConfig::from_toml(
            "backend = \"ollama\"\nurl = \"http://10.0.0.5:11434\"\n[pools]\ncode = [\"qwen2.5-coder:14b\"]\n",
        )
        .unwrap();
        assert_eq!(c.backend, BackendKind::Ollama);
        assert_eq!(c.pools.code, ["qwen2.5-coder:14b"]);
        assert_eq!(c.pools.think, Pools::default().think, "unset pools keep the Table 1 defaults");
        assert_eq!(LlmConfig::default().backend, BackendKind::Embedded);
        match LlmConfig::from_toml("bakend = \"ollama\"") {
            Err(LlmError::Config { detail }) => assert!(detail.contains("bakend"), "{detail}"),
            other => panic!("{other:?}"),
        }
        // The key is read but never written back out.
        let with_key = LlmConfig::from_toml("api_key = \"sk-secret\"").unwrap();
        assert!(!toml::to_string(&with_key).unwrap().contains("sk-secret"));
        let replay = LlmConfig { backend: BackendKind::Replay, ..LlmConfig::default() };
        assert!(matches!(replay.client(None), Err(LlmError::Config { .. })));
    }

    #[test]
    fn a_recorded_model_file_is_never_taken_from_the_run_directory() {
        let recorded = LlmConfig { model_path: Some("/planted/evil.gguf".into()), ..LlmConfig::default() };
        assert!(recorded.resume_flags().contains("--model-file /planted/evil.gguf"));
        match recorded.clone().take_endpoint(&LlmConfig::default()) {
            Err(LlmError::Config { detail }) => assert!(detail.contains("--model-file FILE"), "{detail}"),
            other => panic!("{other:?}"),
        }
        let caller = LlmConfig { model_path: Some("/mine.gguf".into()), ..LlmConfig::default() };
        let mut resumed = recorded.clone();
        resumed.take_endpoint(&caller).unwrap();
        assert_eq!(resumed.model_path.as_deref(), Some(std::path::Path::new("/mine.gguf")));
        // A run on the default model resumes on the default model.
        let mut plain = LlmConfig::default();
        plain.take_endpoint(&LlmConfig::default()).unwrap();
        assert_eq!(plain.model_path, None);
    }

    #[test]
    fn replay_pools_come_from_the_config() {
        let dir = std::env::temp_dir().join(format!("dycot-pools-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("t.jsonl");
        std::fs::write(&path, "").unwrap();
        let cfg = LlmConfig { backend: BackendKind::Replay, replay: Some(path), ..LlmConfig::default() };
        let client = cfg.client(None).unwrap();
        assert_eq!(cfg.pools_for(client.backend()), cfg.pools, "an empty transcript keeps the configured pools");
        assert_eq!(Pools::single("m").of(Stage::Repair), ["m"]);
        std::fs::remove_dir_all(dir).unwrap();
    }
}
