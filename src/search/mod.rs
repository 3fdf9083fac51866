//! The DyCoT-RE search (paper section 3, appendix A and B) and its baselines.
//!
//! One iteration k, top to bottom in [`Search::iteration`]:
//! 1. the model selector picks each stage's model, the temperature controller gives `T_k`;
//! 2. Think decomposes the task into components (iteration 0; later iterations start from the
//!    previous Analysis, optionally thinking again after an iteration that trained nothing);
//! 3. Code samples K candidates in parallel at `T_k`;
//! 4. each candidate is compiled and smoke-checked in the sandbox; failures go to Repair with
//!    the typed diagnostics, up to `repair_attempts` times;
//! 5. PPO trains on every usable candidate concurrently and measures the env's true fitness;
//!    a reward that fails during training goes to Repair with the failure and its step, and
//!    is trained again if the repair fixes it ([`retrain`]);
//! 6. Analysis reads the best candidate's metrics and returns an improved reward, which seeds
//!    the next iteration;
//! 7. the controllers update and the iteration is persisted ([`crate::run::dir`]); [`run`] returns
//!    the final state, and the caller writes the report ([`crate::report::write`]).
//!
//! Methods: `dycot` (all of it), `eureka` (K samples at a fixed temperature from one model,
//! reward reflection, no Think, no controllers, no repair), `zero-shot` (one direct prompt, one
//! iteration, repair only) and `human` (the env's built-in reward). Each stage has a
//! structured mode ([`structured`]) for small models and the paper's free-form mode.

mod answer;
mod error;
mod feedback;
mod human;
pub mod preflight;
pub mod prompt;
mod resume;
mod retrain;
mod signs;
mod stages;
pub mod structured;
mod tb;
mod train;
mod worker;

use crate::run::dir::{RunDir, RunFile};
use crate::run::{
    normalise, validate_candidates, AnalysisOut, Attempt, Author, Candidate, CodeCheckpoint, FailureKind, FuzzNote,
    Iteration, Method, Mode, ModeChoice, Origin, RunConfig, RunError, RunOptions, SearchConfig, State, TrainError,
    TrainOutcome,
};

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::{Arc, Mutex};
use std::time::Instant;

use dycot_engine::{Compiler, Lang, Snippet};
use dycot_envs::EnvDescriptor;

use crate::controllers::{confidence, kde_entropy, ModelSelector, TemperatureController};
use crate::executor::ray::RayExecutor;
use crate::executor::{ExecutorChoice, ExecutorKind};

pub use answer::extract_code;
use dycot_llm::{Backend, Client, Stage, Transcript};
use dycot_ppo::{self, PpoConfig, RewardSource, TrainJob};
pub use error::{Result, SearchError};
pub use prompt::CodeJob;
pub use signs::{best_flips, SIGN_MARGIN};
use worker::{Ctx, Step};

/// Runs (or resumes) a search; returns the final state.
pub async fn run(config: RunConfig, opts: RunOptions) -> Result<State> {
    let config = if opts.resume {
        if !opts.dir.join("events.jsonl").is_file() && !opts.dir.join("state.json").is_file() {
            return Err(SearchError::Refused(format!(
                "{} is not a run directory (it has no events.jsonl or state.json); nothing to resume",
                opts.dir.display()
            )));
        }
        let mut recorded = RunConfig::load_in(&opts.dir)?;
        ExecutorChoice::resume(opts.executor.as_ref(), &mut recorded.executor).map_err(SearchError::Refused)?;
        resume::resumed_env(&opts, &mut recorded, &config)?;
        recorded.validate()?;
        if recorded.search.method != Method::Human {
            recorded.llm.take_endpoint(&config.llm)?;
        }
        if let Some(n) = opts.iterations.filter(|n| *n != recorded.search.iterations) {
            if matches!(recorded.search.method, Method::ZeroShot | Method::Human) {
                return Err(SearchError::Refused(format!(
                    "--iterations {n}: {} holds a {} baseline run, which runs one iteration",
                    opts.dir.display(),
                    recorded.search.method.as_str()
                )));
            }
            recorded.search.iterations = n;
            recorded.validate()?;
        }
        recorded
    } else {
        config.validate()?;
        if opts.dir.join("state.json").exists() || opts.dir.join("events.jsonl").exists() {
            return Err(SearchError::Refused(format!(
                "{} already holds a run; pass --resume to continue it or choose another --out",
                opts.dir.display()
            )));
        }
        config
    };
    let dir = RunDir::open(&opts.dir)?;
    if let Some(n) = opts.iterations.filter(|_| opts.resume) {
        let done = dir.read_json::<State>(RunFile::State)?.map_or(0, |s| s.iterations.len());
        if (n as usize) < done {
            return Err(SearchError::Refused(format!(
                "{} already has {done} finished iterations; --iterations {n} cannot undo them",
                opts.dir.display()
            )));
        }
    }
    if !opts.resume || opts.iterations.is_some() {
        dir.write_text(&dir.root().join("config.toml"), &toml::to_string(&config).expect("a run config serialises"))?;
    }
    let env = crate::run::env_of_run(&config, &dir).map_err(|e| SearchError::Refused(e.to_string()))?;
    let client = if config.search.method == Method::Human {
        None
    } else {
        let path = dir.root().join("transcript.jsonl");
        let recorded = if opts.resume {
            Transcript::read_for_resume(&path).map_err(|e| SearchError::Refused(e.to_string()))?
        } else {
            Vec::new()
        };
        if opts.resume {
            Transcript::drop_unfinished_tail(&path)
                .map_err(|e| RunError::Directory(format!("repairing the transcript: {e}")))?;
        }
        let transcript = Arc::new(
            Transcript::open(&path)
                .map_err(|e| RunError::io(format!("opening the transcript {}", path.display()), e))?,
        );
        // A resumed run asks nothing that reached the transcript: those answers are reused.
        let client = config.llm.client(Some(transcript))?.reuse_answers(recorded);
        Some(if opts.verbose { client.with_progress(dycot_llm::progress::Progress::for_stderr()) } else { client })
    };
    if let (Some(m), Some(c)) = (&config.search.fixed_model, &client) {
        offered(c.backend(), m).await?;
    }
    let executor = match config.executor.kind {
        ExecutorKind::Local => None,
        ExecutorKind::Ray => Some(Arc::new(
            RayExecutor::connect(&config.executor, opts.active_jobs.clone())
                .await
                .map_err(|e| SearchError::Cluster(format!("{e}\nthe run in {} cannot train", opts.dir.display())))?,
        )),
    };
    let mut search = Search::new(config, env, client, dir, opts.verbose, executor)?;
    search.human = opts.human.clone();
    if let Some(w) = search.executor.as_ref().and_then(|e| e.warning()) {
        search.say(w);
    }
    search.run().await?;
    Ok(search.state)
}

/// What a run interrupted by Ctrl-C leaves, and how to go on: its finished iterations (read
/// back from `state.json`) and the `--resume` command.
pub fn interrupted_message(dir: &Path) -> String {
    let done = RunFile::State.read_json::<State>(dir).ok().flatten().map_or(0, |s| s.iterations.len());
    let cfg = RunConfig::load_in(dir).ok();
    let total = cfg.as_ref().map(|c| c.search.iterations);
    let flags =
        cfg.map(|c| c.llm.resume_flags() + &c.executor.resume_flags() + &resume::env_flag(&c)).unwrap_or_default();
    let of = total.map(|t| format!(" of {t}")).unwrap_or_default();
    let shown = dycot_interface::text::escape_controls(&dir.display().to_string(), false);
    format!(
        "interrupted: {done}{of} iterations finished and saved in {shown} (the unfinished one keeps its finished stages, trainings and LLM answers); continue with:\n  dycot run --resume {shown}{flags}"
    )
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
    Err(SearchError::Refused(format!(
        "--fixed-model `{model}`: the {} backend has no such model; it offers: {}",
        backend.name(),
        if listed.is_empty() { "none".to_string() } else { listed.join(", ") }
    )))
}

/// The running search.
struct Search {
    cfg: RunConfig,
    env: &'static EnvDescriptor,
    ctx: Arc<Ctx>,
    state: State,
    dir: Arc<RunDir>,
    /// The `ray` executor; `None`: trainings run in this process.
    executor: Option<Arc<RayExecutor>>,
    /// Where a person's notes come from ([`crate::human`]); `None`: nobody is asked.
    human: Option<crate::human::Feedback>,
}

impl Search {
    fn new(
        cfg: RunConfig,
        env: &'static EnvDescriptor,
        client: Option<Client>,
        dir: RunDir,
        verbose: bool,
        executor: Option<Arc<RayExecutor>>,
    ) -> Result<Self> {
        let dir = Arc::new(dir);
        let pools = match &client {
            Some(c) => cfg.llm.pools_for(c.backend()),
            None => dycot_llm::config::Pools::single("builtin"),
        };
        let pools: BTreeMap<Stage, Vec<String>> = Stage::ALL
            .into_iter()
            .map(|stage| {
                let pool = match &cfg.search.fixed_model {
                    Some(m) => vec![m.clone()],
                    None if cfg.search.method == Method::Eureka => {
                        pools.of(Stage::Code).iter().take(1).cloned().collect()
                    }
                    None => pools.of(stage).to_vec(),
                };
                (stage, pool)
            })
            .collect();
        let state_path = dir.root().join("state.json");
        let state = match dir.read_json::<State>(RunFile::State)? {
            Some(s) => {
                s.validate(&state_path)?;
                resume::same_env(&s, env, &state_path)?;
                s
            }
            None => {
                let random = dycot_ppo::evaluate_random_seeds(env, &cfg.ppo.eval_seed_list())
                    .map_err(|e| SearchError::Refused(format!("random play in `{}`: {e}", cfg.env)))?;
                State {
                    env: dycot_envs::name_of(env),
                    descriptor_sha256: resume::descriptor_hash(env),
                    method: cfg.search.method,
                    backend: client.as_ref().map_or("none", |c| c.backend().name()).into(),
                    random_fitness: random.iter().sum::<f64>() / random.len().max(1) as f64,
                    iterations: Vec::new(),
                    temperature: TemperatureController::new(cfg.search.temperature.clone()),
                    selector: ModelSelector::new(
                        pools,
                        cfg.search.strategy.clone(),
                        cfg.search.selector.clone(),
                        cfg.search.seed,
                    ),
                    finished: false,
                }
            }
        };
        let prompts = cfg.search.prompts.clone().unwrap_or_else(crate::prompts::default_dir);
        let sandbox =
            dycot_ppo::smoke::default_sandbox().map_err(|error| SearchError::Sandbox { what: "sandbox", error })?;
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
            remote_fuzz: executor.clone().filter(|_| cfg.executor.fuzz_on_cluster),
        });
        Ok(Search { cfg, env, ctx, state, dir, executor, human: None })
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
        Ok(())
    }

    fn persist(&mut self) -> Result<()> {
        self.state.selector = self.ctx.selector.lock().unwrap_or_else(|p| p.into_inner()).clone();
        Ok(self.dir.write_json(&self.dir.root().join("state.json"), &self.state)?)
    }

    fn select(&self, stage: Stage, k: u32) -> Result<String> {
        self.ctx
            .selector
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .select(stage, k)
            .map_err(|e| SearchError::Refused(e.to_string()))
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
            feedback: None,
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
        let mut candidates: Vec<Candidate> = if let Some(c) = self
            .dir
            .read_json(RunFile::Candidates(k))
            .map_err(|e| RunError::State(format!("{e} (delete it to redo that stage)")))?
        {
            self.say("  candidates: reusing the checkpoint of the interrupted run");
            let saved: CodeCheckpoint = c;
            validate_candidates(&saved.candidates, k)
                .map_err(|e| RunError::State(format!("{}: {e} (delete it to redo that stage)", cand_path.display())))?;
            models = saved.models;
            it.plan = saved.plan;
            it.analysis_content = saved.analysis_content;
            saved.candidates
        } else {
            let cands = match method {
                Method::Human => (0..self.cfg.search.candidates)
                    .map(|j| Candidate::new(k, j, Origin::Builtin, mode, "builtin", 0.0))
                    .collect(),
                _ => self.generate(k, temperature, mode, &mut models, &mut it).await?,
            };
            self.stop_if_unreachable(Stage::Code)?;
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
        self.repair_after_training(k, &idir, &it, &mut candidates, &mut models).await?;
        let scores: Vec<f64> =
            candidates.iter().filter_map(|c| c.train.as_ref().filter(|t| t.error.is_none()).map(|t| t.score)).collect();
        it.entropy = kde_entropy(&scores);
        it.confidence = confidence(&scores);
        it.best = candidates
            .iter()
            .filter(|c| c.train.as_ref().is_some_and(|t| t.error.is_none()))
            .max_by(|a, b| a.fitness().partial_cmp(&b.fitness()).unwrap_or(std::cmp::Ordering::Equal))
            .map(|c| c.index);
        it.best_score =
            it.best.and_then(|b| candidates.get(b as usize)).and_then(|c| c.train.as_ref()).map(|t| t.score);
        it.candidates = candidates;
        it.models = models;

        // Step 6: analysis of the best candidate seeds the next iteration.
        if method == Method::Dycot && k + 1 < n {
            if let Some(best) = it.best_candidate().cloned() {
                let model = self.select(Stage::Analysis, k)?;
                it.models.insert(Stage::Analysis, model.clone());
                it.feedback = self.human_note(k, &it).await?;
                it.analysis = Some(self.analyse(k, &best, &it, model, mode).await);
                self.stop_if_unreachable(Stage::Analysis)?;
            }
        }
        Ok(it)
    }

    /// A finished DyCoT run has no Analysis of its last iteration; one that is extended needs
    /// it to seed the next iteration.
    async fn analyse_last(&mut self) -> Result<()> {
        let Some(mut last) = self.state.iterations.last().cloned() else { return Ok(()) };
        if self.cfg.search.method != Method::Dycot || last.analysis.is_some() {
            return Ok(());
        }
        let Some(best) = last.best_candidate().cloned() else { return Ok(()) };
        let model = self.select(Stage::Analysis, last.k)?;
        last.feedback = self.human_note(last.k, &last).await?;
        let analysis = self.analyse(last.k, &best, &last, model.clone(), last.mode).await;
        self.stop_if_unreachable(Stage::Analysis)?;
        let it = self.state.iterations.last_mut().expect("checked");
        it.models.insert(Stage::Analysis, model);
        (it.analysis, it.feedback) = (Some(analysis), last.feedback);
        self.persist()
    }

    /// Stops the run, resumably, when the LLM backend could not be reached after its retries:
    /// nothing of this iteration is saved as finished, so `--resume` redoes it.
    fn stop_if_unreachable(&self, stage: Stage) -> Result<()> {
        if let Some(e) = self.ctx.client.as_ref().and_then(Client::unreachable) {
            let dir = self.dir.root().display();
            let next = match e {
                dycot_llm::LlmError::Replay { .. } => {
                    "a replay can only answer what its transcript recorded: replay a transcript of a run with the same settings".to_string()
                }
                _ => format!(
                    "once the server answers, continue with `dycot run --resume {dir}{}{}`",
                    self.cfg.llm.resume_flags(),
                    self.cfg.executor.resume_flags()
                ),
            };
            return Err(SearchError::Llm(format!(
                "{e}\nthe run in {dir} stopped at the {} stage of iteration {}, before saving it; {next}",
                stage.title(),
                self.state.iterations.len()
            )));
        }
        Ok(())
    }

    /// Step 7: controllers and persistence.
    fn finish_iteration(&mut self, it: Iteration) -> Result<()> {
        let scores: Vec<f64> = it
            .candidates
            .iter()
            .filter_map(|c| c.train.as_ref().filter(|t| t.error.is_none()).map(|t| t.score))
            .collect();
        // Models that produced broken code score 0 for those candidates.
        let with_failures: Vec<f64> = it
            .candidates
            .iter()
            .map(|c| c.train.as_ref().filter(|t| t.error.is_none()).map_or(0.0, |t| t.score))
            .collect();
        if self.cfg.search.method == Method::Dycot {
            if self.cfg.search.fixed_temperature.is_none() {
                if let Some(step) = self.state.temperature.update(&scores) {
                    self.dir.event("temperature", serde_json::to_value(step).expect("a temperature step serialises"));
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
                    Stage::Repair if !repaired.is_empty() => sel.report(stage, model, &repaired),
                    Stage::Repair => {}
                    _ => sel.report(stage, model, &with_failures),
                }
            }
            if let Some(prev) = self.state.iterations.last() {
                if let Some(a) = &prev.analysis {
                    sel.report(Stage::Analysis, &a.model, &with_failures);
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
        self.log_iteration(&it);
        self.state.iterations.push(it);
        self.persist()?;
        if let Some(b) = self.state.best().cloned() {
            let bdir = self.dir.subdir("best")?;
            if let Some(src) = &b.snippet {
                let other = if b.lang == Lang::Rust { Lang::AssemblyScript } else { Lang::Rust };
                let _ = std::fs::remove_file(bdir.join(format!("reward.{}", other.extension())));
                self.dir.write_text(&bdir.join(format!("reward.{}", b.lang.extension())), src)?;
            }
            let summary = serde_json::json!({"iteration": b.iteration, "candidate": b.index, "fitness": b.fitness(), "model": b.model, "components": b.components});
            let unchanged = self
                .dir
                .read_json::<serde_json::Value>(RunFile::BestSummary)
                .ok()
                .flatten()
                .is_some_and(|v| v == summary);
            self.dir.write_json(&bdir.join("summary.json"), &summary)?;
            if !unchanged || !bdir.join("episode.gif").is_file() {
                self.record_best_episode(&b, &bdir);
            }
        }
        Ok(())
    }

    /// Copies the best candidate's policy to `best/policy.safetensors` and renders one of its
    /// episodes to `best/episode.gif` (the report embeds it). Best effort: a run without them
    /// is complete.
    fn record_best_episode(&self, b: &Candidate, bdir: &Path) {
        if !dycot_envs::is_built_in(self.env) {
            // An env stepped in Python has no renderer here.
            return;
        }
        let Ok(bytes) = RunFile::Policy(b.iteration, b.index).read(self.dir.root()) else { return };
        let Ok(trained) = dycot_ppo::checkpoint::from_bytes(&bytes) else { return };
        if self.dir.write_bytes(&bdir.join("policy.safetensors"), &bytes).is_err() {
            return;
        }
        let (frames, _) = dycot_ppo::render::render_episode(
            self.env,
            Some(&trained),
            self.cfg.ppo.eval_seed,
            80,
            dycot_ppo::render::frame_size(self.env),
        );
        if let Ok(gif) = dycot_envs::render::gif(&frames, 4) {
            let _ = self.dir.write_bytes(&bdir.join("episode.gif"), &gif);
        }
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

        // Step 2: the plan — Think on the first iteration (on every one with
        // `search.think_every_iteration`, as the paper's loop), the previous Analysis after.
        if method == Method::Dycot {
            let mut previous = true;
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
                    // A plan none of whose rewards trained is thought again, not followed again.
                    if self.cfg.search.rethink_unproductive_plan && p.best_candidate().is_none() {
                        it.analysis_content = None;
                        previous = false;
                    }
                }
                None => previous = false,
            }
            if !previous || self.cfg.search.think_every_iteration {
                let model = self.select(Stage::Think, k)?;
                models.insert(Stage::Think, model.clone());
                let (plan, text) = self.think(k, &model, temperature, mode).await;
                // A fresh plan replaces the previous one; its text comes before the Analysis.
                it.plan = plan.or(it.plan.take());
                it.analysis_content = match (text, it.analysis_content.take()) {
                    (Some(t), Some(a)) => Some(format!("{t}\n\nAnalysis of the previous iteration:\n{a}")),
                    (t, a) => t.or(a),
                };
            }
        }
        if method == Method::Eureka {
            if let Some(best) = prev.as_ref().and_then(|p| p.best_candidate()) {
                reflection = feedback::reward_reflection(best, mode, self.env);
            } else if let Some(p) = &prev {
                reflection = feedback::all_failed(&p.candidates);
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
            let job = self.code_job(k, j, &code_model, it, &reflection);
            tasks.spawn(async move {
                match seed {
                    Some(c) => ctx.work(c, job, Step::Check { next_repair: 0 }).await,
                    None => {
                        let c = Candidate::new(job.k, job.j, Origin::Code, job.mode, &job.model, job.temperature);
                        ctx.work(c, job, Step::Code).await
                    }
                }
            });
        }
        let mut out: Vec<Candidate> = Vec::new();
        while let Some(r) = tasks.join_next().await {
            out.push(r.map_err(|e| SearchError::Host(format!("a candidate task failed: {e}")))?);
        }
        out.sort_by_key(|c| c.index);
        if let Some(m) = self.ctx.repair_model.lock().unwrap_or_else(|p| p.into_inner()).clone() {
            models.insert(Stage::Repair, m);
        }
        Ok(out)
    }

    fn seed_candidate(&self, k: u32, a: &AnalysisOut, src: String, temperature: f64, mode: Mode) -> Candidate {
        let mut c = Candidate::new(k, 0, Origin::Analysis, mode, &a.model, temperature);
        c.lang = if mode == Mode::Structured { Lang::Rust } else { self.cfg.search.lang };
        c.lines = a.improved_lines.clone();
        c.attempts.push(Attempt::answered(Author::new(Stage::Analysis, &a.model), a.text.clone(), src));
        c
    }
}
