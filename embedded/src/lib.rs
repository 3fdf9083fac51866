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
        let jobs = [Job { prompt, sampling: s }];
        let mut observe = |_: usize, n: u32| on_token(n);
        self.generate_batch(&jobs, s.threads, &mut observe).pop().expect("one result per job")
    }

    /// Generates a continuation of every job's prompt at once, as parallel sequences of one
    /// context: each decode step computes one token of every unfinished sequence, so the
    /// weights are read once for all of them. Each sequence has its own KV cache and its own
    /// sampler; jobs with the same prompt decode it once and copy the cache. A job's output
    /// depends only on its own prompt and sampling, not on which jobs it was batched with
    /// (`tests/embedded.rs` checks this).
    /// `on_token(job, n)` hears each job's token count as it grows.
    pub fn generate_batch(
        &self,
        jobs: &[Job<'_>],
        threads: i32,
        on_token: &mut dyn FnMut(usize, u32),
    ) -> Vec<Result<Generation, EmbeddedError>> {
        match self.run_batch(jobs, threads, on_token) {
            Ok(r) => r,
            Err(e) => jobs.iter().map(|_| Err(e.clone())).collect(),
        }
    }

    fn run_batch(
        &self,
        jobs: &[Job<'_>],
        threads: i32,
        on_token: &mut dyn FnMut(usize, u32),
    ) -> Result<Vec<Result<Generation, EmbeddedError>>, EmbeddedError> {
        let backend = backend()?;
        let threads = threads.max(1);
        let vocab = self.model.vocab();
        let gen_err = |e: &dyn std::fmt::Display| EmbeddedError::Generate(e.to_string());
        // Each job: its tokens, or why it cannot run (and it is left out).
        let mut out: Vec<Option<Result<Generation, EmbeddedError>>> = (0..jobs.len()).map(|_| None).collect();
        let mut seqs: Vec<Seq> = Vec::new();
        for (i, job) in jobs.iter().enumerate() {
            let tokens = vocab.tokenize(job.prompt.as_bytes(), true, true);
            let limit = job.sampling.n_ctx.max(64);
            if tokens.is_empty() || tokens.len() + 1 >= limit as usize {
                out[i] = Some(Err(EmbeddedError::PromptTooLong { tokens: tokens.len(), ctx: limit }));
                continue;
            }
            let needed = ((tokens.len() as u32 + job.sampling.max_tokens + 1).div_ceil(256) * 256).min(limit);
            match samplers_for(&self.model, job.sampling) {
                Ok((grammar, pick)) => seqs.push(Seq::new(i, tokens, needed, grammar, pick)),
                Err(e) => out[i] = Some(Err(e)),
            }
        }
        if seqs.is_empty() {
            return Ok(out.into_iter().map(|o| o.expect("every job answered")).collect());
        }
        // One KV stream per sequence, each the size the longest job needs.
        let per_seq = seqs.iter().map(|q| q.ctx).max().expect("some");
        let n_seq = seqs.len() as u32;
        let longest_prompt = seqs.iter().map(|q| q.prompt.len()).max().expect("some") as u32;
        let params = LlamaContextParams::default()
            .with_n_ctx(NonZeroU32::new(per_seq * n_seq))
            .with_n_batch(longest_prompt.max(n_seq))
            .with_n_seq_max(n_seq)
            .with_kv_unified(false)
            .with_n_threads(threads)
            .with_n_threads_batch(threads);
        let mut ctx = {
            let _one_at_a_time = self.new_context.lock().unwrap_or_else(|p| p.into_inner());
            self.model.new_context(backend, params).map_err(|e| gen_err(&e))?
        };
        let t0 = Instant::now();
        // Prompts, one decode per distinct prompt (each fills its own stream). A sequence
        // whose prompt an earlier one already decoded takes a copy of that stream and samples
        // its first token from the same logits: the same numbers it would have computed
        // itself, once instead of once per sequence (a stage's K candidates share a prompt).
        let mut batch = LlamaBatch::new(longest_prompt.max(n_seq) as usize, n_seq as i32);
        for lead in 0..seqs.len() {
            if seqs[..lead].iter().any(|l| l.prompt == seqs[lead].prompt) {
                continue; // Decoded with its leader.
            }
            batch.clear();
            let last = seqs[lead].prompt.len() - 1;
            for (p, t) in seqs[lead].prompt.iter().enumerate() {
                batch.add(*t, p as i32, &[lead as i32], p == last).map_err(|e| gen_err(&e))?;
            }
            ctx.decode(&mut batch).map_err(|e| gen_err(&e))?;
            // The next prompt's logits overwrite these: every sequence of this prompt samples
            // its first token now.
            for sid in lead..seqs.len() {
                if seqs[sid].prompt != seqs[lead].prompt {
                    continue;
                }
                if sid != lead {
                    ctx.copy_kv_cache_seq(lead as i32, sid as i32, None, None).map_err(|e| gen_err(&e))?;
                }
                let q = &mut seqs[sid];
                q.logits_at = batch.n_tokens() - 1;
                q.prompt_seconds = t0.elapsed().as_secs_f64();
                q.step(&ctx, &vocab, jobs[q.job].sampling);
                on_token(q.job, q.generated);
            }
        }
        let t1 = Instant::now();
        // Generation: one token of every unfinished sequence per decode.
        loop {
            batch.clear();
            for (sid, q) in seqs.iter_mut().enumerate() {
                if let Some(token) = q.pending.take() {
                    q.logits_at = batch.n_tokens();
                    batch.add(token, q.pos, &[sid as i32], true).map_err(|e| gen_err(&e))?;
                    q.pos += 1;
                }
            }
            if batch.n_tokens() == 0 {
                break;
            }
            ctx.decode(&mut batch).map_err(|e| gen_err(&e))?;
            for q in seqs.iter_mut().filter(|q| !q.done) {
                q.step(&ctx, &vocab, jobs[q.job].sampling);
                on_token(q.job, q.generated);
            }
        }
        let generate_seconds = t1.elapsed().as_secs_f64();
        for q in seqs {
            out[q.job] = Some(Ok(Generation {
                text: String::from_utf8_lossy(&q.bytes).into_owned(),
                prompt_tokens: q.prompt.len() as u32,
                completion_tokens: q.generated,
                prompt_seconds: q.prompt_seconds,
                generate_seconds,
                truncated: q.truncated,
            }));
        }
        Ok(out.into_iter().map(|o| o.expect("every job answered")).collect())
    }
}

/// One generation of a batch: a rendered prompt and how to sample its answer.
#[derive(Debug, Clone, Copy)]
pub struct Job<'a> {
    /// The rendered prompt.
    pub prompt: &'a str,
    /// Temperature, seed, budget, stops, grammar (`threads` is the batch's, not the job's).
    pub sampling: &'a Sampling,
}

/// The samplers of one job: the grammar (when its output is constrained) apart from the chain
/// that picks a token, so that the grammar, the costly part, is applied to the whole
/// vocabulary only when the chain's pick breaks it (see [`Seq::step`]).
fn samplers_for(model: &LlamaModel, s: &Sampling) -> Result<(Option<LlamaSampler>, LlamaSampler), EmbeddedError> {
    let grammar = match (&s.grammar, &s.json_schema) {
        (Some(g), _) => Some(g.clone()),
        (None, Some(schema)) => {
            Some(llama_cpp_2::json_schema_to_grammar(schema).map_err(|e| EmbeddedError::Grammar(e.to_string()))?)
        }
        (None, None) => None,
    };
    let grammar = grammar
        .map(|g| LlamaSampler::grammar(model, &g, "root").map_err(|e| EmbeddedError::Grammar(e.to_string())))
        .transpose()?;
    let pick = if s.temperature > 0.0 {
        LlamaSampler::chain_simple([LlamaSampler::temp(s.temperature), LlamaSampler::dist(s.seed)])
    } else {
        LlamaSampler::greedy()
    };
    Ok((grammar, pick))
}

/// One sequence of a batch while it generates.
struct Seq {
    job: usize,
    prompt: Vec<llama_cpp_2::token::LlamaToken>,
    ctx: u32,
    /// The output constraint, if any.
    grammar: Option<LlamaSampler>,
    /// Temperature and the seeded draw (or greedy).
    pick: LlamaSampler,
    /// Where this sequence's logits are in the last decoded batch.
    logits_at: i32,
    /// The token sampled but not yet decoded.
    pending: Option<llama_cpp_2::token::LlamaToken>,
    pos: i32,
    bytes: Vec<u8>,
    generated: u32,
    done: bool,
    truncated: bool,
    prompt_seconds: f64,
}

impl Seq {
    fn new(
        job: usize,
        prompt: Vec<llama_cpp_2::token::LlamaToken>,
        ctx: u32,
        grammar: Option<LlamaSampler>,
        pick: LlamaSampler,
    ) -> Self {
        let pos = prompt.len() as i32;
        Seq {
            job,
            prompt,
            ctx,
            grammar,
            pick,
            logits_at: 0,
            pending: None,
            pos,
            bytes: Vec::new(),
            generated: 0,
            done: false,
            truncated: true,
            prompt_seconds: 0.0,
        }
    }

    /// Samples the next token from this sequence's logits, or ends the sequence (end of
    /// generation, a stop sequence, its token budget or its context).
    fn step(
        &mut self,
        ctx: &llama_cpp_2::context::LlamaContext<'_>,
        vocab: &llama_cpp_2::vocab::LlamaVocab<'_>,
        s: &Sampling,
    ) {
        if self.done {
            return;
        }
        if self.generated >= s.max_tokens || (self.pos as u32) >= self.ctx {
            self.done = true;
            return;
        }
        let token = self.sample(ctx, vocab);
        if vocab.is_eog(token) {
            self.truncated = false;
            self.done = true;
            return;
        }
        self.bytes.extend(vocab.token_to_piece(token, false, None));
        self.generated += 1;
        if let Some(cut) = first_stop(&self.bytes, &s.stop) {
            self.bytes.truncate(cut);
            self.truncated = false;
            self.done = true;
            return;
        }
        if self.generated >= s.max_tokens || (self.pos as u32 + 1) >= self.ctx {
            self.done = true;
            return;
        }
        self.pending = Some(token);
    }
}

impl Seq {
    /// Draws the next token. Under a grammar, the chain draws from the whole distribution
    /// first and only that one token is checked against the grammar; when the grammar
    /// refuses it, the grammar masks the whole vocabulary and the chain draws again. This is
    /// rejection sampling: a token comes out with the probability the constrained
    /// distribution gives it, at the cost of one grammar check per token instead of one per
    /// vocabulary entry (49,152 for SmolLM2) on most steps.
    fn sample(
        &mut self,
        ctx: &llama_cpp_2::context::LlamaContext<'_>,
        vocab: &llama_cpp_2::vocab::LlamaVocab<'_>,
    ) -> llama_cpp_2::token::LlamaToken {
        use llama_cpp_2::token::data::LlamaTokenData;
        use llama_cpp_2::token::data_array::LlamaTokenDataArray;
        let Some(grammar) = self.grammar.as_mut() else { return self.pick.sample(ctx, self.logits_at) };
        let mut all = ctx.token_data_array_ith(self.logits_at);
        self.pick.apply(&mut all);
        let first = all.selected_token();
        let allowed = first.is_some_and(|t| {
            let logit = ctx.get_logits_ith(self.logits_at)[t.0 as usize];
            let mut one = LlamaTokenDataArray::from_iter([LlamaTokenData::new(t, logit, 0.0)], false);
            grammar.apply(&mut one);
            one.data[0].logit().is_finite()
        });
        let token = match first {
            Some(t) if allowed => t,
            _ => {
                let mut all = ctx.token_data_array_ith(self.logits_at);
                grammar.apply(&mut all);
                self.pick.apply(&mut all);
                let drawn = all.selected.and_then(|i| all.data.get(i)).filter(|d| d.logit().is_finite());
                match drawn {
                    Some(d) => d.id(),
                    // A grammar that allows no token here: the answer ends (nothing accepted).
                    None => return vocab.eos(),
                }
            }
        };
        grammar.accept(token);
        self.pick.accept(token);
        token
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
