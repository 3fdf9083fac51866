//! The run model: the run config ([`config`]), the run directory and the bounded reading of
//! its files ([`dir`]), what a search persists there (`state.json`, `iter-KK/candidates.json`,
//! `cand-JJ.json`, `train-JJ.json`: the types below) and how fitness is scored across envs
//! ([`normalise`]). The search writes it, the report and comparisons read it back; it depends
//! on neither.

pub mod config;
pub mod dir;
mod env;
mod error;
mod overrides;
mod plan;

pub use env::env_of_run;
pub use error::RunError;
pub use overrides::Overrides;
pub use plan::{ComponentPlan, Intent, Line, Normalization, Plan, SignFlip};

pub use config::{run_ppo_default, HackingPolicy, ModeChoice, RunConfig, RunOptions, SearchConfig};

use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::controllers::{ModelSelector, TemperatureController};
use dycot_engine::ErrorKind;
use dycot_envs::EnvDescriptor;
use dycot_llm::Stage;
use dycot_ppo::EvalPoint;

/// Fitness normalised per env: (f − random) / (threshold − random), so 0 is random play and 1
/// the success threshold; below random play it is negative, past the threshold above 1 (the
/// controllers see it unclamped).
pub fn normalise(d: &EnvDescriptor, random_fitness: f64, f: f64) -> f64 {
    let span = d.success.fitness_threshold - random_fitness;
    let span = if span.abs() < 1e-9 { d.success.fitness_threshold.abs().max(1.0) } else { span };
    (f - random_fitness) / span
}

/// Which search to run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Method {
    /// The full DyCoT-RE loop.
    Dycot,
    /// Eureka's loop: sampling with reward reflection, no CoT, no controllers.
    Eureka,
    /// One direct prompt, repair only.
    #[value(alias = "zero_shot")]
    ZeroShot,
    /// The env's built-in reward (the paper's human baseline).
    Human,
}

impl Method {
    /// Parses `dycot`, `eureka`, `zero-shot`, `human`.
    pub fn parse(s: &str) -> Result<Self, dycot_interface::InvalidSettings> {
        Ok(match s {
            "dycot" => Method::Dycot,
            "eureka" => Method::Eureka,
            "zero-shot" | "zero_shot" => Method::ZeroShot,
            "human" => Method::Human,
            other => {
                return Err(dycot_interface::InvalidSettings::one(format!(
                    "unknown method `{}` (dycot, eureka, zero-shot, human)",
                    dycot_interface::text::escape_controls(other, false)
                )))
            }
        })
    }

    /// The name used in prompts' file names and reports.
    pub fn as_str(self) -> &'static str {
        match self {
            Method::Dycot => "dycot",
            Method::Eureka => "eureka",
            Method::ZeroShot => "zero_shot",
            Method::Human => "human",
        }
    }
}

/// How a stage asks for its output.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Mode {
    /// JSON plans and grammar-constrained expressions; the host writes the code.
    Structured,
    /// The paper's prompts: prose analysis, code blocks in the run's language.
    FreeForm,
}

impl Mode {
    /// The name persisted and shown in reports.
    pub fn as_str(self) -> &'static str {
        match self {
            Mode::Structured => "structured",
            Mode::FreeForm => "free_form",
        }
    }
}

/// Where a candidate's code came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Origin {
    /// A Code sample.
    Code,
    /// The previous iteration's Analysis (its improved reward is candidate 0).
    Analysis,
    /// A free-form candidate regenerated in structured mode after its repairs failed.
    Fallback,
    /// The env's built-in reward (the human baseline).
    Builtin,
}

impl Origin {
    /// The name persisted and shown in reports.
    pub fn as_str(self) -> &'static str {
        match self {
            Origin::Code => "code",
            Origin::Analysis => "analysis",
            Origin::Fallback => "fallback",
            Origin::Builtin => "builtin",
        }
    }
}

/// Who wrote an attempt: a stage and its model; persisted as `stage:model`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Author {
    /// The stage.
    pub stage: Stage,
    /// The model.
    pub model: String,
}

impl Author {
    /// `stage` with `model`.
    pub fn new(stage: Stage, model: &str) -> Self {
        Author { stage, model: model.to_string() }
    }
}

impl std::fmt::Display for Author {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}:{}", self.stage.as_str(), self.model)
    }
}

impl Serialize for Author {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.collect_str(self)
    }
}

impl<'de> Deserialize<'de> for Author {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let text = String::deserialize(d)?;
        let (stage, model) = text.split_once(':').unwrap_or((&text, ""));
        let stage = Stage::parse(stage).ok_or_else(|| {
            serde::de::Error::custom(format!(
                "`{text}` is not `stage:model` with stage think, code, repair or analysis"
            ))
        })?;
        Ok(Author { stage, model: model.to_string() })
    }
}

/// Why an attempt gave no usable reward, or why training stopped: the sandbox's failure
/// classes ([`dycot_engine::ErrorKind`]), the answer's, the stage's and the host's.
/// Serialised as the snake-case name (`compile`, `no_code`, …); a name this version does not
/// know (a run written by another version) reads as [`FailureKind::Other`].
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub enum FailureKind {
    /// The sandbox refused or failed the reward (scanner, compiler, ABI, trap, output, …).
    Sandbox(ErrorKind),
    /// A structured answer broke the formula grammar.
    Grammar,
    /// A free-form answer had no code block with `compute_reward`.
    NoCode,
    /// The LLM call failed (unreachable, timed out, refused).
    Llm,
    /// The stage's prompt could not be built (a template, or a prompt over the context).
    Prompt,
    /// A host task failed (a worker panicked).
    Host,
    /// The sandbox check failed without a typed error.
    Check,
    /// Training could not run (a PPO setting, a module that cannot be instantiated).
    Training,
    /// The fuzzer found the same input giving different outputs.
    Nondeterminism,
    /// The fuzzer found one env slot's history changing another's outputs.
    StateLeak,
    /// The fuzzer found degenerate play (failing, ending early, idling) paid at least as much
    /// as succeeding.
    RewardHacking,
    /// A class this version does not know.
    Other(String),
}

impl FailureKind {
    /// The classes that are not the sandbox's, each with its name.
    const OWN: [(FailureKind, &'static str); 10] = [
        (FailureKind::Grammar, "grammar"),
        (FailureKind::NoCode, "no_code"),
        (FailureKind::Llm, "llm"),
        (FailureKind::Prompt, "prompt"),
        (FailureKind::Host, "host"),
        (FailureKind::Check, "check"),
        (FailureKind::Training, "training"),
        (FailureKind::Nondeterminism, "nondeterminism"),
        (FailureKind::StateLeak, "state_leak"),
        (FailureKind::RewardHacking, "reward_hacking"),
    ];

    /// The class of a sandbox failure.
    pub fn of(e: &dycot_engine::RewardError) -> Self {
        FailureKind::Sandbox(e.kind())
    }

    /// The class named `name` ([`FailureKind::Other`] for a name this version does not know).
    pub fn parse(name: &str) -> Self {
        if let Some(k) = ErrorKind::parse(name) {
            return FailureKind::Sandbox(k);
        }
        Self::OWN.into_iter().find(|(_, n)| *n == name).map_or_else(|| FailureKind::Other(name.to_string()), |(k, _)| k)
    }

    /// The snake-case name, as persisted and shown.
    pub fn as_str(&self) -> &str {
        match self {
            FailureKind::Sandbox(k) => k.as_str(),
            FailureKind::Other(s) => s,
            own => Self::OWN.iter().find(|(k, _)| k == own).map_or("other", |(_, n)| n),
        }
    }
}

impl Serialize for FailureKind {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(self.as_str())
    }
}

impl<'de> Deserialize<'de> for FailureKind {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let name = String::deserialize(d)?;
        Ok(FailureKind::parse(&name))
    }
}

impl std::fmt::Display for FailureKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// What became of a candidate.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Status {
    /// Trained to the end.
    Trained,
    /// Its reward failed during training.
    TrapInTraining,
    /// Usable, not (yet) trained.
    Untrained,
    /// Never usable; the last attempt's failure class (`None`: it recorded none).
    Failed(Option<FailureKind>),
}

impl std::fmt::Display for Status {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Status::Trained => f.write_str("trained"),
            Status::TrapInTraining => f.write_str("trap_in_training"),
            Status::Untrained => f.write_str("untrained"),
            Status::Failed(kind) => write!(f, "failed:{}", kind.as_ref().map_or("unknown", |k| k.as_str())),
        }
    }
}

/// One try at a candidate's code.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Attempt {
    /// The stage and model that wrote it.
    pub by: Author,
    /// The model's raw answer.
    pub answer: String,
    /// The snippet it gave (empty when none could be read).
    pub source: String,
    /// The failure class.
    pub error_kind: Option<FailureKind>,
    /// The failure, as the Repair stage saw it.
    pub error: Option<String>,
}

impl Attempt {
    /// An answer that gave `source` (checks not run yet).
    pub fn answered(by: Author, answer: String, source: String) -> Self {
        Attempt { by, answer, source, error_kind: None, error: None }
    }

    /// An attempt that failed with class `kind` before giving usable code.
    pub fn failed(by: Author, answer: String, kind: FailureKind, error: String) -> Self {
        Attempt { by, answer, source: String::new(), error_kind: Some(kind), error: Some(error) }
    }
}

/// Training results of one candidate.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TrainOutcome {
    /// Mean fitness of the saved policy: on the held-out test episodes where
    /// `ppo.test_episodes` asks for them ([`TrainOutcome::test`]), else at its checkpoint
    /// (the last one, or the best with `ppo.keep_best`); NaN for a training that could not
    /// run (written as `null`).
    #[serde(deserialize_with = "dycot_ppo::logger::null_is_nan")]
    pub fitness: f64,
    /// Its std.
    pub fitness_std: f64,
    /// Success rate of the same episodes.
    pub success_rate: f64,
    /// Best checkpoint fitness (NaN, written as `null`, where there was none).
    #[serde(deserialize_with = "dycot_ppo::logger::null_is_nan")]
    pub best_fitness: f64,
    /// First step whose evaluation met the success threshold.
    pub steps_to_threshold: Option<u64>,
    /// Steps trained.
    pub steps: u64,
    /// Wall seconds.
    pub wall_seconds: f64,
    /// The learning curve.
    pub curve: Vec<EvalPoint>,
    /// A reward failure that stopped training.
    pub error: Option<TrainError>,
    /// Fitness normalised per env: 0 = random policy, 1 = the success threshold.
    pub score: f64,
    /// Why earlier attempts of this training failed (cluster jobs that failed, were stopped,
    /// or sent a result the host refused).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub failed_attempts: Vec<String>,
    /// The PPO seed the training ran with (`None` in states written before it was recorded).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub seed: Option<u64>,
    /// Training steps of the saved policy, where `ppo.keep_best` kept an earlier checkpoint.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub policy_steps: Option<u64>,
    /// The saved policy on the held-out test episodes (`ppo.test_episodes`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub test: Option<dycot_ppo::HeldOut>,
}

/// Why a candidate's training stopped early.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct TrainError {
    /// Environment steps trained when it happened (0: training could not start).
    pub step: u64,
    /// The failure class: a reward error's ([`FailureKind::Sandbox`]: `trap`, …) or
    /// [`FailureKind::Training`].
    pub kind: FailureKind,
    /// What happened.
    pub message: String,
}

impl<'de> Deserialize<'de> for TrainError {
    /// Reads `{"step", "kind", "message"}`, and the `[step, kind, message]` of older runs.
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        #[derive(Deserialize)]
        #[serde(deny_unknown_fields)]
        struct Named {
            step: u64,
            kind: FailureKind,
            message: String,
        }
        #[derive(Deserialize)]
        #[serde(untagged)]
        enum Form {
            Named(Named),
            Positional(u64, FailureKind, String),
        }
        Ok(match Form::deserialize(d)? {
            Form::Named(Named { step, kind, message }) | Form::Positional(step, kind, message) => {
                TrainError { step, kind, message }
            }
        })
    }
}

impl From<&dycot_ppo::TrainFailure> for TrainError {
    fn from(f: &dycot_ppo::TrainFailure) -> Self {
        TrainError { step: f.step, kind: FailureKind::of(&f.error), message: f.error.to_string() }
    }
}

impl std::fmt::Display for TrainError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "stopped at step {} ({}): {}", self.step, self.kind, self.message)
    }
}

/// One candidate reward of an iteration.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Candidate {
    /// Iteration.
    pub iteration: u32,
    /// Index within the iteration.
    pub index: u32,
    /// Where its code came from.
    pub origin: Origin,
    /// How it was generated.
    pub mode: Mode,
    /// The language of its code (runs written before languages were recorded are Rust).
    #[serde(default)]
    pub lang: dycot_engine::Lang,
    /// The model that wrote it.
    pub model: String,
    /// Sampling temperature.
    pub temperature: f64,
    /// Structured mode: the component expressions of the final attempt.
    pub lines: Option<Vec<Line>>,
    /// Every attempt, in order (the last one is final).
    pub attempts: Vec<Attempt>,
    /// The usable snippet, if any attempt passed the checks.
    pub snippet: Option<String>,
    /// Module hash of the usable snippet.
    pub wasm_hash: Option<String>,
    /// Its component names.
    pub components: Vec<String>,
    /// Training results, when it was trained.
    pub train: Option<TrainOutcome>,
    /// What the fuzzer found in its attempts, in order.
    #[serde(default)]
    pub fuzz: Vec<FuzzNote>,
    /// The host's sign search reversed intents in the usable snippet (`search.sign_search`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub signs: Option<SignFlip>,
}

/// One fuzzer finding on a candidate's attempt that passed the smoke check.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FuzzNote {
    /// Index of the attempt in [`Candidate::attempts`].
    pub attempt: usize,
    /// The finding's kind (`trap`, `invalid_output`, `nondeterminism`, `state_leak`,
    /// `reward_hacking`).
    pub kind: String,
    /// Its class (`panic`, `nan`, `degenerate_play`, ...).
    pub class: String,
    /// What the Repair or Analysis stage was told.
    pub detail: String,
    /// Whether it kept the attempt from training (it went to Repair instead).
    pub blocked: bool,
}

impl Candidate {
    /// A candidate with no attempt yet.
    pub fn new(iteration: u32, index: u32, origin: Origin, mode: Mode, model: &str, temperature: f64) -> Self {
        Candidate {
            iteration,
            index,
            origin,
            mode,
            lang: dycot_engine::Lang::Rust,
            model: model.into(),
            temperature,
            lines: None,
            attempts: Vec::new(),
            snippet: None,
            wasm_hash: None,
            components: Vec::new(),
            train: None,
            fuzz: Vec::new(),
            signs: None,
        }
    }

    /// Records that `source` passed the sandbox checks as module `hash` with `components`.
    pub(crate) fn accept(&mut self, source: String, (hash, components): (String, Vec<String>)) {
        self.snippet = Some(source);
        self.wasm_hash = Some(hash);
        self.components = components;
    }

    /// Passed the sandbox checks (possibly after repair).
    pub fn usable(&self) -> bool {
        self.snippet.is_some()
    }

    /// Needed at least one repair.
    pub fn repaired(&self) -> bool {
        self.attempts.iter().any(|a| a.by.stage == Stage::Repair)
    }

    /// What became of it.
    pub fn status(&self) -> Status {
        match (&self.train, self.usable()) {
            (Some(t), _) if t.error.is_some() => Status::TrapInTraining,
            (Some(_), _) => Status::Trained,
            (None, true) => Status::Untrained,
            (None, false) => Status::Failed(self.attempts.last().and_then(|a| a.error_kind.clone())),
        }
    }

    /// The trained fitness, if any.
    pub fn fitness(&self) -> Option<f64> {
        self.train.as_ref().map(|t| t.fitness)
    }
}

/// What the Analysis stage returned.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct AnalysisOut {
    /// The model.
    pub model: String,
    /// Its answer (reasoning and code, or JSON).
    pub text: String,
    /// Structured mode: the revised plan.
    pub plan: Option<Plan>,
    /// The improved reward's snippet (free-form: its code block; structured: the best
    /// candidate's kept formulas under the revised plan).
    pub improved: Option<String>,
    /// Structured mode: the improved reward's formulas.
    pub improved_lines: Option<Vec<Line>>,
    /// Why no usable answer came back.
    pub error: Option<String>,
}

/// One finished iteration.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Iteration {
    /// k.
    pub k: u32,
    /// The mode of the Code stage.
    pub mode: Mode,
    /// `T_k`.
    pub temperature: f64,
    /// Model chosen per stage.
    pub models: BTreeMap<Stage, String>,
    /// The plan the Code stage worked from (structured).
    pub plan: Option<Plan>,
    /// The analysis text the Code stage worked from (Think answer or previous Analysis).
    pub analysis_content: Option<String>,
    /// Candidates.
    pub candidates: Vec<Candidate>,
    /// KDE entropy of the candidates' normalised fitness (H_k).
    pub entropy: f64,
    /// Confidence 1/CV of the same values (C_k); infinite (`null` in JSON) without spread.
    #[serde(deserialize_with = "crate::controllers::null_is_infinite")]
    pub confidence: f64,
    /// Best normalised fitness (R_k).
    pub best_score: Option<f64>,
    /// Index of the best candidate.
    pub best: Option<u32>,
    /// The Analysis stage's answer (absent on the last iteration and for other methods).
    pub analysis: Option<AnalysisOut>,
    /// A person's note for the Analysis ([`crate::human`]), cleaned and bounded.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub feedback: Option<String>,
    /// Seconds the iteration took.
    pub seconds: f64,
}

impl Iteration {
    /// The best candidate.
    pub fn best_candidate(&self) -> Option<&Candidate> {
        self.best.and_then(|b| self.candidates.get(b as usize))
    }
}

/// Everything the search knows, persisted after each iteration (`state.json`).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct State {
    /// Env id (`gym:<id>` for a gymnasium env).
    pub env: String,
    /// SHA-256 of a gymnasium env's descriptor (the run directory's `env.json`): a resume
    /// refuses another.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub descriptor_sha256: Option<String>,
    /// The method.
    pub method: Method,
    /// Backend name.
    pub backend: String,
    /// Mean fitness of a random policy on the evaluation seeds (the normalisation's 0).
    pub random_fitness: f64,
    /// Finished iterations.
    pub iterations: Vec<Iteration>,
    /// Algorithm 2 state.
    pub temperature: TemperatureController,
    /// Algorithm 1 state.
    pub selector: ModelSelector,
    /// All iterations done.
    pub finished: bool,
}

impl State {
    /// Checks what a resumed search indexes with: iteration numbers, candidate indices and
    /// best-candidate indices must match their positions, and the restored temperature
    /// controller's settings must be usable. `file` names `state.json` in the error.
    pub fn validate(&self, file: &Path) -> Result<(), RunError> {
        let here = || format!("{} (fix or delete it to redo the run's iterations)", file.display());
        if let Err(e) = self.temperature.config().validate() {
            return Err(RunError::State(format!("{}: temperature settings: {e}", here())));
        }
        for (p, it) in self.iterations.iter().enumerate() {
            if it.k as usize != p {
                return Err(RunError::State(format!("{}: iteration {p} says it is iteration {}", here(), it.k)));
            }
            validate_candidates(&it.candidates, it.k).map_err(|e| RunError::State(format!("{}: {e}", here())))?;
            for c in &it.candidates {
                let Some(t) = &c.train else { continue };
                // The search ranks by these: a held-out mean no test could give would win.
                if t.policy_steps.is_some_and(|s| s > t.steps) || t.test.as_ref().is_some_and(|h| !h.is_plausible()) {
                    return Err(RunError::State(format!(
                        "{}: iteration {p}, candidate {}: its training record holds impossible values (a kept policy past the last step, or held-out test figures no test gives)",
                        here(),
                        c.index
                    )));
                }
            }
            if let Some(b) = it.best {
                if b as usize >= it.candidates.len() {
                    return Err(RunError::State(format!(
                        "{}: iteration {p}: best candidate {b} does not exist ({} candidates)",
                        here(),
                        it.candidates.len()
                    )));
                }
            }
        }
        Ok(())
    }

    /// The best candidate of the whole run.
    pub fn best(&self) -> Option<&Candidate> {
        self.iterations
            .iter()
            .flat_map(|it| it.candidates.iter())
            .filter(|c| c.train.as_ref().is_some_and(|t| t.error.is_none()))
            .max_by(|a, b| a.fitness().partial_cmp(&b.fitness()).unwrap_or(std::cmp::Ordering::Equal))
    }
}

/// Candidate `j` of iteration `k` must sit at position `j`: the search indexes with it.
pub(crate) fn validate_candidates(candidates: &[Candidate], k: u32) -> Result<(), RunError> {
    for (p, c) in candidates.iter().enumerate() {
        if c.index as usize != p || c.iteration != k {
            return Err(RunError::State(format!(
                "candidate at position {p} says it is candidate {} of iteration {} (expected candidate {p} of iteration {k}; {} candidates)",
                c.index,
                c.iteration,
                candidates.len()
            )));
        }
    }
    Ok(())
}

/// `iter-KK/candidates.json`: the iteration's candidates as generated (before training), with
/// the plan and models they came from, so that a resumed run does not ask for them again.
#[derive(Debug, Clone, Serialize)]
pub struct CodeCheckpoint {
    /// Model chosen per stage so far.
    pub models: BTreeMap<Stage, String>,
    /// The plan the Code stage worked from.
    pub plan: Option<Plan>,
    /// The analysis text the Code stage worked from.
    pub analysis_content: Option<String>,
    /// The candidates, checked and repaired.
    pub candidates: Vec<Candidate>,
}

impl<'de> Deserialize<'de> for CodeCheckpoint {
    /// Reads the named form, and the positional `[models, plan, analysis, candidates]` array
    /// that earlier run directories hold.
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        #[derive(Deserialize)]
        struct Named {
            models: BTreeMap<Stage, String>,
            plan: Option<Plan>,
            analysis_content: Option<String>,
            candidates: Vec<Candidate>,
        }
        #[derive(Deserialize)]
        #[serde(untagged)]
        enum Stored {
            Named(Named),
            Positional(BTreeMap<Stage, String>, Option<Plan>, Option<String>, Vec<Candidate>),
        }
        match Stored::deserialize(d)? {
            Stored::Named(n) => Ok(CodeCheckpoint {
                models: n.models,
                plan: n.plan,
                analysis_content: n.analysis_content,
                candidates: n.candidates,
            }),
            Stored::Positional(models, plan, analysis_content, candidates) => {
                Ok(CodeCheckpoint { models, plan, analysis_content, candidates })
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn train_errors_read_in_the_named_and_the_older_positional_form() {
        let e = TrainError {
            step: 61,
            kind: FailureKind::Sandbox(dycot_engine::ErrorKind::Trap),
            message: "panicked".into(),
        };
        let named = serde_json::to_string(&e).unwrap();
        assert_eq!(named, r#"{"step":61,"kind":"trap","message":"panicked"}"#);
        assert_eq!(serde_json::from_str::<TrainError>(&named).unwrap(), e);
        assert_eq!(serde_json::from_str::<TrainError>(r#"[61, "trap", "panicked"]"#).unwrap(), e);
        assert!(serde_json::from_str::<TrainError>(r#"{"step": 1, "kind": "trap"}"#).is_err());
        assert!(serde_json::from_str::<TrainError>(r#"[1, "trap"]"#).is_err());
    }

    #[test]
    fn failure_kinds_are_the_sandbox_kinds_and_unknown_ones_survive() {
        use dycot_engine::{RewardError, TrapKind};
        let trap = RewardError::Trap { trap: TrapKind::Panic, detail: String::new(), line: None };
        assert_eq!(FailureKind::of(&trap), FailureKind::Sandbox(dycot_engine::ErrorKind::Trap));
        assert_eq!(
            FailureKind::of(&RewardError::Descriptor { detail: String::new() }),
            FailureKind::Sandbox(dycot_engine::ErrorKind::Descriptor)
        );
        for k in [
            FailureKind::Sandbox(dycot_engine::ErrorKind::CompilerLimit),
            FailureKind::NoCode,
            FailureKind::Sandbox(dycot_engine::ErrorKind::InvalidOutput),
            FailureKind::Other("future".into()),
        ] {
            let json = serde_json::to_string(&k).unwrap();
            assert_eq!(json, format!("\"{}\"", k.as_str()));
            assert_eq!(serde_json::from_str::<FailureKind>(&json).unwrap(), k);
        }
        assert_eq!(Status::Failed(Some(FailureKind::Grammar)).to_string(), "failed:grammar");
        assert_eq!(Status::Failed(None).to_string(), "failed:unknown");
    }

    #[test]
    fn fitness_is_normalised_between_random_and_the_threshold() {
        let d = dycot_envs::descriptor("cartpole").unwrap();
        assert_eq!(normalise(d, 25.0, 25.0), 0.0);
        assert_eq!(normalise(d, 25.0, 475.0), 1.0);
        assert!((normalise(d, 25.0, 500.0) - 475.0 / 450.0).abs() < 1e-12);
        assert!((normalise(d, 25.0, 250.0) - 225.0 / 450.0).abs() < 1e-12);
        assert!((normalise(d, 25.0, 3.0) + 22.0 / 450.0).abs() < 1e-12);
    }
}
