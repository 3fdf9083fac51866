//! The DyCoT-RE search (paper section 3, appendix A and B) and its baselines.
//!
//! One iteration k, top to bottom in [`Search::iteration`]:
//! 1. the model selector picks each stage's model, the temperature controller gives `T_k`;
//! 2. Think decomposes the task into components (iteration 0; later iterations start from the
//!    previous Analysis);
//! 3. Code samples K candidates in parallel at `T_k`;
//! 4. each candidate is compiled and smoke-checked in the sandbox; failures go to Repair with
//!    the typed diagnostics, up to `repair_attempts` times;
//! 5. PPO trains on every usable candidate concurrently and measures the env's true fitness;
//! 6. Analysis reads the best candidate's metrics and returns an improved reward, which seeds
//!    the next iteration;
//! 7. the controllers update and the iteration is persisted ([`rundir`]).
//!
//! Methods: `dycot` (all of it), `eureka` (K samples at a fixed temperature from one model,
//! reward reflection, no Think, no controllers, no repair), `zero-shot` (one direct prompt, one
//! iteration, repair only) and `human` (the env's built-in reward). Each stage has a
//! structured mode ([`structured`]) for small models and the paper's free-form mode.

pub mod prompt;
pub mod rundir;
pub mod structured;

use crate::run::validate_candidates;
pub use crate::run::{
    AnalysisOut, Attempt, Author, Candidate, CodeCheckpoint, Iteration, Method, Mode, Origin, Stage, State, Status, TrainOutcome,
};

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use dycot_engine::{Compiler, Lang, RewardError, Sandbox, Snippet};
use dycot_envs::EnvDescriptor;
use serde::{Deserialize, Serialize};

use crate::check::{self, CheckOptions};
use crate::controllers::{
    kde_entropy, recorded_confidence, ModelSelector, SelectorConfig, Strategy, TemperatureConfig, TemperatureController,
};
use crate::llm::config::LlmConfig;
use crate::llm::{Backend, Client, Request, Role, Transcript};
use crate::ppo::{self, PpoConfig, RewardSource, TrainJob};
pub use prompt::CodeJob;
use prompt::{RepairInput, StagePrompts};
use rundir::{read_json, RunDir};
use structured::{Line, Plan};

/// The configured mode: `auto` is structured on the embedded backend, free-form elsewhere.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum ModeChoice {
    /// Structured for the embedded backend, free-form for servers.
    Auto,
    /// Always structured.
    Structured,
    /// Always free-form.
    #[value(alias = "free_form")]
    FreeForm,
}

/// Search settings (the `[search]` table of a run config).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SearchConfig {
    /// The method.
    pub method: Method,
    /// Iterations of the loop.
    pub iterations: u32,
    /// Candidates sampled per iteration (K).
    pub candidates: u32,
    /// PPO environment steps per candidate.
    pub train_steps: u64,
    /// Seed of sampling, selection and training.
    pub seed: u64,
    /// Repair attempts per failing candidate.
    pub repair_attempts: u32,
    /// Structured or free-form stages.
    pub mode: ModeChoice,
    /// A free-form candidate that still fails after its repairs is regenerated in structured mode.
    pub fallback_structured: bool,
    /// Switches the temperature controller off (ablation).
    pub fixed_temperature: Option<f64>,
    /// Switches model selection off: every stage uses this model (ablation).
    pub fixed_model: Option<String>,
    /// Eureka's sampling temperature.
    pub eureka_temperature: f64,
    /// Transitions of the random-policy smoke check.
    pub smoke_transitions: usize,
    /// Token budgets of the stages.
    pub think_tokens: u32,
    /// Token budget of one Code or Repair answer.
    pub code_tokens: u32,
    /// Token budget of an Analysis answer.
    pub analysis_tokens: u32,
    /// Concurrent trainings (default: the machine's parallelism).
    pub train_threads: Option<usize>,
    /// Model selection strategy.
    pub strategy: Strategy,
    /// Algorithm 2 settings.
    pub temperature: TemperatureConfig,
    /// Algorithm 1 settings.
    pub selector: SelectorConfig,
    /// Prompt template directory (default `prompts/`).
    pub prompts: Option<PathBuf>,
}

impl Default for SearchConfig {
    fn default() -> Self {
        SearchConfig {
            method: Method::Dycot,
            iterations: 3,
            candidates: 4,
            train_steps: 20_000,
            seed: 0,
            repair_attempts: 2,
            mode: ModeChoice::Auto,
            fallback_structured: true,
            fixed_temperature: None,
            fixed_model: None,
            eureka_temperature: 1.0,
            smoke_transitions: 512,
            think_tokens: 400,
            code_tokens: 256,
            analysis_tokens: 450,
            train_threads: None,
            strategy: Strategy::Performance,
            temperature: TemperatureConfig::default(),
            selector: SelectorConfig::default(),
            prompts: None,
        }
    }
}

/// A whole run's configuration, as written to `config.toml`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RunConfig {
    /// Env id.
    pub env: String,
    /// The search.
    pub search: SearchConfig,
    /// PPO settings of every candidate's training (`total_timesteps` comes from `search.train_steps`).
    pub ppo: PpoConfig,
    /// LLM backend and pools.
    pub llm: LlmConfig,
}

impl Default for RunConfig {
    fn default() -> Self {
        RunConfig {
            env: "cartpole".into(),
            search: SearchConfig::default(),
            ppo: PpoConfig { eval_freq: 5_000, ..PpoConfig::default() },
            llm: LlmConfig::default(),
        }
    }
}

impl RunConfig {
    /// Reads a config from TOML; unknown keys are errors naming the key.
    pub fn from_toml(text: &str) -> Result<Self> {
        let c: RunConfig = toml::from_str(text).context("run config")?;
        c.validate()?;
        Ok(c)
    }

    /// Checks the values make sense.
    pub fn validate(&self) -> Result<()> {
        dycot_envs::descriptor(&self.env)
            .with_context(|| format!("unknown env `{}` (known: {})", self.env, dycot_envs::ids().join(", ")))?;
        let s = &self.search;
        if s.iterations == 0 || s.candidates == 0 || s.train_steps == 0 {
            bail!("search.iterations, search.candidates and search.train_steps must be at least 1");
        }
        if let Some(t) = s.fixed_temperature {
            if !(t > 0.0 && t <= 2.0) {
                bail!("search.fixed_temperature must lie in (0, 2], got {t}");
            }
        }
        if !(s.eureka_temperature > 0.0 && s.eureka_temperature <= 2.0) {
            bail!("search.eureka_temperature must lie in (0, 2], got {}", s.eureka_temperature);
        }
        s.temperature.validate().map_err(|e| anyhow::anyhow!("[search.temperature]: {e}"))?;
        s.selector.validate().map_err(|e| anyhow::anyhow!("[search.selector]: {e}"))?;
        self.ppo.validate().map_err(|e| anyhow::anyhow!("ppo: {e}"))?;
        Ok(())
    }
}

/// Options of one `dycot run`.
#[derive(Debug, Clone)]
pub struct RunOptions {
    /// Run directory.
    pub dir: PathBuf,
    /// Continue the run in `dir` (its `config.toml` wins).
    pub resume: bool,
    /// Print progress to stderr.
    pub verbose: bool,
    /// With `resume`: the run's new number of iterations (at least those it has), which
    /// continues a finished run.
    pub iterations: Option<u32>,
}

/// Fitness normalised per env: (f − random) / (threshold − random), clamped to [0, 1].
pub fn normalise(d: &EnvDescriptor, random_fitness: f64, f: f64) -> f64 {
    let span = d.success.fitness_threshold - random_fitness;
    let span = if span.abs() < 1e-9 { d.success.fitness_threshold.abs().max(1.0) } else { span };
    ((f - random_fitness) / span).clamp(0.0, 1.0)
}

/// Runs (or resumes) a search; returns the final state.
pub async fn run(config: RunConfig, opts: RunOptions) -> Result<State> {
    let config = if opts.resume {
        if !opts.dir.join("events.jsonl").is_file() && !opts.dir.join("state.json").is_file() {
            bail!("{} is not a run directory (it has no events.jsonl or state.json); nothing to resume", opts.dir.display());
        }
        let text = std::fs::read_to_string(opts.dir.join("config.toml"))
            .with_context(|| format!("{} has no config.toml to resume from", opts.dir.display()))?;
        let mut config = RunConfig::from_toml(&text).with_context(|| format!("{}/config.toml is not a run config", opts.dir.display()))?;
        if let Some(n) = opts.iterations.filter(|n| *n != config.search.iterations) {
            config.search.iterations = n;
            config.validate()?;
        }
        config
    } else {
        config.validate()?;
        if opts.dir.join("state.json").exists() || opts.dir.join("events.jsonl").exists() {
            bail!("{} already holds a run; pass --resume to continue it or choose another --out", opts.dir.display());
        }
        config
    };
    let dir = RunDir::open(&opts.dir)?;
    if let Some(n) = opts.iterations.filter(|_| opts.resume) {
        let done = read_json::<State>(&dir.root().join("state.json"))?.map_or(0, |s| s.iterations.len());
        if (n as usize) < done {
            bail!("{} already has {done} finished iterations; --iterations {n} cannot undo them", opts.dir.display());
        }
    }
    if !opts.resume || opts.iterations.is_some() {
        dir.write_text(&dir.root().join("config.toml"), &toml::to_string(&config).context("serialising the config")?)?;
    }
    let env = dycot_envs::descriptor(&config.env).expect("validated");
    let client = if config.search.method == Method::Human {
        None
    } else {
        let path = dir.root().join("transcript.jsonl");
        let recorded = if opts.resume { Transcript::read_for_resume(&path).map_err(anyhow::Error::msg)? } else { Vec::new() };
        if opts.resume {
            Transcript::drop_unfinished_tail(&path).with_context(|| format!("repairing {}", path.display()))?;
        }
        let transcript = Arc::new(Transcript::open(&path).context("opening the transcript")?);
        // A resumed run asks nothing that reached the transcript: those answers are reused.
        Some(config.llm.client(Some(transcript))?.reuse_answers(recorded))
    };
    if let (Some(m), Some(c)) = (&config.search.fixed_model, &client) {
        offered(c.backend(), m).await?;
    }
    let mut search = Search::new(config, env, client, dir, opts.verbose)?;
    search.run().await?;
    Ok(search.state)
}

/// Refuses a `--fixed-model` the backend does not have, so that no answer is labelled with a
/// model that did not write it. A server that cannot be asked is not refused here: the run
/// stops at its first call instead, naming the server.
async fn offered(backend: &Backend, model: &str) -> Result<()> {
    let listed = match backend.list_models().await {
        Ok(l) => l,
        Err(_) if matches!(backend, Backend::Ollama(_) | Backend::OpenAi(_)) => return Ok(()),
        Err(e) => return Err(e.into()),
    };
    if listed.iter().any(|m| m == model || *m == format!("{model}:latest")) {
        return Ok(());
    }
    bail!(
        "--fixed-model `{model}`: the {} backend has no such model; it offers: {}",
        backend.name(),
        if listed.is_empty() { "none".to_string() } else { listed.join(", ") }
    )
}

/// The running search.
struct Search {
    cfg: RunConfig,
    env: &'static EnvDescriptor,
    ctx: Arc<Ctx>,
    state: State,
    dir: Arc<RunDir>,
}

/// What candidate tasks share.
struct Ctx {
    env: &'static EnvDescriptor,
    client: Option<Client>,
    compiler: Compiler,
    sandbox: Sandbox,
    prompts: PathBuf,
    search: SearchConfig,
    verbose: bool,
    dir: Arc<RunDir>,
    selector: Mutex<ModelSelector>,
    repair_model: Mutex<Option<String>>,
}

/// Which stage's model goes in which pool.
const STAGES: [(Stage, Role); 4] =
    [(Stage::Think, Role::Think), (Stage::Code, Role::Code), (Stage::Repair, Role::Repair), (Stage::Analysis, Role::Analysis)];

impl Search {
    fn new(cfg: RunConfig, env: &'static EnvDescriptor, client: Option<Client>, dir: RunDir, verbose: bool) -> Result<Self> {
        let dir = Arc::new(dir);
        let pools = match &client {
            Some(c) => cfg.llm.pools_for(c.backend()),
            None => crate::llm::config::Pools::single("builtin"),
        };
        let pools: std::collections::HashMap<String, Vec<String>> = STAGES
            .iter()
            .map(|(stage, role)| {
                let pool = match &cfg.search.fixed_model {
                    Some(m) => vec![m.clone()],
                    None if cfg.search.method == Method::Eureka => pools.of(Role::Code).iter().take(1).cloned().collect(),
                    None => pools.of(*role).to_vec(),
                };
                (stage.as_str().to_string(), pool)
            })
            .collect();
        let state_path = dir.root().join("state.json");
        let state = match read_json::<State>(&state_path)? {
            Some(s) => {
                s.validate(&state_path)?;
                s
            }
            None => {
                let random = ppo::evaluate_random(env, cfg.ppo.eval_episodes, cfg.ppo.eval_seed);
                State {
                    env: env.id.clone(),
                    method: cfg.search.method,
                    backend: client.as_ref().map_or("none", |c| c.backend().name()).into(),
                    random_fitness: random.iter().sum::<f64>() / random.len().max(1) as f64,
                    iterations: Vec::new(),
                    temperature: TemperatureController::new(cfg.search.temperature.clone()),
                    selector: ModelSelector::new(pools, cfg.search.strategy.clone(), cfg.search.selector.clone(), cfg.search.seed),
                    finished: false,
                }
            }
        };
        let prompts = cfg.search.prompts.clone().unwrap_or_else(crate::prompts::default_dir);
        let sandbox = check::default_sandbox().map_err(|e| anyhow::anyhow!("sandbox: {e}"))?;
        let ctx = Arc::new(Ctx {
            env,
            client,
            compiler: Compiler::default(),
            sandbox,
            prompts,
            search: cfg.search.clone(),
            verbose,
            dir: dir.clone(),
            selector: Mutex::new(state.selector.clone()),
            repair_model: Mutex::new(None),
        });
        Ok(Search { cfg, env, ctx, state, dir })
    }

    fn say(&self, msg: impl AsRef<str>) {
        self.ctx.say(msg);
    }

    fn mode(&self) -> Mode {
        match self.cfg.search.mode {
            ModeChoice::Structured => Mode::Structured,
            ModeChoice::FreeForm => Mode::FreeForm,
            ModeChoice::Auto => match self.ctx.client.as_ref().map(|c| c.backend()) {
                Some(Backend::Embedded(_)) => Mode::Structured,
                Some(Backend::Replay(r)) if r.structured() == Some(true) => Mode::Structured,
                _ => Mode::FreeForm,
            },
        }
    }

    fn iterations(&self) -> u32 {
        match self.cfg.search.method {
            Method::ZeroShot | Method::Human => 1,
            _ => self.cfg.search.iterations,
        }
    }

    async fn run(&mut self) -> Result<()> {
        let done = self.state.iterations.len() as u32;
        if self.state.finished && self.iterations() > done {
            self.say(format!("extending the finished run from {done} to {} iterations", self.iterations()));
            self.state.finished = false;
            self.analyse_last().await?;
        }
        if self.state.finished {
            self.say(format!("run in {} is already finished ({done} iterations)", self.dir.root().display()));
            return Ok(());
        }
        let start_k = done;
        self.dir.event("run_start", serde_json::json!({"env": self.env.id, "method": self.cfg.search.method, "resume_from": start_k, "random_fitness": self.state.random_fitness}));
        self.say(format!(
            "dycot run: env {}, method {}, {} iterations x {} candidates, {} PPO steps each; random-policy fitness {:.1}",
            self.env.id,
            self.cfg.search.method.as_str(),
            self.iterations(),
            self.cfg.search.candidates,
            self.cfg.search.train_steps,
            self.state.random_fitness
        ));
        for k in start_k..self.iterations() {
            let started = Instant::now();
            let mut it = self.iteration(k).await?;
            it.seconds = started.elapsed().as_secs_f64();
            self.finish_iteration(it)?;
        }
        self.state.finished = true;
        self.persist()?;
        self.dir.event("run_end", serde_json::json!({"best_fitness": self.state.best().and_then(|c| c.fitness())}));
        let html = crate::report::html(&self.state, &self.cfg);
        self.dir.write_text(&self.dir.root().join("report.html"), &html)?;
        self.say(format!("report: {}", self.dir.root().join("report.html").display()));
        Ok(())
    }

    fn persist(&mut self) -> Result<()> {
        self.state.selector = self.ctx.selector.lock().unwrap_or_else(|p| p.into_inner()).clone();
        self.dir.write_json(&self.dir.root().join("state.json"), &self.state)
    }

    fn select(&self, stage: Stage, k: u32) -> Result<String> {
        self.ctx.selector.lock().unwrap_or_else(|p| p.into_inner()).select(stage.as_str(), k).map_err(|e| anyhow::anyhow!(e))
    }

    /// Steps 1–6 of iteration k.
    async fn iteration(&mut self, k: u32) -> Result<Iteration> {
        let n = self.iterations();
        let idir = self.dir.iter_dir(k)?;
        let method = self.cfg.search.method;
        let temperature = match method {
            Method::Eureka => self.cfg.search.eureka_temperature,
            Method::ZeroShot => self.cfg.search.fixed_temperature.unwrap_or(self.cfg.search.temperature.initial),
            _ => self.cfg.search.fixed_temperature.unwrap_or_else(|| self.state.temperature.temperature()),
        };
        *self.ctx.repair_model.lock().unwrap_or_else(|p| p.into_inner()) = None;
        let mode = self.mode();
        let mut models = BTreeMap::new();
        let mut it = Iteration {
            k,
            mode,
            temperature,
            models: BTreeMap::new(),
            plan: None,
            analysis_content: None,
            candidates: Vec::new(),
            entropy: 0.0,
            confidence: 0.0,
            best_score: None,
            best: None,
            analysis: None,
            seconds: 0.0,
        };
        let numbered = format!("[iteration {k}] ({} of {n})", k + 1);
        if method == Method::Human {
            self.say(format!("{numbered} the env's built-in reward, {} PPO trainings", self.cfg.search.candidates));
        } else {
            self.say(format!("{numbered} T_k = {temperature:.3}, mode {mode:?}"));
        }
        self.dir.event("iteration_start", serde_json::json!({"k": k, "temperature": temperature, "mode": mode}));

        // Candidates: from the stage checkpoint if this iteration was interrupted after Code.
        let cand_path = idir.join("candidates.json");
        let mut candidates: Vec<Candidate> = if let Some(c) = read_json(&cand_path)? {
            self.say("  candidates: reusing the checkpoint of the interrupted run");
            let saved: CodeCheckpoint = c;
            validate_candidates(&saved.candidates, k).with_context(|| format!("{} (delete it to redo that stage)", cand_path.display()))?;
            models = saved.models;
            it.plan = saved.plan;
            it.analysis_content = saved.analysis_content;
            saved.candidates
        } else {
            let cands = match method {
                Method::Human => {
                    (0..self.cfg.search.candidates).map(|j| Candidate::new(k, j, Origin::Builtin, mode, "builtin", 0.0)).collect()
                }
                _ => self.generate(k, temperature, mode, &mut models, &mut it).await?,
            };
            self.stop_if_unreachable("Code")?;
            let checkpoint = CodeCheckpoint {
                models: models.clone(),
                plan: it.plan.clone(),
                analysis_content: it.analysis_content.clone(),
                candidates: cands,
            };
            self.dir.write_json(&cand_path, &checkpoint)?;
            checkpoint.candidates
        };

        // Step 5: train every usable candidate (trainings already on disk are reused).
        self.train(k, &idir, &mut candidates).await?;
        let scores: Vec<f64> = candidates.iter().filter_map(|c| c.train.as_ref().filter(|t| t.error.is_none()).map(|t| t.score)).collect();
        it.entropy = kde_entropy(&scores);
        it.confidence = recorded_confidence(&scores);
        it.best = candidates
            .iter()
            .filter(|c| c.train.as_ref().is_some_and(|t| t.error.is_none()))
            .max_by(|a, b| a.fitness().partial_cmp(&b.fitness()).unwrap_or(std::cmp::Ordering::Equal))
            .map(|c| c.index);
        it.best_score = it.best.and_then(|b| candidates.get(b as usize)).and_then(|c| c.train.as_ref()).map(|t| t.score);
        it.candidates = candidates;
        it.models = models;

        // Step 6: analysis of the best candidate seeds the next iteration.
        if method == Method::Dycot && k + 1 < n {
            if let Some(best) = it.best_candidate().cloned() {
                let model = self.select(Stage::Analysis, k)?;
                it.models.insert(Stage::Analysis, model.clone());
                it.analysis = Some(self.analyse(k, &best, &it, model, mode).await);
                self.stop_if_unreachable("Analysis")?;
            }
        }
        Ok(it)
    }

    /// A finished DyCoT run has no Analysis of its last iteration; one that is extended needs
    /// it to seed the next iteration.
    async fn analyse_last(&mut self) -> Result<()> {
        let Some(last) = self.state.iterations.last().cloned() else { return Ok(()) };
        if self.cfg.search.method != Method::Dycot || last.analysis.is_some() {
            return Ok(());
        }
        let Some(best) = last.best_candidate().cloned() else { return Ok(()) };
        let model = self.select(Stage::Analysis, last.k)?;
        let analysis = self.analyse(last.k, &best, &last, model.clone(), last.mode).await;
        self.stop_if_unreachable("Analysis")?;
        let it = self.state.iterations.last_mut().expect("checked");
        it.models.insert(Stage::Analysis, model);
        it.analysis = Some(analysis);
        self.persist()
    }

    /// Stops the run, resumably, when the LLM backend could not be reached after its retries:
    /// nothing of this iteration is saved as finished, so `--resume` redoes it.
    fn stop_if_unreachable(&self, stage: &str) -> Result<()> {
        if let Some(e) = self.ctx.client.as_ref().and_then(Client::unreachable) {
            let dir = self.dir.root().display();
            let next = match e {
                crate::llm::LlmError::Replay { .. } => {
                    "a replay can only answer what its transcript recorded: replay a transcript of a run with the same settings".to_string()
                }
                _ => format!("once the server answers, continue with `dycot run --resume {dir}`"),
            };
            bail!(
                "{e}\nthe run in {dir} stopped at the {stage} stage of iteration {}, before saving it; {next}",
                self.state.iterations.len()
            );
        }
        Ok(())
    }

    /// Step 7: controllers and persistence.
    fn finish_iteration(&mut self, it: Iteration) -> Result<()> {
        let scores: Vec<f64> =
            it.candidates.iter().filter_map(|c| c.train.as_ref().filter(|t| t.error.is_none()).map(|t| t.score)).collect();
        // Models that produced broken code score 0 for those candidates.
        let with_failures: Vec<f64> =
            it.candidates.iter().map(|c| c.train.as_ref().filter(|t| t.error.is_none()).map_or(0.0, |t| t.score)).collect();
        if self.cfg.search.method == Method::Dycot {
            if self.cfg.search.fixed_temperature.is_none() {
                if let Some(step) = self.state.temperature.update(&scores) {
                    self.dir.event("temperature", serde_json::to_value(step)?);
                }
            }
            let mut sel = self.ctx.selector.lock().unwrap_or_else(|p| p.into_inner());
            for (&stage, model) in &it.models {
                if stage == Stage::Analysis {
                    continue; // scored by the next iteration's candidates
                }
                let repaired: Vec<f64> = it
                    .candidates
                    .iter()
                    .filter(|c| c.repaired())
                    .map(|c| c.train.as_ref().filter(|t| t.error.is_none()).map_or(0.0, |t| t.score))
                    .collect();
                match stage {
                    Stage::Repair if !repaired.is_empty() => sel.report(stage.as_str(), model, &repaired),
                    Stage::Repair => {}
                    _ => sel.report(stage.as_str(), model, &with_failures),
                }
            }
            if let Some(prev) = self.state.iterations.last() {
                if let Some(a) = &prev.analysis {
                    sel.report(Stage::Analysis.as_str(), &a.model, &with_failures);
                }
            }
        }
        let best = it.best_candidate().map(|c| (c.index, c.fitness()));
        self.say(format!(
            "  iteration {} done in {:.0} s: best fitness {}, H_k {:.3}, C_k {}",
            it.k,
            it.seconds,
            best.and_then(|b| b.1).map_or("-".into(), |f| format!("{f:.1}")),
            it.entropy,
            crate::controllers::show_confidence(it.confidence)
        ));
        self.dir.event(
            "iteration_end",
            serde_json::json!({"k": it.k, "best": best.map(|b| b.0), "best_fitness": best.and_then(|b| b.1), "entropy": it.entropy, "confidence": it.confidence, "seconds": it.seconds}),
        );
        self.state.iterations.push(it);
        self.persist()?;
        if let Some(b) = self.state.best().cloned() {
            let bdir = self.dir.root().join("best");
            std::fs::create_dir_all(&bdir)?;
            if let Some(src) = &b.snippet {
                self.dir.write_text(&bdir.join("reward.rs"), src)?;
            }
            self.dir.write_json(&bdir.join("summary.json"), &serde_json::json!({"iteration": b.iteration, "candidate": b.index, "fitness": b.fitness(), "model": b.model, "components": b.components}))?;
        }
        Ok(())
    }

    /// Steps 1–4: plan, sample K candidates, check and repair them.
    async fn generate(
        &mut self,
        k: u32,
        temperature: f64,
        mode: Mode,
        models: &mut BTreeMap<Stage, String>,
        it: &mut Iteration,
    ) -> Result<Vec<Candidate>> {
        let method = self.cfg.search.method;
        let prev = self.state.iterations.last().cloned();
        let code_model = self.select(Stage::Code, k)?;
        models.insert(Stage::Code, code_model.clone());
        let mut seeds: Vec<Candidate> = Vec::new();
        let mut reflection = String::new();

        // Step 2: the plan — Think on the first iteration, the previous Analysis afterwards.
        if method == Method::Dycot {
            match prev.as_ref().and_then(|p| p.analysis.clone()).filter(|a| a.error.is_none()) {
                Some(a) => {
                    it.plan = a.plan.clone().or_else(|| prev.as_ref().and_then(|p| p.plan.clone()));
                    it.analysis_content = Some(a.text.clone());
                    if let Some(src) = a.improved.clone() {
                        seeds.push(self.seed_candidate(k, &a, src, temperature, mode));
                    }
                }
                None if k > 0 && prev.as_ref().is_some_and(|p| p.plan.is_some() || p.analysis_content.is_some()) => {
                    let p = prev.as_ref().expect("checked");
                    it.plan = p.plan.clone();
                    it.analysis_content = p.analysis_content.clone();
                }
                None => {
                    let model = self.select(Stage::Think, k)?;
                    models.insert(Stage::Think, model.clone());
                    let (plan, text) = self.think(k, &model, temperature, mode).await;
                    it.plan = plan;
                    it.analysis_content = text;
                }
            }
        }
        if method == Method::Eureka {
            if let Some(best) = prev.as_ref().and_then(|p| p.best_candidate()) {
                reflection = reward_reflection(best, mode, self.env);
            } else if let Some(p) = &prev {
                reflection = format!(
                    "All {} rewards of the previous iteration failed; the last error was: {}",
                    p.candidates.len(),
                    p.candidates.last().and_then(|c| c.attempts.last()).and_then(|a| a.error.clone()).unwrap_or_default()
                );
            }
        }

        // Step 3: K candidates in parallel.
        let k_total = self.cfg.search.candidates;
        let first = seeds.len() as u32;
        self.say(format!(
            "  code: {} candidates from {code_model} ({mode:?}){}",
            k_total - first,
            if first > 0 { ", plus the analysis's improved reward" } else { "" }
        ));
        let mut tasks = tokio::task::JoinSet::new();
        for j in 0..k_total {
            let ctx = self.ctx.clone();
            let seed = seeds.get(j as usize).cloned();
            let job = CodeJob {
                k,
                j,
                model: code_model.clone(),
                temperature,
                mode,
                method,
                plan: it.plan.clone(),
                analysis_content: it.analysis_content.clone().unwrap_or_default(),
                previous: prev.as_ref().and_then(|p| p.best_candidate()).and_then(|c| c.lines.clone()),
                reflection: reflection.clone(),
            };
            tasks.spawn(async move {
                match seed {
                    Some(c) => ctx.check_and_repair(c, &job).await,
                    None => ctx.candidate(job).await,
                }
            });
        }
        let mut out: Vec<Candidate> = Vec::new();
        while let Some(r) = tasks.join_next().await {
            out.push(r.context("a candidate task failed")?);
        }
        out.sort_by_key(|c| c.index);
        if let Some(m) = self.ctx.repair_model.lock().unwrap_or_else(|p| p.into_inner()).clone() {
            models.insert(Stage::Repair, m);
        }
        Ok(out)
    }

    fn seed_candidate(&self, k: u32, a: &AnalysisOut, src: String, temperature: f64, mode: Mode) -> Candidate {
        let mut c = Candidate::new(k, 0, Origin::Analysis, mode, &a.model, temperature);
        c.lines = a.improved_lines.clone();
        c.attempts.push(Attempt::answered(Author::new(Stage::Analysis, &a.model), a.text.clone(), src));
        c
    }

    async fn think(&self, k: u32, model: &str, temperature: f64, mode: Mode) -> (Option<Plan>, Option<String>) {
        let client = self.ctx.client.as_ref().expect("LLM methods have a client");
        let req = match self.ctx.stage_prompts().think(k, model, temperature, mode) {
            Ok(r) => r,
            Err(e) => {
                self.dir.event("think_failed", serde_json::json!({"k": k, "error": e.to_string()}));
                return (None, None);
            }
        };
        self.say(format!("  think: {model}"));
        match client.complete(&req).await {
            Ok(r) if mode == Mode::Structured => match structured::parse_plan(&r.text, self.env) {
                Ok(plan) => {
                    self.dir.event("think", serde_json::json!({"k": k, "model": model, "components": plan.components.iter().map(|c| &c.name).collect::<Vec<_>>()}));
                    (Some(plan), Some(r.text))
                }
                Err(e) => {
                    self.say(format!("  think: unusable plan ({e}); the Code stage chooses its own components"));
                    self.dir.event("think_failed", serde_json::json!({"k": k, "model": model, "error": e.to_string()}));
                    (None, Some(r.text))
                }
            },
            Ok(r) => {
                self.dir.event("think", serde_json::json!({"k": k, "model": model, "chars": r.text.len()}));
                (None, Some(r.text))
            }
            Err(e) => {
                self.say(format!("  think failed: {e}"));
                self.dir.event("think_failed", serde_json::json!({"k": k, "model": model, "error": e.to_string()}));
                (None, None)
            }
        }
    }

    /// Step 5: trains the usable candidates concurrently; each result is written as it lands.
    async fn train(&self, k: u32, idir: &Path, cands: &mut [Candidate]) -> Result<()> {
        let mut jobs = Vec::new();
        let mut slots = Vec::new();
        for c in cands.iter_mut() {
            let path = idir.join(format!("train-{:02}.json", c.index));
            if let Some(t) = read_json::<TrainOutcome>(&path)? {
                c.train = Some(t);
                continue;
            }
            let reward = if c.origin == Origin::Builtin {
                RewardSource::Builtin
            } else {
                let Some(src) = &c.snippet else { continue };
                let snippet = Snippet { lang: Lang::Rust, source: src.clone() };
                let compiled =
                    self.ctx.compiler.compile(&snippet, self.env).map_err(|e| anyhow::anyhow!("recompiling a checked candidate: {e}"))?;
                RewardSource::Module(
                    self.ctx.sandbox.load(&compiled, self.env).map_err(|e| anyhow::anyhow!("loading a checked candidate: {e}"))?,
                )
            };
            let seed =
                if c.origin == Origin::Builtin { self.cfg.search.seed.wrapping_add(u64::from(c.index)) } else { self.cfg.search.seed };
            let config = PpoConfig { total_timesteps: self.cfg.search.train_steps, seed, ..self.cfg.ppo.clone() };
            jobs.push(TrainJob { env: self.env, reward, config });
            slots.push((c.index as usize, path));
        }
        if jobs.is_empty() {
            return Ok(());
        }
        self.say(format!("  train: {} candidates x {} steps", jobs.len(), self.cfg.search.train_steps));
        let threads = self.cfg.search.train_threads;
        let started = Instant::now();
        let results = tokio::task::spawn_blocking(move || ppo::train_many(jobs, threads)).await.context("training pool")?;
        for ((i, path), r) in slots.into_iter().zip(results) {
            let c = &mut cands[i];
            let outcome = match r {
                Ok((report, _policy)) => {
                    let last = report.curve.last();
                    let fitness = last.map_or(self.state.random_fitness, |p| p.fitness_mean);
                    TrainOutcome {
                        fitness,
                        fitness_std: last.map_or(0.0, |p| p.fitness_std),
                        success_rate: last.map_or(0.0, |p| p.success_rate),
                        best_fitness: report.curve.iter().map(|p| p.fitness_mean).fold(f64::NEG_INFINITY, f64::max),
                        steps_to_threshold: report.steps_to_threshold,
                        steps: report.steps,
                        wall_seconds: report.wall_seconds,
                        curve: report.curve.clone(),
                        error: report.error.as_ref().map(|(s, e)| (*s, e.kind().to_string(), e.to_string())),
                        score: normalise(self.env, self.state.random_fitness, fitness),
                    }
                }
                Err(e) => TrainOutcome {
                    fitness: f64::NAN,
                    fitness_std: 0.0,
                    success_rate: 0.0,
                    best_fitness: f64::NAN,
                    steps_to_threshold: None,
                    steps: 0,
                    wall_seconds: 0.0,
                    curve: Vec::new(),
                    error: Some((0, "training".into(), e)),
                    score: 0.0,
                },
            };
            match &outcome.error {
                Some((step, kind, msg)) => self.say(format!("    candidate {}: stopped at step {step} ({kind}): {msg}", c.index)),
                None => self.say(format!(
                    "    candidate {}: fitness {:.1} (success {:.0}%)",
                    c.index,
                    outcome.fitness,
                    outcome.success_rate * 100.0
                )),
            }
            self.dir.event("trained", serde_json::json!({"k": k, "candidate": c.index, "fitness": outcome.fitness, "success_rate": outcome.success_rate, "error": outcome.error}));
            self.dir.write_json(&path, &outcome)?;
            c.train = Some(outcome);
        }
        self.say(format!("  train: done in {:.1} s", started.elapsed().as_secs_f64()));
        Ok(())
    }

    /// Step 6: the Analysis stage.
    async fn analyse(&self, k: u32, best: &Candidate, it: &Iteration, model: String, mode: Mode) -> AnalysisOut {
        let client = self.ctx.client.as_ref().expect("dycot has a client");
        let t = best.train.as_ref().expect("best is trained");
        let mut out =
            AnalysisOut { model: model.clone(), text: String::new(), plan: None, improved: None, improved_lines: None, error: None };
        let req = match self.ctx.stage_prompts().analysis(it, best, &model, mode, self.state.random_fitness) {
            Ok(r) => r,
            Err(e) => {
                out.error = Some(e.to_string());
                return out;
            }
        };
        self.say(format!("  analysis: {model} on candidate {} (fitness {:.1})", best.index, t.fitness));
        match client.complete(&req).await {
            Err(e) => out.error = Some(e.to_string()),
            Ok(r) => {
                out.text = r.text.clone();
                if mode == Mode::Structured {
                    match structured::parse_plan(&r.text, self.env) {
                        Ok(plan) => {
                            // The improved reward: the best candidate's formulas for the components the plan keeps.
                            let kept: Vec<Line> =
                                best.lines.iter().flatten().filter(|l| plan.components.iter().any(|c| c.name == l.name)).cloned().collect();
                            if !kept.is_empty() {
                                let p = Plan {
                                    objective: plan.objective.clone(),
                                    components: plan.components.iter().filter(|c| kept.iter().any(|l| l.name == c.name)).cloned().collect(),
                                };
                                out.improved = Some(structured::assemble(&kept, Some(&p)));
                                out.improved_lines = Some(kept);
                            }
                            out.plan = Some(plan);
                        }
                        Err(e) => out.error = Some(e.to_string()),
                    }
                } else {
                    out.improved = extract_code(&r.text);
                }
            }
        }
        self.dir.event("analysis", serde_json::json!({"k": k, "model": model, "error": out.error, "improved": out.improved.is_some()}));
        out
    }
}

/// Why an answer is not a usable reward.
struct Failure {
    kind: String,
    message: String,
    context: String,
}

impl Ctx {
    fn client(&self) -> &Client {
        self.client.as_ref().expect("LLM methods have a client")
    }

    fn say(&self, msg: impl AsRef<str>) {
        if self.verbose {
            // Progress is best effort: a closed stderr (`dycot run 2>&1 | head`) must not
            // panic a worker. Messages quote reward code's panics: no raw control characters.
            use std::io::Write;
            let _ = writeln!(std::io::stderr(), "{}", check::escape_controls(msg.as_ref(), true));
        }
    }

    fn stage_prompts(&self) -> StagePrompts<'_> {
        StagePrompts { dir: &self.prompts, env: self.env, search: &self.search }
    }

    /// Code request of candidate `job.j`.
    fn code_request(&self, job: &CodeJob, mode: Mode) -> Result<Request, String> {
        self.stage_prompts().code(job, mode).map_err(|e| e.to_string())
    }

    /// Reads an answer into a snippet (structured: parsed lines assembled by the host).
    fn read_answer(&self, text: &str, mode: Mode, plan: Option<&Plan>, method: Method) -> Result<(String, Option<Vec<Line>>), Failure> {
        match mode {
            Mode::Structured => {
                let names: Option<Vec<String>> =
                    plan.filter(|_| method == Method::Dycot).map(|p| p.components.iter().map(|c| c.name.clone()).collect());
                let lines = structured::parse_lines(text, self.env, names.as_deref()).map_err(|e| Failure {
                    kind: "grammar".into(),
                    message: e.to_string(),
                    context: text.lines().take(6).collect::<Vec<_>>().join("\n"),
                })?;
                Ok((structured::assemble(&lines, plan.filter(|_| method == Method::Dycot)), Some(lines)))
            }
            Mode::FreeForm => extract_code(text).map(|c| (c, None)).ok_or_else(|| Failure {
                kind: "no_code".into(),
                message: "the answer has no ```rust code block with fn compute_reward".into(),
                context: text.chars().take(300).collect(),
            }),
        }
    }

    /// Compiles and smoke-checks `source` in the sandbox.
    async fn sandbox_check(self: &Arc<Self>, source: String) -> Result<(String, Vec<String>), Failure> {
        let ctx = self.clone();
        let src = source.clone();
        let report = tokio::task::spawn_blocking(move || {
            let snippet = Snippet { lang: Lang::Rust, source: src };
            check::check(
                &ctx.compiler,
                &ctx.sandbox,
                &snippet,
                ctx.env,
                CheckOptions { transitions: ctx.search.smoke_transitions, num_envs: 8, seed: ctx.search.seed },
            )
        })
        .await
        .map_err(|e| Failure { kind: "host".into(), message: e.to_string(), context: String::new() })?;
        match (report.ok, report.error) {
            (true, _) => Ok((report.wasm_hash.unwrap_or_default(), report.outputs.iter().skip(1).map(|o| o.name.clone()).collect())),
            (false, Some(e)) => Err(failure_of(&e, &source)),
            (false, None) => Err(Failure { kind: "check".into(), message: "the sandbox check failed".into(), context: String::new() }),
        }
    }

    /// One fresh candidate: Code, then checks and repairs.
    async fn candidate(self: Arc<Self>, job: CodeJob) -> Candidate {
        let mut c = Candidate::new(job.k, job.j, Origin::Code, job.mode, &job.model, job.temperature);
        let answer = match self.code_request(&job, job.mode) {
            Ok(req) => self.client().complete(&req).await.map(|r| r.text).map_err(|e| e.to_string()),
            Err(e) => Err(e),
        };
        match answer {
            Ok(text) => {
                let (source, lines) = match self.read_answer(&text, job.mode, job.plan.as_ref(), job.method) {
                    Ok((s, l)) => (s, l),
                    Err(f) => {
                        c.attempts.push(Attempt::failed(Author::new(Stage::Code, &job.model), text, &f.kind, f.message));
                        return self.repair_loop(c, &job).await;
                    }
                };
                c.lines = lines;
                c.attempts.push(Attempt::answered(Author::new(Stage::Code, &job.model), text, source));
                self.check_and_repair(c, &job).await
            }
            Err(e) => {
                c.attempts.push(Attempt::failed(Author::new(Stage::Code, &job.model), String::new(), "llm", e));
                self.finish(c)
            }
        }
    }

    /// Checks the last attempt; on failure, repairs.
    async fn check_and_repair(self: Arc<Self>, mut c: Candidate, job: &CodeJob) -> Candidate {
        if self.check_last(&mut c).await {
            self.finish(c)
        } else {
            self.repair_loop(c, job).await
        }
    }

    /// Sandbox-checks the source of the candidate's last attempt: accepts it, or records the
    /// failure (class, message, snippet line) on that attempt for the Repair prompt.
    async fn check_last(self: &Arc<Self>, c: &mut Candidate) -> bool {
        let source = c.attempts.last().map(|a| a.source.clone()).unwrap_or_default();
        match self.sandbox_check(source.clone()).await {
            Ok(module) => {
                c.accept(source, module);
                true
            }
            Err(f) => {
                if let Some(a) = c.attempts.last_mut() {
                    a.error_kind = Some(f.kind);
                    a.error = Some(format!("{}\n{}", f.message, f.context).trim().to_string());
                }
                false
            }
        }
    }

    /// Up to `repair_attempts` Repair calls on the last failed attempt; then, for free-form
    /// answers, one structured regeneration when allowed.
    async fn repair_loop(self: Arc<Self>, mut c: Candidate, job: &CodeJob) -> Candidate {
        let attempts = if job.method == Method::Eureka { 0 } else { self.search.repair_attempts };
        for n in 0..attempts {
            let last = c.attempts.last().expect("a failed attempt").clone();
            let model = {
                let mut slot = self.repair_model.lock().unwrap_or_else(|p| p.into_inner());
                match slot.clone() {
                    Some(m) => m,
                    None => {
                        let m = self
                            .selector
                            .lock()
                            .unwrap_or_else(|p| p.into_inner())
                            .select(Stage::Repair.as_str(), job.k)
                            .unwrap_or_else(|_| job.model.clone());
                        *slot = Some(m.clone());
                        m
                    }
                }
            };
            self.say(format!(
                "    candidate {}: {} -> repair {} with {model}",
                c.index,
                last.error_kind.clone().unwrap_or_default(),
                n + 1
            ));
            self.dir.event("repair", serde_json::json!({"k": job.k, "candidate": c.index, "attempt": n + 1, "model": model, "error_kind": last.error_kind, "error": last.error}));
            let mode = c.mode;
            let faulty = match (&c.lines, mode) {
                (Some(lines), Mode::Structured) if last.error_kind.as_deref() != Some("grammar") => structured::lines_text(lines),
                _ if last.source.is_empty() => last.answer.clone(),
                _ => last.source.clone(),
            };
            let (kind, error) = (last.error_kind.clone().unwrap_or_default(), last.error.clone().unwrap_or_default());
            let input = RepairInput { error_kind: &kind, error: &error, faulty: &faulty, n };
            let req = match self.stage_prompts().repair(job, c.index, mode, &model, &input) {
                Ok(r) => r,
                Err(e) => {
                    c.attempts.push(Attempt::failed(Author::new(Stage::Repair, &model), String::new(), "prompt", e.to_string()));
                    break;
                }
            };
            let text = match self.client().complete(&req).await {
                Ok(r) => r.text,
                Err(e) => {
                    c.attempts.push(Attempt::failed(Author::new(Stage::Repair, &model), String::new(), "llm", e.to_string()));
                    continue;
                }
            };
            match self.read_answer(&text, mode, job.plan.as_ref(), job.method) {
                Err(f) => c.attempts.push(Attempt::failed(Author::new(Stage::Repair, &model), text, &f.kind, f.message)),
                Ok((source, lines)) => {
                    if lines.is_some() {
                        c.lines = lines;
                    }
                    c.attempts.push(Attempt::answered(Author::new(Stage::Repair, &model), text, source));
                    if self.check_last(&mut c).await {
                        return self.finish(c);
                    }
                }
            }
        }
        if c.mode == Mode::FreeForm && self.search.fallback_structured && job.method != Method::Eureka && c.origin == Origin::Code {
            self.say(format!("    candidate {}: still failing after {attempts} repairs, regenerating in structured mode", c.index));
            self.dir.event("fallback_structured", serde_json::json!({"k": job.k, "candidate": c.index}));
            c.mode = Mode::Structured;
            c.origin = Origin::Fallback;
            let fallback = CodeJob { plan: None, method: Method::ZeroShot, ..job.clone() };
            if let Ok(req) = self.code_request(&fallback, Mode::Structured) {
                match self.client().complete(&req).await {
                    Ok(r) => match self.read_answer(&r.text, Mode::Structured, None, Method::ZeroShot) {
                        Ok((source, lines)) => {
                            c.lines = lines;
                            c.attempts.push(Attempt::answered(Author::new(Stage::Code, &job.model), r.text, source));
                            self.check_last(&mut c).await;
                        }
                        Err(f) => c.attempts.push(Attempt::failed(Author::new(Stage::Code, &job.model), r.text, &f.kind, f.message)),
                    },
                    Err(e) => c.attempts.push(Attempt::failed(Author::new(Stage::Code, &job.model), String::new(), "llm", e.to_string())),
                }
            }
        }
        self.finish(c)
    }

    /// Writes the candidate's files and reports it.
    fn finish(&self, c: Candidate) -> Candidate {
        if let Ok(d) = self.dir.iter_dir(c.iteration) {
            let src = c.snippet.clone().or_else(|| c.attempts.last().map(|a| a.source.clone())).unwrap_or_default();
            let _ = self.dir.write_text(&d.join(format!("cand-{:02}.rs", c.index)), &src);
            let _ = self.dir.write_json(&d.join(format!("cand-{:02}.json", c.index)), &c);
        }
        let verdict = if c.usable() {
            format!("usable{} ({} components)", if c.repaired() { " after repair" } else { "" }, c.components.len())
        } else {
            format!("unusable: {}", c.attempts.last().and_then(|a| a.error.clone()).unwrap_or_default().lines().next().unwrap_or(""))
        };
        self.say(format!("    candidate {}: {verdict}", c.index));
        self.dir.event("candidate", serde_json::json!({"k": c.iteration, "candidate": c.index, "usable": c.usable(), "repaired": c.repaired(), "attempts": c.attempts.len(), "wasm_hash": c.wasm_hash, "status": c.status().to_string()}));
        c
    }
}

/// The failure the Repair stage sees: class, message, the snippet line it points at.
fn failure_of(e: &RewardError, source: &str) -> Failure {
    let line_of = |l: u32| source.lines().nth(l.saturating_sub(1) as usize).map(|s| format!("line {l}: {}", s.trim())).unwrap_or_default();
    let context = match e {
        RewardError::Rejected { line, .. } => line_of(*line),
        RewardError::Trap { line: Some(l), .. } => line_of(*l),
        RewardError::Compile { diagnostics } => {
            diagnostics.iter().filter(|d| d.level == "error").filter_map(|d| d.line).map(line_of).collect::<Vec<_>>().join("\n")
        }
        _ => String::new(),
    };
    Failure { kind: e.kind().into(), message: e.to_string(), context }
}

/// The Rust code block of a free-form answer (```rust, then any fenced block, then a bare
/// answer that defines `compute_reward`).
pub fn extract_code(text: &str) -> Option<String> {
    let mut blocks = Vec::new();
    let mut rest = text;
    while let Some(start) = rest.find("```") {
        let after = &rest[start + 3..];
        let (lang, body) = after.split_once('\n').unwrap_or(("", after));
        let Some(end) = body.find("```") else {
            blocks.push((lang.trim().to_string(), body.to_string()));
            break;
        };
        blocks.push((lang.trim().to_string(), body[..end].to_string()));
        rest = &body[end + 3..];
    }
    let has_fn = |s: &str| s.contains("fn compute_reward");
    blocks
        .iter()
        .find(|(l, b)| l == "rust" && has_fn(b))
        .or_else(|| blocks.iter().find(|(_, b)| has_fn(b)))
        .map(|(_, b)| b.trim().to_string() + "\n")
        .or_else(|| has_fn(text).then(|| text.trim().to_string() + "\n"))
}

/// Eureka's reward reflection: the best reward, its component values at checkpoints, fitness.
fn reward_reflection(best: &Candidate, mode: Mode, d: &EnvDescriptor) -> String {
    let code = match (&best.lines, mode) {
        (Some(lines), Mode::Structured) => structured::lines_text(lines),
        _ => best.snippet.clone().unwrap_or_default(),
    };
    let t = best.train.as_ref();
    let mut s = format!(
        "We trained a policy on this reward:\n{code}\nand tracked the values of its components and the task fitness ({}) at checkpoints:\n",
        d.fitness
    );
    if let Some(t) = t {
        for name in &best.components {
            let vals: Vec<String> = t
                .curve
                .iter()
                .map(|p| p.components.iter().find(|(n, _)| n == name).map_or("-".into(), |(_, v)| format!("{v:.3}")))
                .collect();
            s.push_str(&format!("{name}: [{}]\n", vals.join(", ")));
        }
        let f: Vec<String> = t.curve.iter().map(|p| format!("{:.1}", p.fitness_mean)).collect();
        s.push_str(&format!("fitness: [{}]\nsuccess rate: {:.0}%\n", f.join(", "), t.success_rate * 100.0));
    }
    s.push_str("Analyse this feedback and write an improved reward.");
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn code_is_extracted_from_fenced_or_bare_answers() {
        let a = "Here:\n```python\nprint(1)\n```\n```rust\nfn compute_reward(t: &Transition, c: &mut Components) -> f32 { 1.0 }\n```\n";
        assert!(extract_code(a).unwrap().starts_with("fn compute_reward"));
        assert!(extract_code("fn compute_reward(t: &Transition, c: &mut Components) -> f32 { 0.0 }").is_some());
        assert!(
            extract_code("```rust\nfn compute_reward(t: &Transition, c: &mut Components) -> f32 { 0.0 }").is_some(),
            "unterminated fence"
        );
        assert_eq!(extract_code("I cannot help with that."), None);
    }

    #[test]
    fn fitness_is_normalised_between_random_and_the_threshold() {
        let d = dycot_envs::descriptor("cartpole").unwrap();
        assert_eq!(normalise(d, 25.0, 25.0), 0.0);
        assert_eq!(normalise(d, 25.0, 500.0), 1.0);
        assert!((normalise(d, 25.0, 250.0) - 225.0 / 450.0).abs() < 1e-12);
        assert_eq!(normalise(d, 25.0, 3.0), 0.0);
    }

    #[test]
    fn run_configs_refuse_unknown_keys_and_bad_values() {
        let c = RunConfig::from_toml("env = \"cartpole\"\n[search]\niterations = 2\nmethod = \"zero-shot\"\n").unwrap();
        assert_eq!((c.search.iterations, c.search.method), (2, Method::ZeroShot));
        assert!(RunConfig::from_toml("[search]\niteratons = 2\n").unwrap_err().to_string().contains("run config"));
        assert!(RunConfig::from_toml("env = \"pong\"\n").is_err());
        assert!(RunConfig::from_toml("[search]\ncandidates = 0\n").is_err());
        let round = RunConfig::from_toml(&toml::to_string(&RunConfig::default()).unwrap()).unwrap();
        assert_eq!(round, RunConfig::default());
    }
}
