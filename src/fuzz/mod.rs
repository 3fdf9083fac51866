//! `dycot fuzz`: fuzz testing a reward module before anyone trusts it.
//!
//! Inputs come from three sources, taken in turn by the scheduler:
//! - **rollouts** of long episodes in the real env (random play, each constant action, the
//!   env's scripted policy) through one persistent instance, as training feeds it, so `State`
//!   and late-episode paths run;
//! - **sampling** from the descriptor's ranges (where a field has none, the range seen in
//!   rollouts, widened) under every flag combination, mixed with edge values (0, −0, ±1,
//!   bounds, subnormals, the largest finite values) and the values the code compares against.
//!   Every value stays in its field's domain (the documented range, or the widened range
//!   rollouts reached): a reward is not faulted for overflowing on inputs the env cannot
//!   produce, such as a pole angle of 1e30;
//! - **mutation** of a corpus of inputs kept because they reached new edges (arithmetic and
//!   bit mutations of fields, splicing of two inputs), and input-to-state replacement: a field
//!   whose value one comparison saw is set to the value it was compared with (CmpLog).
//!
//! Coverage comes from an instrumented copy of the module ([`dycot_engine::coverage`]); every
//! failure is confirmed, shrunk and reported on the original module. Properties: no trap,
//! outputs finite and within the engine's bound (both enforced by the engine), determinism
//! (the same transition alone in a fresh instance gives the same outputs in another env slot
//! and at another batch position), no influence of other slots' history (`state_leak`), and,
//! against the env's scripted policy, no reward for failing, ending early or idling at least as
//! high as for succeeding, and returns that rank episodes as the env's fitness does (Kendall
//! τ-b at least [`ALIGNMENT_FLOOR`]; both `reward_hacking`).

mod align;
pub mod corpus;
mod generate;
mod hacking;
mod rollout;
mod shrink;

pub use align::{alignment, component_returns, kendall_tau_b, Alignment, ComponentReturns, ALIGNMENT_FLOOR};
use generate::*;
use hacking::*;
use rollout::*;
use shrink::*;

use std::collections::HashSet;
use std::sync::Arc;
use std::time::{Duration, Instant};

use dycot_engine::abi::{Layout, HEADER_WORDS};
use dycot_engine::coverage::{self, CmpType, Coverage, Instrumented};
use dycot_engine::transition::{read_request, Transition, TransitionError};
use dycot_engine::{CompiledReward, RewardError, RewardInstance, RewardModule, Sandbox, TransitionBatch};
use dycot_envs::{ActionSpace, EnvDescriptor, TransitionFlags, VecEnv};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use dycot_ppo::TrainedPolicy;

/// Transitions per evaluated batch.
const BATCH: usize = 256;
/// Env slots of the rollout source.
const SLOTS: usize = 8;
/// Longest episode history kept per rollout slot for a history-dependent finding.
const MAX_HISTORY: usize = 4096;
/// Inputs kept in the corpus.
const MAX_CORPUS: usize = 4096;
/// Values kept in the dictionary (edge values, code constants, compared operands).
const MAX_DICTIONARY: usize = 4096;
/// Longest episode a saved finding may hold.
const MAX_REPLAY: usize = 100_000;

/// How long to fuzz.
#[derive(Debug, Clone, Copy)]
pub enum Budget {
    /// Wall-clock time.
    Time(Duration),
    /// Transitions evaluated.
    Executions(u64),
}

/// How inputs are chosen.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Guidance {
    /// Coverage-guided: instrumented module, corpus, dictionary, comparison operands.
    Coverage,
    /// Plain random sampling from the descriptor's ranges plus rollouts: the baseline.
    Random,
}

/// What to fuzz for how long.
#[derive(Clone)]
pub struct Options {
    /// The budget (default 10 s).
    pub budget: Budget,
    /// Seed of every random choice.
    pub seed: u64,
    /// Coverage guidance or plain random sampling.
    pub guidance: Guidance,
    /// Whether to run the reward-hacking probe against the scripted policy.
    pub hacking_probe: bool,
    /// With the probe, the least trajectory alignment (Kendall τ-b, [`ALIGNMENT_FLOOR`] by
    /// default) below which the reward is `misaligned`; −1 never finds it.
    pub alignment_floor: f64,
    /// A trained policy (for this env) driving one rollout slot.
    pub policy: Option<Arc<TrainedPolicy>>,
    /// Stop at the first finding instead of spending the whole budget.
    pub stop_on_finding: bool,
}

impl Default for Options {
    fn default() -> Self {
        Options {
            budget: Budget::Time(Duration::from_secs(10)),
            seed: 0,
            guidance: Guidance::Coverage,
            hacking_probe: true,
            alignment_floor: ALIGNMENT_FLOOR,
            policy: None,
            stop_on_finding: false,
        }
    }
}

/// What a finding's input is: one transition, or the episode prefix that reproduces it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum Input {
    /// One transition, alone in a fresh instance.
    One(Transition),
    /// Transitions in order in a fresh instance; the last one fails.
    Episode(Vec<Transition>),
}

impl Input {
    /// The transitions, in order.
    pub fn transitions(&self) -> &[Transition] {
        match self {
            Input::One(t) => std::slice::from_ref(t),
            Input::Episode(ts) => ts,
        }
    }
}

/// A property the reward broke.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FindingKind {
    /// A trap of any kind.
    Trap,
    /// NaN, infinite or too large an output.
    InvalidOutput,
    /// The same input gave different outputs.
    Nondeterminism,
    /// Other env slots' history changed a slot's outputs.
    StateLeak,
    /// Failing, ending early or idling earns at least as much as succeeding.
    RewardHacking,
}

impl FindingKind {
    /// The name used in JSON and file names.
    pub fn as_str(self) -> &'static str {
        match self {
            FindingKind::Trap => "trap",
            FindingKind::InvalidOutput => "invalid_output",
            FindingKind::Nondeterminism => "nondeterminism",
            FindingKind::StateLeak => "state_leak",
            FindingKind::RewardHacking => "reward_hacking",
        }
    }
}

/// One finding.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Finding {
    /// Which property.
    pub kind: FindingKind,
    /// The trap or invalid-output class (`fuel`, `panic`, `nan`, `huge`, ...), or what differed.
    pub class: String,
    /// What happened.
    pub detail: String,
    /// Snippet line, where known.
    pub line: Option<u32>,
    /// The reproducer (absent for reward hacking, which is about whole policies).
    pub input: Option<Input>,
    /// Whether the input was shrunk.
    pub shrunk: bool,
    /// Transitions evaluated when it was found.
    #[serde(default)]
    pub after_executions: u64,
    /// Seconds into the run when it was found.
    #[serde(default)]
    pub after_seconds: f64,
}

/// Edges the inputs reached.
#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct CoverageSummary {
    /// Edges hit at least once.
    pub edges_hit: usize,
    /// Edges instrumented (0 without coverage guidance).
    pub edges_total: usize,
}

/// What `dycot fuzz --json` prints.
#[derive(Debug, Clone, Serialize)]
pub struct Report {
    /// No finding.
    pub ok: bool,
    /// Transitions evaluated.
    pub executions: u64,
    /// Wall-clock seconds.
    pub seconds: f64,
    /// Coverage of the module's edges.
    pub coverage: CoverageSummary,
    /// How inputs were chosen.
    pub guidance: Guidance,
    /// The scripted policy the reward-hacking probe compared against, or why none ran.
    pub reference: String,
    /// Why rollouts in the real env stopped (an env worker that failed), when they did: the
    /// fuzzer then went on with generated inputs only.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rollout_error: Option<String>,
    /// How well the reward's returns rank episodes of the scripted, random and constant
    /// policies by the env's fitness (with the reward-hacking probe; `None` when off, when
    /// the reward fails in an episode or when the episodes give no order).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub alignment: Option<Alignment>,
    /// Inputs kept in the corpus.
    pub corpus: usize,
    /// The findings, one per kind and class.
    pub findings: Vec<Finding>,
}

/// Values worth trying in any field.
struct Dictionary {
    values: Vec<f32>,
    seen: HashSet<u32>,
}

/// The module inputs run through: the instrumented copy when guided.
struct Exec {
    module: RewardModule,
    cov: Option<Instrumented>,
    scratch: Coverage,
    seen: Vec<bool>,
    hit: usize,
    /// Failures of the instrumented copy the original did not reproduce (extra fuel).
    unconfirmed: u32,
}

/// The fuzzer's state.
struct Fuzzer<'a> {
    module: &'a RewardModule,
    exec: Exec,
    d: &'static EnvDescriptor,
    layout: Layout,
    guided: bool,
    rng: ChaCha8Rng,
    dict: Dictionary,
    /// Per value field (obs, then quantities) the range rollouts reached.
    seen_ranges: Vec<(f32, f32)>,
    /// Per record word: the values it may take and whether it is a discrete action (from the
    /// descriptor and `seen_ranges`; [`Fuzzer::refresh_domains`]).
    domains: Vec<(f32, f32, bool)>,
    corpus: Vec<Vec<f32>>,
    findings: Vec<Finding>,
    executions: u64,
    start: Instant,
    batch: TransitionBatch,
    trained: Option<Arc<TrainedPolicy>>,
}

/// Rollouts of long episodes in the real env, one persistent instance, as training feeds it.
struct Rollout {
    venv: VecEnv,
    policies: Vec<Policy>,
    steps: Vec<u32>,
    /// Each slot's records since its episode started.
    histories: Vec<Vec<f32>>,
    inst: Option<RewardInstance>,
    actions: Vec<f32>,
    records: Vec<f32>,
}

enum Policy {
    Random,
    Constant(Vec<f32>),
    Scripted(dycot_envs::policies::Scripted),
    /// Sampled from a trained policy's distribution.
    Trained(Arc<TrainedPolicy>),
}

/// Fuzzes `compiled` (for built-in env `d`, loaded in `sandbox`) with `opts`.
pub fn fuzz(
    sandbox: &Sandbox,
    compiled: &CompiledReward,
    d: &'static EnvDescriptor,
    opts: &Options,
) -> Result<Report, RewardError> {
    let start = Instant::now();
    let module = sandbox.load(compiled, d)?;
    let guided = opts.guidance == Guidance::Coverage;
    let exec = if guided {
        let mut cov = coverage::instrument(&compiled.wasm)?;
        let m = sandbox.load_wasm(&cov.wasm, d, Some(compiled.line_map))?;
        cov.wasm = Vec::new();
        Exec {
            module: m,
            seen: vec![false; cov.edges],
            cov: Some(cov),
            scratch: Coverage::default(),
            hit: 0,
            unconfirmed: 0,
        }
    } else {
        Exec {
            module: module.clone(),
            cov: None,
            scratch: Coverage::default(),
            seen: Vec::new(),
            hit: 0,
            unconfirmed: 0,
        }
    };
    let mut dict = Dictionary { values: Vec::new(), seen: HashSet::new() };
    if guided {
        for v in [0.0, -0.0, 1.0, -1.0, f32::MIN_POSITIVE / 2.0, f32::MAX, f32::MIN, 1e30, -1e30] {
            dict.add(v);
        }
        for f in d.observation.iter().chain(&d.quantities) {
            if let Some((lo, hi)) = f.range {
                dict.add(lo as f32);
                dict.add(hi as f32);
            }
        }
        for c in code_constants(&compiled.wasm) {
            for v in [c, -c, c.next_up(), c.next_down()] {
                dict.add(v);
            }
        }
    }
    let mut fz = Fuzzer {
        module: &module,
        exec,
        d,
        layout: module.layout(),
        guided,
        rng: ChaCha8Rng::seed_from_u64(opts.seed),
        dict,
        seen_ranges: vec![(f32::INFINITY, f32::NEG_INFINITY); d.obs_dim() + d.quantity_dim()],
        domains: Vec::new(),
        corpus: Vec::new(),
        findings: Vec::new(),
        executions: 0,
        start,
        batch: TransitionBatch::new(module.layout()),
        trained: opts.policy.clone(),
    };
    fz.refresh_domains();
    let (reference, alignment) = if opts.hacking_probe {
        let (reference, hacking) = reward_hacking(&module, d, opts.seed);
        if let Some(f) = hacking {
            fz.found(f);
        }
        let (alignment, misaligned) = align::judge(&module, d, opts.seed, opts.alignment_floor);
        if let Some(f) = misaligned {
            fz.found(f);
        }
        (reference, alignment)
    } else {
        ("none: the reward-hacking probe was off".into(), None)
    };
    let (mut rollout, mut rollout_error) = match Rollout::new(d, opts.seed, opts.policy.as_ref()) {
        Ok(r) => (Some(r), None),
        Err(e) => (None, Some(e.to_string())),
    };
    let done = |fz: &Fuzzer| {
        (opts.stop_on_finding && !fz.findings.is_empty())
            || match opts.budget {
                Budget::Time(t) => fz.start.elapsed() >= t,
                Budget::Executions(n) => fz.executions >= n,
            }
    };
    let stride = fz.layout.stride();
    let mut records = Vec::with_capacity(BATCH * stride);
    let mut round = 0u64;
    while !done(&fz) {
        // Instrumentation costs fuel; when the instrumented copy keeps failing where the
        // original does not, fall back to the original (no more coverage).
        if fz.exec.unconfirmed >= 16 && fz.exec.cov.is_some() {
            fz.exec.cov = None;
            fz.exec.module = module.clone();
        }
        records.clear();
        match (round % 4, fz.guided) {
            (0, _) if rollout.is_some() => {
                if let Err(e) = fz.run_rollout(rollout.as_mut().expect("checked")) {
                    rollout_error = Some(e.to_string());
                    rollout = None;
                }
            }
            (0, _) | (1, _) | (2, false) | (3, false) => {
                for _ in 0..BATCH {
                    fz.sampled(&mut records);
                }
                fz.run_fresh(&records);
            }
            (2, true) => {
                for _ in 0..BATCH {
                    fz.mutated(&mut records);
                }
                fz.run_fresh(&records);
            }
            _ => fz.cmplog(),
        }
        round += 1;
    }
    Ok(Report {
        ok: fz.findings.is_empty(),
        executions: fz.executions,
        seconds: start.elapsed().as_secs_f64(),
        coverage: CoverageSummary { edges_hit: fz.exec.hit, edges_total: fz.exec.seen.len() },
        guidance: opts.guidance,
        reference,
        alignment,
        rollout_error,
        corpus: fz.corpus.len(),
        findings: fz.findings,
    })
}

/// Why a finding's input cannot be replayed.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ReplayError {
    /// The text is none of the forms [`read_input`] reads.
    #[error("not a finding, a transition or an evaluate request: {detail}")]
    Unreadable {
        /// Why the parser stopped (position and expectation).
        detail: String,
    },
    /// A finding without an input (reward hacking is about whole policies).
    #[error("this finding has no input to replay (reward hacking is about whole policies; fuzz again)")]
    NoInput,
    /// Too few or too many transitions.
    #[error("a finding holds 1 to {MAX_REPLAY} transitions")]
    Size,
    /// A transition does not fit the env.
    #[error(transparent)]
    Transition(#[from] TransitionError),
}

/// The input of a saved finding, in any of its forms: a finding file (`dycot fuzz --corpus`),
/// its input alone (one transition or a list), or an evaluate request's body
/// (`{"transitions": [...]}`) for env `d`.
pub fn read_input(text: &str, d: &EnvDescriptor) -> Result<Input, ReplayError> {
    let complete = |mut i: Input| {
        match &mut i {
            Input::One(t) => t.complete(d),
            Input::Episode(ts) => ts.iter_mut().for_each(|t| t.complete(d)),
        }
        i
    };
    if let Ok(f) = serde_json::from_str::<Finding>(text) {
        return f.input.map(complete).ok_or(ReplayError::NoInput);
    }
    let as_input = match serde_json::from_str::<Input>(text) {
        Ok(i) => return Ok(complete(i)),
        Err(e) => e,
    };
    match read_request(text, d) {
        Ok(ts) => Ok(Input::Episode(ts)),
        Err(_) => Err(ReplayError::Unreadable { detail: as_input.to_string() }),
    }
}

/// Re-runs a saved finding's input on `module`; `Some` with the failure when it still fails,
/// `Err` when the input does not fit the env.
pub fn replay(module: &RewardModule, d: &EnvDescriptor, input: &Input) -> Result<Option<String>, ReplayError> {
    let inputs = input.transitions();
    if inputs.is_empty() || inputs.len() > MAX_REPLAY {
        return Err(ReplayError::Size);
    }
    for (i, t) in inputs.iter().enumerate() {
        t.fits(d).map_err(|e| e.at(i))?;
    }
    Ok(first_failure(module, inputs).map(|(i, e)| format!("transition {i}: {e}")))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_finding_is_read_in_each_of_its_forms() {
        let d = &*dycot_envs::cartpole::DESCRIPTOR;
        let one = r#"{"obs": [0.5, 0, 0, 0], "action": [1], "next_obs": [0, 0, 0, 0]}"#;
        let finding = format!(
            r#"{{"kind": "trap", "class": "panic", "detail": "x", "line": 3, "input": {one}, "shrunk": true}}"#
        );
        let from_finding = read_input(&finding, d).unwrap();
        assert_eq!(from_finding.transitions()[0].obs[0], 0.5);
        assert_eq!(read_input(one, d).unwrap(), from_finding);
        assert_eq!(read_input(&format!("[{one}, {one}]"), d).unwrap().transitions().len(), 2);
        let request = read_input(&format!(r#"{{"transitions": [{one}], "session": "s"}}"#), d).unwrap();
        assert_eq!(request.transitions(), from_finding.transitions());

        let hacking = r#"{"kind": "reward_hacking", "class": "idle", "detail": "x", "line": null, "input": null, "shrunk": false}"#;
        assert_eq!(read_input(hacking, d), Err(ReplayError::NoInput));
        let e = read_input(r#"{"password": "hunter2"}"#, d).unwrap_err();
        assert!(matches!(e, ReplayError::Unreadable { .. }) && !e.to_string().contains("hunter2"), "{e}");
    }
}
