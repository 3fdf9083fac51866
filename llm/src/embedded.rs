//! The embedded backend: a GGUF model run in-process by llama.cpp (`dycot-embedded`), the
//! default when no server is configured. Requests that arrive together (a stage's K candidates)
//! are generated together, as parallel sequences of one batch on one generation thread
//! (`EmbeddedModel::generate_batch`); a request's answer depends only on its own prompt and
//! sampling, so batching changes speed, not results.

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
    queue: Arc<std::sync::Mutex<Queue>>,
}

/// Requests waiting for the generation thread, and whether one runs.
#[derive(Debug, Default)]
struct Queue {
    waiting: Vec<Waiting>,
    running: bool,
}

struct Waiting {
    prompt: String,
    sampling: Sampling,
    on_token: Option<super::progress::TokenObserver>,
    reply: tokio::sync::oneshot::Sender<Result<dycot_embedded::Generation, EmbeddedError>>,
}

impl std::fmt::Debug for Waiting {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Waiting").field("max_tokens", &self.sampling.max_tokens).finish()
    }
}

/// Most sequences generated in one batch.
const MAX_BATCH: usize = 16;

/// How long the generation thread waits for the rest of a stage's requests before it starts.
const GATHER: std::time::Duration = std::time::Duration::from_millis(30);

/// The CPU threads a generation uses when the config leaves it to the machine (`threads = 0`):
/// half the cores, at least 1 and at most 4 (a 135M-parameter model gains little beyond).
/// The search compiles, fuzzes and trains beside generation, and ggml's threads wait for each
/// other at every layer by spinning, so a thread that loses its core to that work stalls the
/// rest: on a 2-core VM one thread ran the default search 2.7x faster than two. The thread
/// count changes ggml's summation order, so answers sampled with different counts differ (set
/// `llm.threads` to reproduce a run on another machine).
pub fn auto_threads() -> i32 {
    (std::thread::available_parallelism().map_or(2, |n| n.get()) / 2).clamp(1, 4) as i32
}

fn err(model: &str, e: EmbeddedError) -> LlmError {
    match e {
        EmbeddedError::Missing(_) | EmbeddedError::Load { .. } => LlmError::Config { detail: e.to_string() },
        other => LlmError::BadOutput { backend: "embedded".into(), model: model.into(), detail: other.to_string() },
    }
}

impl Embedded {
    /// Loads the GGUF at `path`; `threads` CPU threads per generation batch (0: [`auto_threads`]).
    pub fn load(path: &Path, threads: i32) -> Result<Self, LlmError> {
        let name = path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_else(|| "model".into());
        let model = EmbeddedModel::load(path).map_err(|e| err(&name, e))?;
        let threads = if threads <= 0 { auto_threads() } else { threads };
        Ok(Embedded { model: Arc::new(model), name, threads, queue: Arc::default() })
    }

    /// Generates `prompt` in the next batch of the generation thread, starting the thread when
    /// none runs.
    async fn generate(
        &self,
        prompt: String,
        sampling: Sampling,
        on_token: Option<super::progress::TokenObserver>,
    ) -> Result<dycot_embedded::Generation, EmbeddedError> {
        let (reply, answer) = tokio::sync::oneshot::channel();
        let start = {
            let mut q = self.queue.lock().unwrap_or_else(|p| p.into_inner());
            q.waiting.push(Waiting { prompt, sampling, on_token, reply });
            !std::mem::replace(&mut q.running, true)
        };
        if start {
            let (model, queue, threads) = (self.model.clone(), self.queue.clone(), self.threads);
            tokio::task::spawn_blocking(move || generation_thread(&model, &queue, threads));
        }
        answer.await.map_err(|_| EmbeddedError::Generate("the generation thread ended without an answer".into()))?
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
        let t0 = std::time::Instant::now();
        let prompt = self.model.render(&messages).map_err(|e| err(&self.name, e))?;
        let generation = self.generate(prompt, sampling, on_token).await.map_err(|e| err(&self.name, e))?;
        let mut text = generation.text;
        if generation.truncated {
            // What the budget left whole is kept (an Analysis cut inside its reasoning still
            // holds its components).
            text = super::truncated::keep_whole(&text, req, "embedded", &self.name)?;
        }
        Ok(Response {
            text,
            prompt_tokens: generation.prompt_tokens,
            completion_tokens: generation.completion_tokens,
            latency_ms: t0.elapsed().as_secs_f64() * 1e3,
            backend: "embedded".into(),
            model: self.name.clone(),
        })
    }
}

/// Takes every waiting request (up to [`MAX_BATCH`]), generates them as one batch, answers
/// each, and goes on while requests wait; ends when none does.
fn generation_thread(model: &EmbeddedModel, queue: &std::sync::Mutex<Queue>, threads: i32) {
    /// A panic ends the thread: the queue learns that none runs, and requests still waiting
    /// get an error instead of waiting for ever.
    struct Ending<'a>(&'a std::sync::Mutex<Queue>);
    impl Drop for Ending<'_> {
        fn drop(&mut self) {
            if std::thread::panicking() {
                let mut q = self.0.lock().unwrap_or_else(|p| p.into_inner());
                q.running = false;
                q.waiting.clear();
            }
        }
    }
    let _ending = Ending(queue);
    std::thread::sleep(GATHER);
    loop {
        let batch: Vec<Waiting> = {
            let mut q = queue.lock().unwrap_or_else(|p| p.into_inner());
            if q.waiting.is_empty() {
                // Under the lock: a request pushed after this starts a new thread.
                q.running = false;
                return;
            }
            let n = q.waiting.len().min(MAX_BATCH);
            q.waiting.drain(..n).collect()
        };
        let jobs: Vec<dycot_embedded::Job<'_>> =
            batch.iter().map(|w| dycot_embedded::Job { prompt: &w.prompt, sampling: &w.sampling }).collect();
        let mut observe = |i: usize, n: u32| {
            if let Some(o) = &batch[i].on_token {
                o.tokens(n)
            }
        };
        let results = model.generate_batch(&jobs, threads, &mut observe);
        drop(jobs);
        for (w, r) in batch.into_iter().zip(results) {
            let _ = w.reply.send(r);
        }
    }
}
