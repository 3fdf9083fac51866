//! What crosses the network between the host and a worker: the job's files going out
//! ([`JobSpec`] beside the compiled module: a training or a fuzz pass), the worker's result
//! lines coming back in its logs ([`Line`]). The host reads those lines as untrusted input ([`read_logs`]): every line is
//! bounded, parsed into typed values, checked for sense (finite numbers, steps within the
//! budget, its own job id) and never echoed raw.

use base64::Engine as _;
use serde::{Deserialize, Serialize};

use crate::fuzz::{Finding, FindingKind, Input};
use crate::run::TrainError;
use dycot_engine::transition::Transition;
use dycot_engine::Lang;
use dycot_envs::EnvDescriptor;
use dycot_ppo::{EvalPoint, HeldOut, PpoConfig, TrainReport, UpdateLog};

/// The job description's name in the job's working dir.
pub const JOB_FILE: &str = "job.json";
/// The compiled reward module's name in the job's working dir.
pub const MODULE_FILE: &str = "reward.wasm";
/// What starts a result line in a job's logs; other lines are Ray's or the worker's messages.
pub const LINE_PREFIX: &str = "dycot-job ";
/// The version of this format; a worker refuses any other.
pub const FORMAT: u32 = 1;
/// The longest final result line the host reads, bytes (a policy checkpoint in base64
/// included).
pub const MAX_LINE_BYTES: usize = 32 << 20;
/// The longest evaluation or refusal line, bytes.
const MAX_SMALL_LINE_BYTES: usize = 64 << 10;
/// The longest fuzz result line, bytes (10 000 of Ant's transitions fit).
const MAX_FUZZ_LINE_BYTES: usize = 32 << 20;
/// The most findings one fuzz pass reports.
const MAX_FINDINGS: usize = 16;
/// The most transitions of one finding's input.
const MAX_FINDING_TRANSITIONS: usize = 10_000;
/// The most evaluation points one training reports.
const MAX_POINTS: usize = 100_000;
/// The longest error message a worker reports, characters.
const MAX_MESSAGE_CHARS: usize = 4096;

/// One training, as a worker receives it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct JobSpec {
    /// [`FORMAT`].
    pub format: u32,
    /// The job's Ray submission id; every result line names it.
    pub job: String,
    /// Env id (one of the built-in envs).
    pub env: String,
    /// The reward.
    pub reward: RewardSpec,
    /// What to do with it.
    pub task: Task,
}

/// What a job does with its reward.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", deny_unknown_fields)]
pub enum Task {
    /// Train PPO on it.
    Train {
        /// PPO settings, budget (`total_timesteps`) and seed included.
        ppo: PpoConfig,
    },
    /// Fuzz it (`dycot fuzz`, stopping at the first finding).
    Fuzz(FuzzTask),
}

/// A fuzz pass of a candidate's module.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FuzzTask {
    /// Seconds to fuzz.
    pub seconds: f64,
    /// Seed.
    pub seed: u64,
    /// The snippet's language.
    pub lang: Lang,
    /// Where the snippet sits in the assembled program (for findings' snippet lines).
    pub first_line: u32,
    /// The snippet's line count.
    pub lines: u32,
    /// Whether the snippet keeps per-env state.
    pub has_state: bool,
    /// The least trajectory alignment (Kendall τ-b in [−1, 1]) below which the reward is
    /// `misaligned` ([`crate::fuzz::ALIGNMENT_FLOOR`] when left out).
    #[serde(default = "default_floor")]
    pub alignment_floor: f64,
}

fn default_floor() -> f64 {
    crate::fuzz::ALIGNMENT_FLOOR
}

/// A finding as it crosses the network: its input as a plain list (no untagged enum, which
/// would buffer hostile input before checking it).
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RemoteFinding {
    kind: FindingKind,
    class: String,
    detail: String,
    line: Option<u32>,
    /// The reproducer's transitions; empty: none (reward hacking).
    transitions: Vec<Transition>,
    /// Whether they are an episode prefix rather than one transition.
    episode: bool,
    shrunk: bool,
    after_executions: u64,
    after_seconds: f64,
}

impl RemoteFinding {
    /// A finding as a worker sends it.
    pub fn of(f: &Finding) -> RemoteFinding {
        let (transitions, episode) = match &f.input {
            None => (Vec::new(), false),
            Some(Input::One(t)) => (vec![t.clone()], false),
            Some(Input::Episode(ts)) => (ts.clone(), true),
        };
        RemoteFinding {
            kind: f.kind,
            class: f.class.clone(),
            detail: f.detail.clone(),
            line: f.line,
            transitions,
            episode,
            shrunk: f.shrunk,
            after_executions: f.after_executions,
            after_seconds: f.after_seconds,
        }
    }

    /// The finding, once it is one for env `d` and a snippet of `lines` lines.
    fn into_finding(self, d: &EnvDescriptor, lines: u32) -> Result<Finding, String> {
        let bad = |what: &str| Err(format!("a finding's {what} is out of its bounds"));
        if self.class.chars().count() > 64 || self.detail.chars().count() > MAX_MESSAGE_CHARS {
            return bad("text");
        }
        if self.line.is_some_and(|l| l == 0 || l > lines) {
            return bad("line");
        }
        if self.transitions.len() > MAX_FINDING_TRANSITIONS || (!self.episode && self.transitions.len() > 1) {
            return bad("input");
        }
        if self.transitions.iter().any(|t| t.fits(d).is_err()) {
            return bad("input");
        }
        if !finite_nonneg(self.after_seconds) {
            return bad("time");
        }
        let mut transitions = self.transitions;
        let input = match (self.episode, transitions.pop()) {
            (_, None) => None,
            (false, Some(t)) => Some(Input::One(t)),
            (true, Some(t)) => {
                transitions.push(t);
                Some(Input::Episode(transitions))
            }
        };
        let shown = |s: &str| dycot_interface::text::escape_controls(s, false);
        Ok(Finding {
            kind: self.kind,
            class: shown(&self.class),
            detail: shown(&self.detail),
            line: self.line,
            input,
            shrunk: self.shrunk,
            after_executions: self.after_executions,
            after_seconds: self.after_seconds,
        })
    }
}

/// The reward a job trains on.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum RewardSpec {
    /// The env's built-in reward.
    Builtin,
    /// The module in [`MODULE_FILE`].
    Module {
        /// Hex SHA-256 of the module's bytes.
        sha256: String,
        /// The component names the module must declare.
        components: Vec<String>,
    },
}

/// What a training reports at its end: the part of [`TrainReport`] a candidate records.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainSummary {
    /// Evaluation checkpoints, in order.
    pub curve: Vec<EvalPoint>,
    /// Environment steps taken.
    pub steps: u64,
    /// Wall-clock seconds of the training.
    pub wall_seconds: f64,
    /// First step whose evaluation met the success threshold.
    pub steps_to_threshold: Option<u64>,
    /// The reward failure that stopped training early.
    pub error: Option<TrainError>,
    /// The logger's record of each PPO update, in order: a cluster job sends them with its
    /// result for the run's TensorBoard log (a local training logs them as they happen and
    /// leaves this empty).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub updates: Vec<UpdateLog>,
    /// Training steps of the returned policy (an earlier checkpoint's with `keep_best`).
    #[serde(default)]
    pub policy_steps: u64,
    /// The returned policy on the held-out test episodes (`ppo.test_episodes`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub test: Option<HeldOut>,
}

/// Most update records a result may carry (a million steps in 2048-step rollouts are 489).
pub const MAX_UPDATES: usize = 1 << 16;

impl TrainSummary {
    /// The summary of a finished training.
    pub fn of(report: &TrainReport) -> TrainSummary {
        TrainSummary {
            curve: report.curve.clone(),
            steps: report.steps,
            wall_seconds: report.wall_seconds,
            steps_to_threshold: report.steps_to_threshold,
            error: report.error.as_ref().map(TrainError::from),
            updates: Vec::new(),
            policy_steps: report.policy_steps,
            test: report.test.clone(),
        }
    }

    /// Checks a summary that came from elsewhere against the job's budget.
    fn check(&self, total: u64) -> Result<(), String> {
        if self.curve.len() > MAX_POINTS {
            return Err(format!("{} evaluation points (at most {MAX_POINTS})", self.curve.len()));
        }
        let mut last = 0;
        for p in &self.curve {
            check_point(p, total)?;
            if p.steps < last {
                return Err("evaluation points are out of order".into());
            }
            last = p.steps;
        }
        if self.steps > total.saturating_mul(2) || !finite_nonneg(self.wall_seconds) {
            return Err(format!("impossible totals ({} steps of a budget of {total})", self.steps));
        }
        if self.policy_steps > self.steps {
            return Err("the returned policy's step is past the last step".into());
        }
        if self.test.as_ref().is_some_and(|t| !t.is_plausible()) {
            return Err("the held-out test holds impossible values".into());
        }
        if self.steps_to_threshold.is_some_and(|s| s > self.steps) {
            return Err("the threshold step is past the last step".into());
        }
        if let Some(e) = &self.error {
            if e.message.chars().count() > MAX_MESSAGE_CHARS || e.step > self.steps {
                return Err("the error report is over its bounds".into());
            }
        }
        if self.updates.len() > MAX_UPDATES {
            return Err(format!("{} update records (at most {MAX_UPDATES})", self.updates.len()));
        }
        let mut last = 0;
        for (i, u) in self.updates.iter().enumerate() {
            let values = [u.approx_kl, u.clip_fraction, u.entropy_loss, u.policy_gradient_loss, u.value_loss]
                .into_iter()
                .chain([u.loss, u.explained_variance, u.learning_rate, u.clip_range, u.fps])
                .chain(u.ep_rew_mean)
                .chain(u.ep_len_mean);
            // NaN stands for a value JSON could not carry (a diverged loss); infinities come as NaN too.
            let sane = values.into_iter().all(|v| v.is_nan() || v.abs() < 1e30);
            if u.steps < last || u.steps > self.steps || u.n_updates != i as u64 + 1 || !sane {
                return Err(format!("update record {i} is out of order or holds impossible values"));
            }
            last = u.steps;
        }
        Ok(())
    }
}

fn finite_nonneg(x: f64) -> bool {
    x.is_finite() && x >= 0.0
}

fn check_point(p: &EvalPoint, total: u64) -> Result<(), String> {
    let ok = p.steps <= total.saturating_mul(2)
        && p.fitness_mean.is_finite()
        && finite_nonneg(p.fitness_std)
        && (0.0..=1.0).contains(&p.success_rate)
        && p.shaped_return.is_none_or(f64::is_finite)
        && finite_nonneg(p.wall_seconds)
        && p.components.len() <= dycot_engine::scan::MAX_COMPONENTS
        && p.components.iter().all(|(n, v)| v.is_finite() && dycot_engine::scan::valid_component_name(n));
    if ok {
        Ok(())
    } else {
        Err(format!("an evaluation point at step {} holds impossible values", p.steps))
    }
}

/// One result line of a worker, after [`LINE_PREFIX`]: `{"eval": {…}}`, `{"done": {…}}` or
/// `{"refused": {…}}` (externally tagged, so an unknown field fails where it stands, before
/// anything after it is read).
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", deny_unknown_fields)]
pub enum Line {
    /// Steps trained so far, between checkpoints (at most every few seconds).
    Update {
        /// The job's id.
        job: String,
        /// Environment steps so far.
        steps: u64,
    },
    /// An evaluation checkpoint, as it happens.
    Eval {
        /// The job's id.
        job: String,
        /// The checkpoint.
        point: EvalPoint,
    },
    /// The training ended.
    Done {
        /// The job's id.
        job: String,
        /// What it reports.
        summary: TrainSummary,
        /// The trained policy as a safetensors checkpoint, base64.
        policy: Option<String>,
    },
    /// A fuzz pass ended.
    Fuzzed {
        /// The job's id.
        job: String,
        /// What it found (it stops at the first; at most 16 are read).
        findings: Vec<RemoteFinding>,
    },
    /// The worker refused the job (its module did not validate, its spec is not one).
    Refused {
        /// The job's id.
        job: String,
        /// Why.
        error: String,
    },
}

impl Line {
    /// The line as a worker prints it.
    pub fn to_log(&self) -> String {
        format!("{LINE_PREFIX}{}", serde_json::to_string(self).expect("a result line serialises"))
    }
}

/// What the host reads from a job's logs so far.
#[derive(Debug, Clone, Default)]
pub struct Reading {
    /// Steps of the last evaluation checkpoint.
    pub steps: u64,
    /// The final result, once the worker printed it.
    pub done: Option<(TrainSummary, Option<Vec<u8>>)>,
    /// A fuzz pass's findings, once the worker printed them.
    pub fuzzed: Option<Vec<Finding>>,
    /// The worker's refusal, if it refused the job.
    pub refused: Option<String>,
}

/// What a job's results must fit.
#[derive(Debug, Clone, Copy)]
pub struct Expected<'a> {
    /// The job's id.
    pub job: &'a str,
    /// Its env.
    pub env: &'a EnvDescriptor,
    /// A training's budget, steps (0 for a fuzz pass).
    pub steps: u64,
    /// A fuzz pass's snippet line count.
    pub lines: u32,
}

/// Reads the result lines of a job from its logs. `ended`: the job has ended, so its logs are
/// complete; before that, a last line without its newline may still be being written and is
/// left for the next reading. A result line that does not parse, breaks a bound, or names
/// another job makes the whole reading an error: such a worker's result is not used.
pub fn read_logs(logs: &str, want: Expected<'_>, ended: bool) -> Result<Reading, String> {
    let (job, total) = (want.job, want.steps);
    let mut r = Reading::default();
    let logs = match logs.rfind('\n') {
        Some(end) if !ended => &logs[..end],
        None if !ended => "",
        _ => logs,
    };
    for (n, line) in logs.lines().enumerate() {
        let Some(body) = line.strip_prefix(LINE_PREFIX) else { continue };
        let at = |e: String| format!("result line {} of the job's logs: {e}", n + 1);
        let cap = if body.starts_with("{\"done\"") {
            MAX_LINE_BYTES
        } else if body.starts_with("{\"fuzzed\"") {
            MAX_FUZZ_LINE_BYTES
        } else {
            MAX_SMALL_LINE_BYTES
        };
        if body.len() > cap {
            return Err(at(format!("over {cap} bytes")));
        }
        let parsed: Line =
            dycot_interface::untrusted::json("the line", body).map_err(|e| at(format!("not a result line ({e})")))?;
        let claimed = match &parsed {
            Line::Update { job, .. }
            | Line::Eval { job, .. }
            | Line::Done { job, .. }
            | Line::Fuzzed { job, .. }
            | Line::Refused { job, .. } => job,
        };
        if claimed != job {
            return Err(at("it claims to be another job's result".into()));
        }
        if r.done.is_some() || r.fuzzed.is_some() || r.refused.is_some() {
            return Err(at("a result line after the job's final one".into()));
        }
        match parsed {
            Line::Update { steps, .. } => {
                if steps > total.saturating_mul(2) {
                    return Err(at(format!("{steps} steps of a budget of {total}")));
                }
                r.steps = r.steps.max(steps);
            }
            Line::Eval { point, .. } => {
                check_point(&point, total).map_err(at)?;
                r.steps = r.steps.max(point.steps);
            }
            Line::Done { mut summary, policy, .. } => {
                summary.check(total).map_err(at)?;
                if let Some(e) = &mut summary.error {
                    e.message = dycot_interface::text::escape_controls(&e.message, false);
                }
                let policy = policy
                    .map(|b| base64::engine::general_purpose::STANDARD.decode(b))
                    .transpose()
                    .map_err(|_| at("the policy is not base64".into()))?;
                r.steps = summary.steps;
                r.done = Some((summary, policy));
            }
            Line::Fuzzed { findings, .. } => {
                if findings.len() > MAX_FINDINGS {
                    return Err(at(format!("{} findings (at most {MAX_FINDINGS})", findings.len())));
                }
                let found: Result<Vec<Finding>, String> =
                    findings.into_iter().map(|f| f.into_finding(want.env, want.lines)).collect();
                r.fuzzed = Some(found.map_err(at)?);
            }
            Line::Refused { error, .. } => {
                r.refused = Some(dycot_interface::text::escape_controls(
                    &error.chars().take(MAX_MESSAGE_CHARS).collect::<String>(),
                    false,
                ));
            }
        }
    }
    Ok(r)
}

/// Encodes a policy checkpoint for [`Line::Done`].
pub fn encode_policy(bytes: &[u8]) -> String {
    base64::engine::general_purpose::STANDARD.encode(bytes)
}
