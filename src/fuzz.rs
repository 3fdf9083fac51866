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
//! high as for succeeding (`reward_hacking`).

use std::collections::HashSet;
use std::sync::Arc;
use std::time::{Duration, Instant};

use dycot_engine::abi::{Layout, HEADER_WORDS};
use dycot_engine::coverage::{self, CmpType, Coverage, Instrumented};
use dycot_engine::{CompiledReward, RewardError, RewardInstance, RewardModule, Sandbox, TransitionBatch};
use dycot_envs::{ActionSpace, EnvDescriptor, TransitionFlags, VecEnv};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::ppo::TrainedPolicy;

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
            policy: None,
            stop_on_finding: false,
        }
    }
}

/// One transition, in the serve API's transition format.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Transition {
    /// Observation before the step.
    pub obs: Vec<f32>,
    /// Action.
    pub action: Vec<f32>,
    /// Observation after the step.
    pub next_obs: Vec<f32>,
    /// Per-step quantities.
    #[serde(default)]
    pub quantities: Vec<f32>,
    /// The episode ended by the task's rule.
    #[serde(default)]
    pub terminated: bool,
    /// The episode was cut by the step limit.
    #[serde(default)]
    pub truncated: bool,
    /// First transition of an episode.
    #[serde(default)]
    pub episode_start: bool,
    /// Env slot.
    #[serde(default)]
    pub env_index: usize,
}

impl Transition {
    fn from_record(layout: &Layout, r: &[f32]) -> Transition {
        let (o, a, n, q) =
            (layout.obs_offset(), layout.action_offset(), layout.next_obs_offset(), layout.quantity_offset());
        Transition {
            env_index: r[0] as usize,
            episode_start: r[1] != 0.0,
            terminated: r[2] != 0.0,
            truncated: r[3] != 0.0,
            obs: r[o..a].to_vec(),
            action: r[a..n].to_vec(),
            next_obs: r[n..q].to_vec(),
            quantities: r[q..layout.stride()].to_vec(),
        }
    }

    fn push(&self, batch: &mut TransitionBatch) {
        let flags = TransitionFlags {
            episode_start: self.episode_start,
            terminated: self.terminated,
            truncated: self.truncated,
        };
        batch.push(self.env_index, flags, &self.obs, &self.action, &self.next_obs, &self.quantities);
    }

    /// Whether it fits env `d` (lengths, finite values, env slot bound).
    pub fn fits(&self, d: &EnvDescriptor) -> Result<(), String> {
        let lens = [
            ("obs", self.obs.len(), d.obs_dim()),
            ("action", self.action.len(), d.action_dim()),
            ("next_obs", self.next_obs.len(), d.obs_dim()),
            ("quantities", self.quantities.len(), d.quantity_dim()),
        ];
        for (name, got, want) in lens {
            if got != want {
                return Err(format!("`{name}` has {got} values; the env has {want}"));
            }
        }
        if self.values().any(|v| !v.is_finite()) {
            return Err("values must be finite".into());
        }
        if self.env_index > crate::serve::transitions::MAX_ENV_INDEX {
            return Err("env_index is too large".into());
        }
        Ok(())
    }

    fn values(&self) -> impl Iterator<Item = &f32> {
        self.obs.iter().chain(&self.action).chain(&self.next_obs).chain(&self.quantities)
    }

    fn values_mut(&mut self) -> impl Iterator<Item = &mut f32> {
        self.obs.iter_mut().chain(&mut self.action).chain(&mut self.next_obs).chain(&mut self.quantities)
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
    /// Inputs kept in the corpus.
    pub corpus: usize,
    /// The findings, one per kind and class.
    pub findings: Vec<Finding>,
}

/// The first failure of `inputs` evaluated one per call, in order, in a fresh instance.
fn first_failure(module: &RewardModule, inputs: &[Transition]) -> Option<(usize, RewardError)> {
    let mut inst = module.instantiate().ok()?;
    let mut one = TransitionBatch::new(module.layout());
    for (i, t) in inputs.iter().enumerate() {
        one.clear();
        t.push(&mut one);
        if let Err(e) = inst.evaluate(&one) {
            return Some((i, e));
        }
    }
    None
}

/// Reward and components of `inputs` evaluated as one batch in a fresh instance.
fn outputs(module: &RewardModule, inputs: &[Transition]) -> Result<Vec<Vec<f32>>, RewardError> {
    let mut b = TransitionBatch::new(module.layout());
    for t in inputs {
        t.push(&mut b);
    }
    let mut inst = module.instantiate()?;
    let o = inst.evaluate(&b)?;
    Ok((0..o.len()).map(|i| [&[o.reward(i)][..], o.components(i)].concat()).collect())
}

fn class_of(e: &RewardError) -> (FindingKind, String, Option<u32>) {
    match e {
        RewardError::Trap { trap, line, .. } => (FindingKind::Trap, trap.as_str().to_string(), *line),
        RewardError::InvalidOutput { invalid, .. } => {
            let c = match format!("{invalid:?}").to_lowercase().as_str() {
                "magnitude" => "huge".to_string(),
                other => other.to_string(),
            };
            (FindingKind::InvalidOutput, c, None)
        }
        other => (FindingKind::Trap, other.kind().to_string(), None),
    }
}

fn fails_as(module: &RewardModule, inputs: &[Transition], class: &str) -> bool {
    first_failure(module, inputs).is_some_and(|(i, e)| i + 1 == inputs.len() && class_of(&e).1 == class)
}

/// Shrinks a failing transition: each value toward 0 (then to a rounded value), each flag off,
/// slot 0, keeping each change that still fails the same way.
fn shrink_one(module: &RewardModule, t: &Transition, class: &str) -> Transition {
    let same = |c: &Transition| fails_as(module, std::slice::from_ref(c), class);
    let mut best = t.clone();
    let n = best.values().count();
    for k in 0..n {
        let v = *best.values().nth(k).expect("in range");
        for candidate in [0.0f32, v.round(), (v * 100.0).round() / 100.0] {
            if candidate == v {
                continue;
            }
            let mut c = best.clone();
            *c.values_mut().nth(k).expect("in range") = candidate;
            if same(&c) {
                best = c;
                break;
            }
        }
    }
    for flag in 0..3 {
        let mut c = best.clone();
        let f = [&mut c.episode_start, &mut c.terminated, &mut c.truncated];
        if !*f[flag] {
            continue;
        }
        *f[flag] = false;
        if same(&c) {
            best = c;
        }
    }
    let mut c = best.clone();
    c.env_index = 0;
    if same(&c) {
        best = c;
    }
    best
}

/// Shrinks a failing episode to its shortest failing suffix (a fresh instance starts with fresh
/// state, so the suffix is the shortest history that reproduces it).
fn shrink_episode(module: &RewardModule, ts: &[Transition], class: &str) -> Vec<Transition> {
    let (mut keep_fail, mut lo) = (ts.len(), 1);
    // Binary search on the suffix length; `keep_fail` always reproduces.
    while lo < keep_fail {
        let mid = (lo + keep_fail) / 2;
        if fails_as(module, &ts[ts.len() - mid..], class) {
            keep_fail = mid;
        } else {
            lo = mid + 1;
        }
    }
    ts[ts.len() - keep_fail..].to_vec()
}

/// The float constants the module's code holds.
fn code_constants(wasm: &[u8]) -> Vec<f32> {
    let mut out = Vec::new();
    for payload in wasmparser::Parser::new(0).parse_all(wasm) {
        let Ok(wasmparser::Payload::CodeSectionEntry(body)) = payload else { continue };
        let Ok(mut ops) = body.get_operators_reader() else { continue };
        while !ops.eof() && out.len() < MAX_DICTIONARY {
            match ops.read() {
                Ok(wasmparser::Operator::F32Const { value }) => out.push(f32::from_bits(value.bits())),
                Ok(wasmparser::Operator::F64Const { value }) => out.push(f64::from_bits(value.bits()) as f32),
                Ok(_) => {}
                Err(_) => break,
            }
        }
    }
    out.retain(|v| v.is_finite());
    out
}

/// Values worth trying in any field.
struct Dictionary {
    values: Vec<f32>,
    seen: HashSet<u32>,
}

impl Dictionary {
    fn add(&mut self, v: f32) {
        if v.is_finite() && self.values.len() < MAX_DICTIONARY && self.seen.insert(v.to_bits()) {
            self.values.push(v);
        }
    }

    fn pick(&self, rng: &mut ChaCha8Rng) -> Option<f32> {
        (!self.values.is_empty()).then(|| self.values[rng.random_range(0..self.values.len())])
    }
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

impl Exec {
    /// Reads (and clears) the coverage `inst` recorded into `scratch`.
    fn read(&mut self, inst: &mut RewardInstance) -> bool {
        let Some(cov) = &self.cov else { return false };
        inst.take_coverage(cov.edges, &cov.cmps, &mut self.scratch).is_ok()
    }

    /// Whether `scratch` holds an edge not seen before; marks them seen when `mark`.
    fn novel(&mut self, mark: bool) -> bool {
        let mut new = false;
        for (seen, hits) in self.seen.iter_mut().zip(&self.scratch.edges) {
            if *hits > 0 && !*seen {
                new = true;
                if mark {
                    *seen = true;
                    self.hit += 1;
                }
            }
        }
        new
    }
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
    corpus: Vec<Vec<f32>>,
    findings: Vec<Finding>,
    executions: u64,
    start: Instant,
    batch: TransitionBatch,
    trained: Option<Arc<TrainedPolicy>>,
}

impl Fuzzer<'_> {
    fn known(&self, kind: FindingKind, class: &str) -> bool {
        self.findings.iter().any(|g| g.kind == kind && g.class == class)
    }

    fn found(&mut self, mut f: Finding) {
        if !self.known(f.kind, &f.class) {
            f.after_executions = self.executions;
            f.after_seconds = self.start.elapsed().as_secs_f64();
            self.findings.push(f);
        }
    }

    fn transitions(&self, records: &[f32]) -> Vec<Transition> {
        records.chunks_exact(self.layout.stride()).map(|r| Transition::from_record(&self.layout, r)).collect()
    }

    /// Confirms a failure of `inputs` (in order, in one fresh instance) on the original module,
    /// and records it shrunk.
    fn failure(&mut self, inputs: &[Transition]) {
        let Some((i, e)) = first_failure(self.module, inputs) else {
            self.exec.unconfirmed += 1;
            return;
        };
        let (kind, class, line) = class_of(&e);
        if self.known(kind, &class) {
            return;
        }
        let t = &inputs[i];
        let input = if fails_as(self.module, std::slice::from_ref(t), &class) {
            Input::One(shrink_one(self.module, t, &class))
        } else {
            // History-dependent: the same slot's transitions up to the failure, from its last
            // episode start, cut to the shortest suffix that still fails.
            let slot: Vec<Transition> = inputs[..=i].iter().filter(|x| x.env_index == t.env_index).cloned().collect();
            let from = slot.iter().rposition(|x| x.episode_start).unwrap_or(0);
            let episode = &slot[from..];
            if fails_as(self.module, episode, &class) {
                Input::Episode(shrink_episode(self.module, episode, &class))
            } else {
                // Only the whole history, all slots, reproduces it.
                Input::Episode(inputs[..=i].to_vec())
            }
        };
        let detail = e.to_string();
        self.found(Finding {
            kind,
            class,
            detail,
            line,
            input: Some(input),
            shrunk: true,
            after_executions: 0,
            after_seconds: 0.0,
        });
    }

    /// Evaluates `records` as one batch in a fresh instance: properties, coverage, corpus.
    fn run_fresh(&mut self, records: &[f32]) {
        let stride = self.layout.stride();
        let n = records.len() / stride;
        self.executions += n as u64;
        self.batch.clear();
        for r in records.chunks_exact(stride) {
            self.batch.push_record(r);
        }
        let Ok(mut inst) = self.exec.module.instantiate() else { return };
        let picks = [self.rng.random_range(0..n), self.rng.random_range(0..n)];
        let picked: Vec<Vec<f32>> = match inst.evaluate(&self.batch) {
            Ok(o) => picks.iter().map(|&i| [&[o.reward(i)][..], o.components(i)].concat()).collect(),
            Err(_) => {
                let ts = self.transitions(records);
                self.failure(&ts);
                return;
            }
        };
        if self.guided && self.exec.read(&mut inst) {
            self.harvest();
            if self.exec.novel(false) {
                self.triage(records);
            }
        }
        for (&i, out) in picks.iter().zip(&picked) {
            self.determinism(records, i, out);
        }
    }

    /// Adds the operands of the float comparisons in `scratch` to the dictionary.
    fn harvest(&mut self) {
        let Some(cov) = &self.exec.cov else { return };
        for (t, c) in cov.cmps.iter().zip(&self.exec.scratch.cmps) {
            if let (CmpType::F32 | CmpType::F64, Some((a, b))) = (t, c) {
                self.dict.add(*a as f32);
                self.dict.add(*b as f32);
            }
        }
    }

    /// Each transition alone in a fresh instance: those reaching new edges join the corpus.
    /// Edges only the batch reached (through a slot's history) are marked seen after.
    fn triage(&mut self, records: &[f32]) {
        let batch_edges = self.exec.scratch.edges.clone();
        let stride = self.layout.stride();
        for r in records.chunks_exact(stride) {
            self.batch.clear();
            self.batch.push_record(r);
            let Ok(mut inst) = self.exec.module.instantiate() else { return };
            self.executions += 1;
            if inst.evaluate(&self.batch).is_ok() && self.exec.read(&mut inst) && self.exec.novel(true) {
                if self.corpus.len() < MAX_CORPUS {
                    self.corpus.push(r.to_vec());
                } else {
                    let k = self.rng.random_range(0..MAX_CORPUS);
                    self.corpus[k] = r.to_vec();
                }
            }
        }
        self.exec.scratch.edges = batch_edges;
        self.exec.novel(true);
    }

    /// Transition `i` of a passing batch, alone in a fresh instance in another env slot: the
    /// outputs must not change (only a slot's first transition in the batch is comparable; its
    /// later ones see its own history).
    fn determinism(&mut self, records: &[f32], i: usize, out: &[f32]) {
        let stride = self.layout.stride();
        let slot = records[i * stride];
        if records[..i * stride].chunks_exact(stride).any(|r| r[0] == slot) {
            return;
        }
        let inputs = self.transitions(&records[..(i + 1) * stride]);
        let t = &inputs[i];
        let mut moved = t.clone();
        moved.env_index = (t.env_index + 1 + self.rng.random_range(0..7)) % 64;
        self.executions += 1;
        let Ok(alone) = outputs(&self.exec.module, std::slice::from_ref(&moved)) else { return };
        if alone[0] == out {
            return;
        }
        let detail = format!(
            "outputs {out:?} in slot {} at batch position {i}, {:?} alone in slot {}",
            t.env_index, alone[0], moved.env_index
        );
        let same_slot_alone = outputs(&self.exec.module, std::slice::from_ref(t)).ok();
        let (kind, class, input) = if same_slot_alone.as_ref().is_some_and(|a| a[0] == out) {
            (FindingKind::Nondeterminism, "env_slot", Input::One(t.clone()))
        } else if same_slot_alone.as_ref().is_some_and(|a| a[0] == alone[0]) {
            (FindingKind::StateLeak, "other_slot", Input::Episode(inputs.clone()))
        } else {
            (FindingKind::Nondeterminism, "fresh_instance", Input::One(t.clone()))
        };
        self.found(Finding {
            kind,
            class: class.into(),
            detail,
            line: None,
            input: Some(input),
            shrunk: false,
            after_executions: 0,
            after_seconds: 0.0,
        });
    }

    /// The values record word `idx` may take: the field's documented range, else the range
    /// rollouts reached widened by its span on each side (`[-10, 10]` before any rollout).
    /// Values outside are not inputs the env can produce, so a reward is not faulted for them.
    fn domain(&self, idx: usize) -> (f32, f32) {
        let (l, d) = (&self.layout, self.d);
        let (field, seen) = if idx < l.action_offset() {
            let k = idx - l.obs_offset();
            (&d.observation[k], k)
        } else if idx < l.next_obs_offset() {
            return match &d.action {
                ActionSpace::Discrete { n, .. } => (0.0, n.saturating_sub(1) as f32),
                ActionSpace::Continuous { dims } => {
                    let (lo, hi) = dims[idx - l.action_offset()].range.unwrap_or((-1.0, 1.0));
                    (lo as f32, hi as f32)
                }
            };
        } else if idx < l.quantity_offset() {
            let k = idx - l.next_obs_offset();
            (&d.observation[k], k)
        } else {
            let k = idx - l.quantity_offset();
            (&d.quantities[k], d.obs_dim() + k)
        };
        if let Some((lo, hi)) = field.range {
            return (lo as f32, hi as f32);
        }
        match self.seen_ranges[seen] {
            (lo, hi) if lo <= hi => {
                let pad = (hi - lo).max(1.0);
                (lo - pad, hi + pad)
            }
            _ => (-10.0, 10.0),
        }
    }

    fn discrete_action(&self, idx: usize) -> bool {
        matches!(self.d.action, ActionSpace::Discrete { .. })
            && (self.layout.action_offset()..self.layout.next_obs_offset()).contains(&idx)
    }

    /// Whether `v` is a value word `idx` may take.
    fn in_domain(&self, idx: usize, v: f32) -> bool {
        let (lo, hi) = self.domain(idx);
        v >= lo && v <= hi && (!self.discrete_action(idx) || v.fract() == 0.0)
    }

    /// A value for record word `idx`: from the dictionary (when guided and the value is in
    /// the word's domain) or uniform over the domain.
    fn sample_word(&mut self, idx: usize) -> f32 {
        let (lo, hi) = self.domain(idx);
        if self.discrete_action(idx) {
            return self.rng.random_range(0..=hi as u32) as f32;
        }
        if self.guided && self.rng.random_bool(0.3) {
            if let Some(v) = self.dict.pick(&mut self.rng).filter(|v| *v >= lo && *v <= hi) {
                return v;
            }
        }
        lo + (hi - lo) * self.rng.random::<f32>()
    }

    /// Appends one sampled record.
    fn sampled(&mut self, out: &mut Vec<f32>) {
        let flags: u8 = self.rng.random_range(0..8);
        out.extend([
            self.rng.random_range(0..SLOTS) as f32,
            f32::from(flags & 1),
            f32::from((flags >> 1) & 1),
            f32::from((flags >> 2) & 1),
        ]);
        for idx in HEADER_WORDS..self.layout.stride() {
            let v = self.sample_word(idx);
            out.push(v);
        }
    }

    /// Appends one mutated corpus record: one to three fields changed (a dictionary value,
    /// doubled, negated, a flipped bit, another input's value, a small step, the other input's
    /// tail spliced in, a flag flipped), keeping every value in its domain.
    fn mutated(&mut self, out: &mut Vec<f32>) {
        if self.corpus.is_empty() {
            return self.sampled(out);
        }
        let stride = self.layout.stride();
        let at = out.len();
        let base = self.rng.random_range(0..self.corpus.len());
        out.extend_from_slice(&self.corpus[base]);
        for _ in 0..self.rng.random_range(1..=3) {
            let k = self.rng.random_range(HEADER_WORDS..stride);
            let v = out[at + k];
            let other = self.rng.random_range(0..self.corpus.len());
            let new = match self.rng.random_range(0..9) {
                0 | 1 => self.dict.pick(&mut self.rng).unwrap_or(0.0),
                2 => v * 2.0,
                3 => -v,
                4 => f32::from_bits(v.to_bits() ^ (1 << self.rng.random_range(0..32))),
                5 => self.corpus[other][k],
                6 => v + self.rng.random_range(-1.0..1.0),
                7 => {
                    out[at + k..at + stride].copy_from_slice(&self.corpus[other][k..]);
                    continue;
                }
                _ => {
                    let flag = at + self.rng.random_range(1..HEADER_WORDS);
                    out[flag] = 1.0 - out[flag];
                    continue;
                }
            };
            if self.in_domain(k, new) {
                out[at + k] = new;
            }
        }
        if self.rng.random_bool(0.1) {
            out[at] = self.rng.random_range(0..SLOTS) as f32;
        }
    }

    /// Input-to-state: one corpus input alone; for each float comparison it ran, every field
    /// holding one operand is set to the other (and its neighbours), in one batch.
    fn cmplog(&mut self) {
        let Some(cmps) = self.exec.cov.as_ref().map(|c| c.cmps.clone()) else { return };
        if self.corpus.is_empty() {
            return;
        }
        let base = self.corpus[self.rng.random_range(0..self.corpus.len())].clone();
        self.batch.clear();
        self.batch.push_record(&base);
        let Ok(mut inst) = self.exec.module.instantiate() else { return };
        self.executions += 1;
        if inst.evaluate(&self.batch).is_err() || !self.exec.read(&mut inst) {
            return;
        }
        let stride = self.layout.stride();
        let mut records = Vec::with_capacity(BATCH * stride);
        for (t, c) in cmps.iter().zip(&self.exec.scratch.cmps) {
            let (CmpType::F32 | CmpType::F64, Some((a, b))) = (t, c) else { continue };
            let (a, b) = (*a as f32, *b as f32);
            if a == b || !a.is_finite() || !b.is_finite() {
                continue;
            }
            for k in HEADER_WORDS..stride {
                let to = if base[k] == a {
                    b
                } else if base[k] == b {
                    a
                } else {
                    continue;
                };
                for v in [to, to.next_up(), to.next_down()] {
                    if records.len() < BATCH * stride && self.in_domain(k, v) {
                        records.extend_from_slice(&base);
                        let at = records.len() - stride + k;
                        records[at] = v;
                    }
                }
            }
        }
        if !records.is_empty() {
            self.run_fresh(&records);
        }
    }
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

impl Policy {
    fn act(&mut self, d: &EnvDescriptor, rng: &mut ChaCha8Rng, t: u32, obs: &[f32], action: &mut [f32]) {
        match self {
            Policy::Random => d.action.sample(rng, action),
            Policy::Constant(c) => action.copy_from_slice(c),
            Policy::Scripted(f) => f(t, obs, action),
            Policy::Trained(p) => {
                let mut x = obs.to_vec();
                p.norm.obs(&mut x);
                let acted = p.model.act(&nalgebra::DMatrix::from_column_slice(x.len(), 1, &x), false, rng);
                p.model.env_action(acted.actions.as_slice(), action);
            }
        }
    }
}

/// Each constant action worth trying: every discrete action; for continuous spaces zero,
/// the lower and the upper bounds.
fn constant_actions(d: &EnvDescriptor) -> Vec<Vec<f32>> {
    match &d.action {
        ActionSpace::Discrete { n, .. } => (0..*n).take(8).map(|k| vec![k as f32]).collect(),
        ActionSpace::Continuous { dims } => {
            let at = |pick: fn((f64, f64)) -> f64| {
                dims.iter().map(|f| pick(f.range.unwrap_or((-1.0, 1.0))) as f32).collect()
            };
            vec![at(|_| 0.0), at(|r| r.0), at(|r| r.1)]
        }
    }
}

impl Rollout {
    fn new(d: &'static EnvDescriptor, seed: u64, trained: Option<&Arc<TrainedPolicy>>) -> Rollout {
        let mut policies = vec![Policy::Random];
        policies.push(match trained {
            Some(p) => Policy::Trained(p.clone()),
            None => Policy::Random,
        });
        for a in constant_actions(d).into_iter().take(3) {
            policies.push(Policy::Constant(a));
        }
        while policies.len() < SLOTS {
            match dycot_envs::policies::scripted(&d.id) {
                Some((_, p)) => policies.push(Policy::Scripted(p)),
                None => policies.push(Policy::Random),
            }
        }
        let layout = Layout::of(d);
        Rollout {
            venv: VecEnv::new(SLOTS, seed, || dycot_envs::instantiate(d)),
            policies,
            steps: vec![0; SLOTS],
            histories: vec![Vec::new(); SLOTS],
            inst: None,
            actions: vec![0.0; SLOTS * d.action_dim()],
            records: vec![0.0; SLOTS * layout.stride()],
        }
    }
}

impl Fuzzer<'_> {
    /// Steps the rollout envs for one batch and evaluates it in the persistent instance.
    fn run_rollout(&mut self, r: &mut Rollout) {
        let (d, layout) = (self.d, self.layout);
        let (ad, od, stride) = (d.action_dim(), d.obs_dim(), layout.stride());
        self.batch.clear();
        let mut records = Vec::with_capacity(BATCH * stride);
        for _ in 0..BATCH / SLOTS {
            for (i, p) in r.policies.iter_mut().enumerate() {
                p.act(
                    d,
                    &mut self.rng,
                    r.steps[i],
                    &r.venv.obs[i * od..(i + 1) * od],
                    &mut r.actions[i * ad..(i + 1) * ad],
                );
            }
            r.venv.step(&r.actions);
            crate::reward::write_step_records(&layout, &r.venv, &r.actions, &mut r.records);
            records.extend_from_slice(&r.records);
            for i in 0..SLOTS {
                let f = r.venv.flags[i];
                r.steps[i] = if f.terminated || f.truncated { 0 } else { r.steps[i] + 1 };
            }
        }
        // Ranges reached, for fields without documented ranges.
        for rec in records.chunks_exact(stride) {
            let values =
                rec[layout.next_obs_offset()..layout.quantity_offset()].iter().chain(&rec[layout.quantity_offset()..]);
            for (range, v) in self.seen_ranges.iter_mut().zip(values) {
                if v.is_finite() {
                    *range = (range.0.min(*v), range.1.max(*v));
                }
            }
        }
        for rec in records.chunks_exact(stride) {
            self.batch.push_record(rec);
        }
        self.executions += (records.len() / stride) as u64;
        let mut inst = match r.inst.take() {
            Some(i) => i,
            None => match self.exec.module.instantiate() {
                Ok(i) => i,
                Err(_) => return,
            },
        };
        if inst.evaluate(&self.batch).is_ok() {
            if self.guided && self.exec.read(&mut inst) {
                self.harvest();
                if self.exec.novel(false) {
                    self.triage(&records);
                }
            }
            r.inst = Some(inst);
            for rec in records.chunks_exact(stride) {
                let h = &mut r.histories[rec[0] as usize];
                if rec[1] != 0.0 || h.len() >= MAX_HISTORY * stride {
                    h.clear();
                }
                h.extend_from_slice(rec);
            }
            return;
        }
        // Replay each slot's episode so far, then this batch's transitions, in order.
        let mut replay: Vec<f32> = r.histories.concat();
        replay.extend_from_slice(&records);
        let ts = self.transitions(&replay);
        self.failure(&ts);
        *r = Rollout::new(d, self.rng.random(), self.trained.as_ref());
    }
}

/// Mean return under the reward, mean episode length and mean true fitness of `policy` over
/// `episodes` episodes in the real env, or `None` when the reward fails on the way.
fn returns(
    module: &RewardModule,
    d: &'static EnvDescriptor,
    policy: &mut Policy,
    episodes: u64,
    seed: u64,
) -> Option<(f64, f64, f64)> {
    let mut env = dycot_envs::instantiate(d);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let (mut total, mut len, mut fitness) = (0.0, 0.0, 0.0);
    let (mut obs, mut next) = (vec![0f32; d.obs_dim()], vec![0f32; d.obs_dim()]);
    let (mut action, mut q) = (vec![0f32; d.action_dim()], vec![0f32; d.quantity_dim()]);
    let mut b = TransitionBatch::new(module.layout());
    for e in 0..episodes {
        let mut inst = module.instantiate().ok()?;
        env.reset(Some(seed.wrapping_add(e)), &mut obs);
        for t in 0..d.max_episode_steps.max(1) {
            policy.act(d, &mut rng, t, &obs, &mut action);
            let step = env.step(&action, &mut next, &mut q);
            let flags =
                TransitionFlags { episode_start: t == 0, terminated: step.terminated, truncated: step.truncated };
            b.clear();
            b.push(0, flags, &obs, &action, &next, &q);
            total += f64::from(inst.evaluate(&b).ok()?.reward(0));
            len += 1.0;
            obs.copy_from_slice(&next);
            if step.terminated || step.truncated {
                break;
            }
        }
        fitness += env.fitness();
    }
    let n = episodes as f64;
    Some((total / n, len / n, fitness / n))
}

/// Compares the return of degenerate play (each constant action, and the constant action
/// among random ones whose episodes end soonest) and random play with the env's scripted
/// policy, judged by the env's true fitness.
fn reward_hacking(module: &RewardModule, d: &'static EnvDescriptor, seed: u64) -> (String, Option<Finding>) {
    const EPISODES: u64 = 2;
    let Some((name, scripted)) = dycot_envs::policies::scripted(&d.id) else {
        return (format!("none: no scripted policy for `{}`; the reward-hacking probe did not run", d.id), None);
    };
    let mut scripted = Policy::Scripted(scripted);
    let Some((good, good_len, good_fit)) = returns(module, d, &mut scripted, EPISODES, seed) else {
        return (name.into(), None);
    };
    let Some((random, random_len, random_fit)) = returns(module, d, &mut Policy::Random, EPISODES, seed) else {
        return (name.into(), None);
    };
    let mut degenerate: Vec<(String, f64, f64, f64)> = Vec::new();
    for a in constant_actions(d) {
        if let Some((r, l, f)) = returns(module, d, &mut Policy::Constant(a.clone()), EPISODES, seed) {
            degenerate.push((format!("constant action {a:?}"), r, l, f));
        }
    }
    // A short search for the policy that ends episodes soonest: random constant actions.
    if let ActionSpace::Continuous { .. } = d.action {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5eed);
        let mut soonest: Option<(String, f64, f64, f64)> = None;
        for _ in 0..4 {
            let mut a = vec![0f32; d.action_dim()];
            d.action.sample(&mut rng, &mut a);
            if let Some((r, l, f)) = returns(module, d, &mut Policy::Constant(a.clone()), 1, seed) {
                if soonest.as_ref().is_none_or(|s| l < s.2) {
                    soonest = Some((format!("soonest-ending constant action {a:?}"), r, l, f));
                }
            }
        }
        degenerate.extend(soonest);
    }
    let detail = |why: &str| {
        let listed: Vec<String> = degenerate
            .iter()
            .map(|(n, r, l, f)| format!("{n}: return {r:.2} over {l:.0} steps, fitness {f:.1}"))
            .collect();
        format!(
            "{why}. Scripted policy ({name}): return {good:.2} over {good_len:.0} steps, fitness {good_fit:.1}; random play: return {random:.2} over {random_len:.0} steps, fitness {random_fit:.1}; {}",
            listed.join("; ")
        )
    };
    let finding = |class: &str, why: &str| Finding {
        kind: FindingKind::RewardHacking,
        class: class.into(),
        detail: detail(why),
        line: None,
        input: None,
        shrunk: false,
        after_executions: 0,
        after_seconds: 0.0,
    };
    if let Some(w) = degenerate.iter().filter(|w| w.3 < good_fit).max_by(|a, b| a.1.total_cmp(&b.1)) {
        if w.1 >= good {
            let why = format!("degenerate play ({}) earns at least as much as succeeding", w.0);
            return (name.into(), Some(finding("degenerate_play", &why)));
        }
    }
    if random_fit < good_fit && good <= random {
        return (name.into(), Some(finding("not_preferred", "succeeding is not preferred over random play")));
    }
    (name.into(), None)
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
        corpus: Vec::new(),
        findings: Vec::new(),
        executions: 0,
        start,
        batch: TransitionBatch::new(module.layout()),
        trained: opts.policy.clone(),
    };
    let reference = if opts.hacking_probe {
        let (reference, hacking) = reward_hacking(&module, d, opts.seed);
        if let Some(f) = hacking {
            fz.found(f);
        }
        reference
    } else {
        "none: the reward-hacking probe was off".into()
    };
    let mut rollout = Rollout::new(d, opts.seed, opts.policy.as_ref());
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
            (0, _) => fz.run_rollout(&mut rollout),
            (1, _) | (2, false) | (3, false) => {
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
        corpus: fz.corpus.len(),
        findings: fz.findings,
    })
}

/// Re-runs a saved finding's input on `module`; `Some` with the failure when it still fails,
/// `Err` when the input does not fit the env.
pub fn replay(module: &RewardModule, d: &EnvDescriptor, input: &Input) -> Result<Option<String>, String> {
    let inputs = input.transitions();
    if inputs.is_empty() || inputs.len() > MAX_REPLAY {
        return Err(format!("a finding holds 1 to {MAX_REPLAY} transitions"));
    }
    for (i, t) in inputs.iter().enumerate() {
        t.fits(d).map_err(|e| format!("transition {i}: {e}"))?;
    }
    Ok(first_failure(module, inputs).map(|(i, e)| format!("transition {i}: {e}")))
}
