//! `dycot-llm`: LLM backends for the four stages (Think, Code, Repair, Analysis) behind one async interface.
//!
//! A [`Request`] carries the role, model, messages, sampling settings and optional
//! structured-output constraints; a [`Response`] the text, token counts, latency and who
//! produced it. [`Client`] bounds concurrency per backend, retries with backoff only where a
//! retry can help (refused connections, timeouts, 429/5xx), and appends every call to the
//! run's [`Transcript`]. Backends: [`ollama`], [`openai`] (any OpenAI-compatible server) and
//! [`replay`] (answers from a recorded transcript) and [`embedded`] (a GGUF model run
//! in-process by llama.cpp, the default when no server is configured).
//!
//! It owns requests, backends, retries, transcripts, replay and the model pools per stage
//! ([`Stage`], [`pools`]). It does not build prompts, choose models (the search's model
//! selector does) or read answers for code: those belong to the search (`dycot`). The
//! llama.cpp backend is behind the `embedded` feature (on by default); without it the crate
//! links no native code.

#![warn(missing_docs)]

pub mod body;
pub mod config;
#[cfg(feature = "embedded")]
pub mod embedded;
pub mod ollama;
pub mod openai;
pub mod ping;
pub mod pools;
pub mod progress;
pub mod replay;
pub mod transcript;
pub mod truncated;

use std::sync::Arc;
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};
use tokio::sync::Semaphore;

pub use transcript::{Transcript, TranscriptError};

/// A stage of the loop that asks a model; each has its own pool ([`pools::Pools`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Stage {
    /// Decomposes the task into sub-goals.
    Think,
    /// Writes reward code.
    Code,
    /// Fixes code that failed.
    Repair,
    /// Reads training results and revises the reward.
    Analysis,
}

impl Stage {
    /// Every stage, in loop order.
    pub const ALL: [Stage; 4] = [Stage::Think, Stage::Code, Stage::Repair, Stage::Analysis];

    /// The stage's name (`think`, `code`, `repair`, `analysis`).
    pub fn as_str(self) -> &'static str {
        match self {
            Stage::Think => "think",
            Stage::Code => "code",
            Stage::Repair => "repair",
            Stage::Analysis => "analysis",
        }
    }

    /// The stage's name as prose writes it (`Think`, `Code`, `Repair`, `Analysis`).
    pub fn title(self) -> &'static str {
        match self {
            Stage::Think => "Think",
            Stage::Code => "Code",
            Stage::Repair => "Repair",
            Stage::Analysis => "Analysis",
        }
    }

    /// The stage called `name`.
    pub fn parse(name: &str) -> Option<Stage> {
        Stage::ALL.into_iter().find(|s| s.as_str() == name)
    }
}

impl std::fmt::Display for Stage {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// What a request is for: a stage of the loop, or a connectivity check. Serialised as the
/// stage's name, or `ping`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Role {
    /// A stage of the loop.
    Stage(Stage),
    /// A connectivity check (`dycot llm ping`).
    Ping,
}

impl Role {
    /// `think`, `code`, `repair`, `analysis` or `ping`.
    pub fn as_str(self) -> &'static str {
        match self {
            Role::Stage(s) => s.as_str(),
            Role::Ping => "ping",
        }
    }

    /// The stage, unless this is a ping.
    pub fn stage(self) -> Option<Stage> {
        match self {
            Role::Stage(s) => Some(s),
            Role::Ping => None,
        }
    }
}

impl From<Stage> for Role {
    fn from(s: Stage) -> Self {
        Role::Stage(s)
    }
}

impl Serialize for Role {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(self.as_str())
    }
}

impl<'de> Deserialize<'de> for Role {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let name = String::deserialize(d)?;
        match Stage::parse(&name) {
            Some(s) => Ok(Role::Stage(s)),
            None if name == "ping" => Ok(Role::Ping),
            None => Err(serde::de::Error::custom(format!(
                "unknown role `{}` (think, code, repair, analysis, ping)",
                name.escape_debug().take(64).collect::<String>()
            ))),
        }
    }
}

/// One chat message.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Message {
    /// `system`, `user` or `assistant`.
    pub role: String,
    /// The text.
    pub content: String,
}

impl Message {
    /// A system message.
    pub fn system(content: impl Into<String>) -> Self {
        Message { role: "system".into(), content: content.into() }
    }

    /// A user message.
    pub fn user(content: impl Into<String>) -> Self {
        Message { role: "user".into(), content: content.into() }
    }
}

/// Where in a search a request was made (for transcripts and replay); the stage is the
/// request's [`Role`].
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Tag {
    /// Search iteration.
    pub iteration: Option<u32>,
    /// Candidate index within the iteration.
    pub candidate: Option<u32>,
}

/// A completion request.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Request {
    /// The role asking.
    pub role: Role,
    /// Model name as the backend knows it (e.g. `qwen2.5-coder:7b`).
    pub model: String,
    /// The conversation.
    pub messages: Vec<Message>,
    /// Sampling temperature.
    pub temperature: f32,
    /// Sampling seed, where the backend supports one.
    pub seed: Option<u64>,
    /// Most tokens to generate.
    pub max_tokens: u32,
    /// Stop sequences.
    pub stop: Vec<String>,
    /// Constrain the output to JSON matching this schema.
    pub json_schema: Option<serde_json::Value>,
    /// Constrain the output with a GBNF grammar (llama.cpp servers, the embedded backend).
    pub grammar: Option<String>,
    /// Where in the search this request belongs.
    pub tag: Tag,
    /// Context window (prompt + answer tokens) to ask the server for: set by [`Client`] from
    /// the prompt's budget (Ollama's `num_ctx`).
    #[serde(default)]
    pub num_ctx: Option<u32>,
}

impl Request {
    /// A request with default sampling settings (temperature 0.7, 512 tokens).
    pub fn new(role: impl Into<Role>, model: impl Into<String>, messages: Vec<Message>) -> Self {
        Request {
            role: role.into(),
            model: model.into(),
            messages,
            temperature: 0.7,
            seed: None,
            max_tokens: 512,
            stop: Vec::new(),
            json_schema: None,
            grammar: None,
            tag: Tag::default(),
            num_ctx: None,
        }
    }
}

/// A completion.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Response {
    /// Generated text.
    pub text: String,
    /// Prompt tokens, as the backend counted them.
    pub prompt_tokens: u32,
    /// Generated tokens.
    pub completion_tokens: u32,
    /// Wall-clock latency of the successful attempt.
    pub latency_ms: f64,
    /// Backend name (`ollama`, `openai`, `replay`, `embedded`).
    pub backend: String,
    /// Model that answered.
    pub model: String,
}

/// What went wrong talking to a model; every message names the backend and model, and says
/// what to do.
#[derive(Debug, Clone, PartialEq, thiserror::Error, Serialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum LlmError {
    /// Nothing listens at the URL.
    #[error("{backend}: cannot connect to {url} ({detail}); is the server running?{hint}")]
    Connect {
        /// Backend name.
        backend: String,
        /// Base URL.
        url: String,
        /// The underlying error.
        detail: String,
        /// What to do.
        hint: String,
    },
    /// The server did not answer in time.
    #[error("{backend}: {model} did not answer within {seconds:.0} s at {url}")]
    Timeout {
        /// Backend name.
        backend: String,
        /// Model.
        model: String,
        /// Base URL.
        url: String,
        /// The timeout.
        seconds: f64,
    },
    /// The model does not exist on the server.
    #[error("{backend}: model {model} not found on {url} — {hint}")]
    ModelNotFound {
        /// Backend name.
        backend: String,
        /// Model.
        model: String,
        /// Base URL.
        url: String,
        /// How to get it.
        hint: String,
    },
    /// The server answered with an HTTP error.
    #[error("{backend}: HTTP {status} from {url} for {model}: {body}")]
    Http {
        /// Backend name.
        backend: String,
        /// Model.
        model: String,
        /// Base URL.
        url: String,
        /// Status code.
        status: u16,
        /// Start of the body.
        body: String,
    },
    /// The answer could not be read, was empty, or was cut off.
    #[error("{backend}: {model} gave an unusable answer: {detail}")]
    BadOutput {
        /// Backend name.
        backend: String,
        /// Model.
        model: String,
        /// What was wrong (empty, truncated, not JSON, malformed body).
        detail: String,
    },
    /// The prompt and its answer budget do not fit the model's context; nothing was sent.
    #[error(
        "{backend}: the {stage} prompt is {prompt_tokens} tokens ({counted}), which with the {answer_tokens}-token answer budget exceeds the {context}-token context of {model}; {hint}"
    )]
    PromptTooLong {
        /// Backend name.
        backend: &'static str,
        /// Model.
        model: String,
        /// The search stage (`think`, `code`, `repair`, `analysis`, `ping`).
        stage: String,
        /// Prompt tokens.
        prompt_tokens: u32,
        /// The answer's token budget (`max_tokens`).
        answer_tokens: u32,
        /// Tokens of context available.
        context: u32,
        /// How the prompt was measured: the model's tokenizer or a conservative estimate.
        counted: &'static str,
        /// The settings to change.
        hint: String,
    },
    /// The replay transcript has no answer for this request.
    #[error("replay: {detail}")]
    Replay {
        /// Which request found nothing.
        detail: String,
    },
    /// The client is misconfigured.
    #[error("configuration: {detail}")]
    Config {
        /// What is wrong.
        detail: String,
    },
}

impl LlmError {
    /// Whether another attempt may succeed.
    pub fn retryable(&self) -> bool {
        match self {
            LlmError::Connect { .. } | LlmError::Timeout { .. } => true,
            LlmError::Http { status, .. } => *status == 429 || *status >= 500,
            _ => false,
        }
    }

    /// Stable name of the error class.
    pub fn kind(&self) -> &'static str {
        match self {
            LlmError::Connect { .. } => "connect",
            LlmError::Timeout { .. } => "timeout",
            LlmError::ModelNotFound { .. } => "model_not_found",
            LlmError::Http { .. } => "http",
            LlmError::BadOutput { .. } => "bad_output",
            LlmError::PromptTooLong { .. } => "prompt_too_long",
            LlmError::Replay { .. } => "replay",
            LlmError::Config { .. } => "config",
        }
    }
}

/// A backend.
#[derive(Debug)]
pub enum Backend {
    /// Ollama's native API.
    Ollama(ollama::Ollama),
    /// An OpenAI-compatible server.
    OpenAi(openai::OpenAi),
    /// Recorded answers.
    Replay(replay::Replay),
    /// A GGUF model in-process (llama.cpp).
    #[cfg(feature = "embedded")]
    Embedded(embedded::Embedded),
}

impl Backend {
    /// Backend name.
    pub fn name(&self) -> &'static str {
        match self {
            Backend::Ollama(_) => "ollama",
            Backend::OpenAi(_) => "openai",
            Backend::Replay(_) => "replay",
            #[cfg(feature = "embedded")]
            Backend::Embedded(_) => "embedded",
        }
    }

    /// The server's base URL, for servers.
    pub fn url(&self) -> Option<&str> {
        match self {
            Backend::Ollama(b) => Some(b.url()),
            Backend::OpenAi(b) => Some(b.url()),
            Backend::Replay(_) => None,
            #[cfg(feature = "embedded")]
            Backend::Embedded(_) => None,
        }
    }

    async fn complete_once(
        &self,
        req: &Request,
        on_token: Option<&progress::TokenObserver>,
    ) -> Result<Response, LlmError> {
        match self {
            Backend::Ollama(b) => b.complete(req).await,
            Backend::OpenAi(b) => b.complete(req).await,
            Backend::Replay(b) => {
                let _ = on_token;
                b.complete(req)
            }
            #[cfg(feature = "embedded")]
            Backend::Embedded(b) => b.complete(req, on_token.cloned()).await,
        }
    }

    /// Measures `req` against the context available with this backend (`cap` tokens at most);
    /// `None` for a replay, which sends nothing.
    pub fn budget(&self, req: &Request, cap: u32) -> Option<Budget> {
        let (prompt_tokens, context, exact) = match self {
            Backend::Replay(_) => return None,
            #[cfg(feature = "embedded")]
            Backend::Embedded(e) => {
                let (tokens, trained) = e.measure(&req.messages);
                (tokens, trained.min(cap), true)
            }
            Backend::Ollama(_) | Backend::OpenAi(_) => (estimate_tokens(&req.messages), cap, false),
        };
        Some(Budget { prompt_tokens, answer_tokens: req.max_tokens, context, exact })
    }

    /// Whether the backend counts prompt and answer tokens itself (the embedded model), so that
    /// progress can show them as they come.
    fn counts_tokens(&self) -> bool {
        match self {
            #[cfg(feature = "embedded")]
            Backend::Embedded(_) => true,
            _ => false,
        }
    }

    /// Models the backend offers.
    pub async fn list_models(&self) -> Result<Vec<String>, LlmError> {
        match self {
            Backend::Ollama(b) => b.list_models().await,
            Backend::OpenAi(b) => b.list_models().await,
            Backend::Replay(b) => Ok(b.models()),
            #[cfg(feature = "embedded")]
            Backend::Embedded(b) => Ok(vec![b.name().to_string()]),
        }
    }
}

/// A prompt measured against the context it must fit.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Budget {
    /// Prompt tokens (chat template included where the backend renders one).
    pub prompt_tokens: u32,
    /// The answer's token budget.
    pub answer_tokens: u32,
    /// Tokens of context available to the request.
    pub context: u32,
    /// Whether `prompt_tokens` comes from the model's own tokenizer (else an estimate that
    /// errs on the long side).
    pub exact: bool,
}

impl Budget {
    /// Whether prompt and answer fit.
    pub fn fits(&self) -> bool {
        self.prompt_tokens.saturating_add(self.answer_tokens) <= self.context
    }
}

/// A conservative token count for text sent to a server whose tokenizer we do not have:
/// one token per 3 bytes (tokenizers of the paper's models average 3.5–4.5 bytes per token on
/// English and code) plus 8 per message for the chat template.
pub fn estimate_tokens(messages: &[Message]) -> u32 {
    messages.iter().map(|m| (m.content.len() as u32).div_ceil(3) + 8).sum::<u32>() + 8
}

/// Default context (prompt + answer tokens) of a request: SmolLM2's trained context, and a
/// size the paper's 8k–128k-context models all have.
pub const DEFAULT_CONTEXT_TOKENS: u32 = 8192;

/// Retry settings.
#[derive(Debug, Clone, Copy)]
pub struct RetryPolicy {
    /// Attempts in all (1 = no retry).
    pub attempts: u32,
    /// Delay before the first retry; doubled each time.
    pub backoff: Duration,
}

impl Default for RetryPolicy {
    fn default() -> Self {
        RetryPolicy { attempts: 3, backoff: Duration::from_millis(500) }
    }
}

/// A backend with bounded concurrency, retries and a transcript.
#[derive(Debug, Clone)]
pub struct Client {
    backend: Arc<Backend>,
    permits: Arc<Semaphore>,
    retry: RetryPolicy,
    transcript: Option<Arc<Transcript>>,
    unreachable: Arc<std::sync::Mutex<Option<LlmError>>>,
    recorded: Option<Arc<std::sync::Mutex<Vec<transcript::Entry>>>>,
    context_tokens: u32,
    progress: Option<Arc<progress::Progress>>,
}

impl Client {
    /// A client allowing `max_in_flight` concurrent requests.
    pub fn new(
        backend: Backend,
        max_in_flight: usize,
        retry: RetryPolicy,
        transcript: Option<Arc<Transcript>>,
    ) -> Self {
        Client {
            backend: Arc::new(backend),
            permits: Arc::new(Semaphore::new(max_in_flight.max(1))),
            retry,
            transcript,
            unreachable: Arc::default(),
            recorded: None,
            context_tokens: DEFAULT_CONTEXT_TOKENS,
            progress: None,
        }
    }

    /// Shows each call's progress on `p` (see [`progress`]).
    pub fn with_progress(mut self, p: Arc<progress::Progress>) -> Self {
        self.progress = Some(p);
        self
    }

    /// The progress display calls report to, if any.
    pub fn progress(&self) -> Option<&Arc<progress::Progress>> {
        self.progress.as_ref()
    }

    /// Allows requests `tokens` of context (prompt + answer) at most (default
    /// [`DEFAULT_CONTEXT_TOKENS`]); the embedded model's own trained context caps it further.
    pub fn with_context_tokens(mut self, tokens: u32) -> Self {
        self.context_tokens = tokens.max(1);
        self
    }

    /// How `req` measures against the context it would get; `None` for a replay.
    pub fn budget(&self, req: &Request) -> Option<Budget> {
        self.backend.budget(req, self.context_tokens)
    }

    fn too_long(&self, req: &Request, b: Budget) -> LlmError {
        let budget_key = match req.role {
            Role::Stage(Stage::Repair) => "search.code_tokens".to_string(),
            r => format!("search.{}_tokens", r.as_str()),
        };
        let hint = match self.backend.as_ref() {
            #[cfg(feature = "embedded")]
            Backend::Embedded(e) if b.context < e.trained_context() => format!(
                "raise llm.context_tokens (now {}; the model was trained for {}), lower the answer budget ({budget_key}) or shorten the template in prompts/",
                self.context_tokens,
                e.trained_context()
            ),
            #[cfg(feature = "embedded")]
            Backend::Embedded(_) => format!("lower the answer budget ({budget_key}), shorten the template in prompts/, or use a model with a longer context"),
            _ => format!(
                "raise llm.context_tokens (now {}) if the model's context is longer, lower the answer budget ({budget_key}) or shorten the template in prompts/",
                self.context_tokens
            ),
        };
        LlmError::PromptTooLong {
            backend: self.backend.name(),
            model: req.model.clone(),
            stage: req.role.as_str().to_string(),
            prompt_tokens: b.prompt_tokens,
            answer_tokens: b.answer_tokens,
            context: b.context,
            counted: if b.exact { "counted by the model's tokenizer" } else { "estimated at 3 bytes per token" },
            hint,
        }
    }

    /// Answers identical requests from these recorded calls (a resumed run's transcript)
    /// instead of asking the backend again: a request matching a successful entry in role,
    /// stage, iteration, candidate, model, sampling and every message gets that entry's
    /// answer, each entry once, and nothing new is appended to the transcript.
    pub fn reuse_answers(mut self, entries: Vec<transcript::Entry>) -> Self {
        let ok: Vec<transcript::Entry> = entries.into_iter().filter(|e| e.response.is_some()).collect();
        self.recorded = Some(Arc::new(std::sync::Mutex::new(ok)));
        self
    }

    fn recorded_answer(&self, req: &Request) -> Option<Response> {
        let mut entries = self.recorded.as_ref()?.lock().unwrap_or_else(|p| p.into_inner());
        let i = entries.iter().position(|e| {
            e.role == req.role
                && e.tag == req.tag
                && e.model == req.model
                && e.seed == req.seed
                && e.temperature.to_bits() == req.temperature.to_bits()
                && e.messages == req.messages
        })?;
        let e = entries.remove(i);
        Some(Response {
            text: e.response.unwrap_or_default(),
            prompt_tokens: e.prompt_tokens,
            completion_tokens: e.completion_tokens,
            latency_ms: 0.0,
            backend: e.backend,
            model: e.model,
        })
    }

    /// The first failure that means the backend cannot answer at all, if any: a server that
    /// cannot be reached after all retries, or a replay whose transcript has no answer left. A
    /// run should stop (resumably) instead of recording every candidate as failed.
    pub fn unreachable(&self) -> Option<LlmError> {
        self.unreachable.lock().unwrap_or_else(|p| p.into_inner()).clone()
    }

    /// The backend.
    pub fn backend(&self) -> &Backend {
        &self.backend
    }

    /// Completes `req`: waits for a permit, retries what may succeed on another attempt,
    /// checks the output, and records the call (success or failure) in the transcript.
    ///
    /// Every prompt is measured first (see [`Client::budget`]): one that does not fit with its
    /// answer budget is an [`LlmError::PromptTooLong`] and is not sent, never truncated; Ollama
    /// is asked for a context (`num_ctx`) sized to the prompt and answer.
    pub async fn complete(&self, req: &Request) -> Result<Response, LlmError> {
        if let Some(r) = self.recorded_answer(req) {
            return Ok(r);
        }
        let mut sized;
        let mut req = req;
        if let Some(b) = self.budget(req) {
            if !b.fits() {
                let e = self.too_long(req, b);
                if let Some(t) = &self.transcript {
                    t.record(req, self.backend.name(), &Err(e.clone()), Duration::ZERO);
                }
                return Err(e);
            }
            sized = req.clone();
            sized.num_ctx = Some((b.prompt_tokens + b.answer_tokens).div_ceil(256).saturating_mul(256).min(b.context));
            req = &sized;
        }
        let _permit = self.permits.acquire().await.map_err(|_| LlmError::Config { detail: "client closed".into() })?;
        let counts = self.backend.counts_tokens();
        let call = self.progress.as_ref().map(|p| p.start(req, counts));
        let observer = call.as_ref().map(progress::Call::observer);
        let started = Instant::now();
        let mut delay = self.retry.backoff;
        let mut attempt = 1;
        let result = loop {
            let r = self.backend.complete_once(req, observer.as_ref()).await.and_then(|resp| check_output(req, resp));
            match r {
                Err(e) if e.retryable() && attempt < self.retry.attempts => {
                    tokio::time::sleep(delay).await;
                    delay *= 2;
                    attempt += 1;
                }
                other => break other,
            }
        };
        if let Some(c) = call {
            c.finish(result.as_ref());
        }
        if let Some(t) = &self.transcript {
            t.record(req, self.backend.name(), &result, started.elapsed());
        }
        if let Err(e @ (LlmError::Connect { .. } | LlmError::Replay { .. })) = &result {
            self.unreachable.lock().unwrap_or_else(|p| p.into_inner()).get_or_insert_with(|| e.clone());
        }
        result
    }
}

/// Refuses empty answers, and answers that are not JSON when JSON was asked for.
fn check_output(req: &Request, resp: Response) -> Result<Response, LlmError> {
    let bad = |detail: String| LlmError::BadOutput { backend: resp.backend.clone(), model: resp.model.clone(), detail };
    if resp.text.trim().is_empty() {
        return Err(bad("empty output".into()));
    }
    if req.json_schema.is_some() {
        if let Err(e) = serde_json::from_str::<serde_json::Value>(&resp.text) {
            return Err(bad(format!("asked for JSON, got text that does not parse ({e})")));
        }
    }
    Ok(resp)
}

/// Maps a reqwest failure to a typed error.
pub(crate) fn transport_error(
    backend: &str,
    url: &str,
    model: &str,
    timeout: Duration,
    e: reqwest::Error,
    hint: &str,
) -> LlmError {
    if e.is_timeout() {
        LlmError::Timeout {
            backend: backend.into(),
            model: model.into(),
            url: url.into(),
            seconds: timeout.as_secs_f64(),
        }
    } else if e.is_connect() {
        LlmError::Connect { backend: backend.into(), url: url.into(), detail: root_cause(&e), hint: hint.into() }
    } else if e.is_decode() || e.is_body() {
        LlmError::BadOutput {
            backend: backend.into(),
            model: model.into(),
            detail: format!("could not read the response body: {}", root_cause(&e)),
        }
    } else {
        LlmError::Connect { backend: backend.into(), url: url.into(), detail: root_cause(&e), hint: hint.into() }
    }
}

fn root_cause(e: &(dyn std::error::Error + 'static)) -> String {
    let mut cur = e;
    while let Some(next) = cur.source() {
        cur = next;
    }
    cur.to_string()
}
