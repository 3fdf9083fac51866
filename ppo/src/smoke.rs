//! The smoke check: is a compiled snippet usable as a reward?
//!
//! Compiles and loads the snippet, runs it on transitions from a random policy in the real
//! env (batched as training would; for an env known only by a descriptor file, on transitions
//! sampled from its documented ranges), then on adversarial inputs generated from the env's
//! descriptor (zeros, range bounds, huge values, NaN observations), and reports each
//! component's statistics, fuel per transition and the first failure. The search, the service
//! and `dycot reward check` all run it; reading input and showing the report to a person is
//! [`crate::check`]'s.

use dycot_engine::{
    CompiledReward, Compiler, Limits, RewardError, RewardInstance, RewardModule, Sandbox, Snippet, TransitionBatch,
};
use dycot_envs::{ActionSpace, EnvDescriptor, Field, TransitionFlags, VecEnv};

use crate::reward::RewardSource;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

/// How much to exercise a snippet.
#[derive(Debug, Clone, Copy)]
pub struct CheckOptions {
    /// Transitions from the random policy.
    pub transitions: usize,
    /// Vectorised envs (= batch size per call).
    pub num_envs: usize,
    /// Seed of envs and policy.
    pub seed: u64,
}

impl Default for CheckOptions {
    fn default() -> Self {
        CheckOptions { transitions: 4096, num_envs: 16, seed: 0 }
    }
}

/// Running min / mean / max of one output.
#[derive(Debug, Clone, Serialize)]
pub struct Stats {
    /// Output name (`reward` or a component).
    pub name: String,
    /// Smallest value.
    pub min: f64,
    /// Mean value.
    pub mean: f64,
    /// Largest value.
    pub max: f64,
    #[serde(skip)]
    sum: f64,
    #[serde(skip)]
    n: u64,
}

impl Stats {
    /// How many values were seen.
    pub fn count(&self) -> u64 {
        self.n
    }

    fn new(name: &str) -> Self {
        Stats { name: name.to_string(), min: f64::INFINITY, max: f64::NEG_INFINITY, mean: 0.0, sum: 0.0, n: 0 }
    }

    fn see(&mut self, v: f32) {
        let v = f64::from(v);
        self.min = self.min.min(v);
        self.max = self.max.max(v);
        self.sum += v;
        self.n += 1;
        self.mean = self.sum / self.n as f64;
    }
}

/// Outcome of one probe set.
#[derive(Debug, Clone, Serialize)]
pub struct ProbeResult {
    /// `random_policy` (`sampled` for an interface without an env), `zeros`, `range_bounds`,
    /// `huge_values`, `nan_observations`.
    pub name: &'static str,
    /// Transitions evaluated.
    pub transitions: usize,
    /// Whether a failure here makes the reward unusable.
    pub required: bool,
    /// The failure, if any.
    pub error: Option<RewardError>,
    /// A robustness finding on an optional probe.
    pub warning: Option<String>,
}

/// Everything `dycot reward check` reports.
#[derive(Debug, Clone, Serialize)]
pub struct CheckReport {
    /// The reward is usable: it compiled, loaded and every required probe passed.
    pub ok: bool,
    /// Env id.
    pub env: String,
    /// Snippet language.
    pub lang: &'static str,
    /// Module hash (cache key), once compiled.
    pub wasm_hash: Option<String>,
    /// The module came from the cache.
    pub cache_hit: bool,
    /// Compile time in seconds (0 on a cache hit).
    pub compile_seconds: f64,
    /// Statistics over the random-policy transitions: the reward, then each component.
    pub outputs: Vec<Stats>,
    /// Mean fuel per transition over the random-policy batches.
    pub fuel_per_transition: Option<f64>,
    /// Each probe's outcome.
    pub probes: Vec<ProbeResult>,
    /// The failure that makes the reward unusable, if any.
    pub error: Option<RewardError>,
    /// Robustness findings that do not make it unusable.
    pub warnings: Vec<String>,
}

/// Checks `snippet` against env `env`.
pub fn check(
    compiler: &Compiler,
    sandbox: &Sandbox,
    snippet: &Snippet,
    env: &EnvDescriptor,
    opts: CheckOptions,
) -> CheckReport {
    check_keeping(compiler, sandbox, snippet, env, opts).0
}

/// [`check`], also returning the loaded module and what it was loaded from when the reward
/// is usable.
pub fn check_keeping(
    compiler: &Compiler,
    sandbox: &Sandbox,
    snippet: &Snippet,
    env: &EnvDescriptor,
    opts: CheckOptions,
) -> (CheckReport, Option<(RewardModule, CompiledReward)>) {
    let mut report = CheckReport {
        ok: false,
        env: env.id.to_string(),
        lang: snippet.lang.as_str(),
        wasm_hash: None,
        cache_hit: false,
        compile_seconds: 0.0,
        outputs: Vec::new(),
        fuel_per_transition: None,
        probes: Vec::new(),
        error: None,
        warnings: Vec::new(),
    };
    let compiled = match compiler.compile(snippet, env) {
        Ok(c) => c,
        Err(e) => {
            report.error = Some(e);
            return (report, None);
        }
    };
    report.wasm_hash = Some(compiled.hash.clone());
    report.cache_hit = compiled.cache_hit;
    report.compile_seconds = compiled.compile_seconds;
    let module = match sandbox.load(&compiled, env) {
        Ok(m) => m,
        Err(e) => {
            report.error = Some(e);
            return (report, None);
        }
    };
    report.outputs =
        std::iter::once("reward").chain(module.components().iter().map(String::as_str)).map(Stats::new).collect();
    let random = random_policy(&module, env, opts, &mut report);
    report.probes.push(random);
    for (name, required, batch) in adversarial(&module, env) {
        report.probes.push(probe(&module, name, required, &batch, &mut report.warnings));
    }
    report.error = report.probes.iter().find(|p| p.required && p.error.is_some()).and_then(|p| p.error.clone());
    report.ok = report.error.is_none();
    let kept = report.ok.then_some((module, compiled));
    (report, kept)
}

impl CheckReport {
    /// The JSON object `dycot reward check --json` prints (the error with its message).
    pub fn to_json(&self) -> serde_json::Value {
        let mut v = serde_json::to_value(self).expect("a report serialises");
        if let Some(e) = &self.error {
            v["error"] = e.to_json();
        }
        v
    }
}

/// Scores the next `n` transitions, calling `visit(i, reward, components)` for each, and
/// returns the fuel the call used.
type Source = Box<dyn FnMut(&mut dyn FnMut(usize, f32, &[f32])) -> Result<Option<u64>, RewardError>>;

/// Transitions of a uniformly random policy in `n` copies of the built-in env, scored as
/// training scores them.
fn rollout(module: &RewardModule, env: &'static EnvDescriptor, n: usize, seed: u64) -> Result<Source, RewardError> {
    let mut rewarder = RewardSource::Module(module.clone()).rewarder()?;
    let mut venv = VecEnv::new(n, seed, || dycot_envs::instantiate(env));
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5eed);
    let ad = env.action_dim();
    let mut actions = vec![0f32; n * ad];
    Ok(Box::new(move |visit| {
        for a in actions.chunks_mut(ad) {
            env.action.sample(&mut rng, a);
        }
        venv.step(&actions).expect("a built-in env steps without failing");
        rewarder.score(&venv, &actions, |i, r, c| visit(i, r, c))?;
        Ok(rewarder.last_fuel())
    }))
}

/// Synthetic transitions for an interface without dynamics (a descriptor file): every value
/// uniform over its documented range (`[-10, 10]` where it has none), actions as random play
/// samples them, and episodes of 64 steps per env slot.
fn sampled(module: &RewardModule, env: &EnvDescriptor, n: usize, seed: u64) -> Result<Source, RewardError> {
    use rand::Rng;
    let env = env.clone();
    let mut inst = module.instantiate()?;
    let mut batch = TransitionBatch::new(module.layout());
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5a3b1e);
    let mut step = 0usize;
    // In f64, then rounded: no range a descriptor holds can make this fail.
    let fill = |fields: &[Field], rng: &mut ChaCha8Rng| -> Vec<f32> {
        fields
            .iter()
            .map(|f| {
                let (lo, hi) = f.range.unwrap_or((-10.0, 10.0));
                (lo + (hi - lo) * rng.random::<f64>()) as f32
            })
            .collect()
    };
    let mut action = vec![0f32; env.action_dim()];
    Ok(Box::new(move |visit| {
        batch.clear();
        for i in 0..n {
            let (obs, next, q) =
                (fill(&env.observation, &mut rng), fill(&env.observation, &mut rng), fill(&env.quantities, &mut rng));
            env.action.sample(&mut rng, &mut action);
            let end = step % 64 == 63;
            let flags = TransitionFlags {
                episode_start: step.is_multiple_of(64),
                terminated: end && i % 2 == 0,
                truncated: end && i % 2 == 1,
            };
            batch.push(i, flags, &obs, &action, &next, &q);
        }
        step += 1;
        let out = inst.evaluate(&batch)?;
        for i in 0..out.len() {
            visit(i, out.reward(i), out.components(i));
        }
        Ok(inst.last_fuel())
    }))
}

fn random_policy(
    module: &RewardModule,
    env: &EnvDescriptor,
    opts: CheckOptions,
    report: &mut CheckReport,
) -> ProbeResult {
    let n = opts.num_envs.max(1);
    let built_in = dycot_envs::built_in(env);
    let name = if built_in.is_some() { "random_policy" } else { "sampled" };
    let mut result = ProbeResult { name, transitions: 0, required: true, error: None, warning: None };
    let source = match built_in {
        Some(b) => rollout(module, b, n, opts.seed),
        None => sampled(module, env, n, opts.seed),
    };
    let mut next = match source {
        Ok(s) => s,
        Err(e) => {
            result.error = Some(e);
            return result;
        }
    };
    let (mut fuel, mut fuel_n) = (0u64, 0usize);
    while result.transitions < opts.transitions {
        let outputs = &mut report.outputs;
        let scored = next(&mut |_, reward, components| {
            outputs[0].see(reward);
            for (s, v) in outputs[1..].iter_mut().zip(components) {
                s.see(*v);
            }
        });
        match scored {
            Ok(used) => {
                if let Some(f) = used {
                    fuel += f;
                    fuel_n += n;
                }
            }
            Err(e) => {
                result.error = Some(e);
                break;
            }
        }
        result.transitions += n;
    }
    report.fuel_per_transition = (fuel_n > 0).then(|| fuel as f64 / fuel_n as f64);
    result
}

/// Probe sets generated from the descriptor: name, whether required, batch.
fn adversarial(module: &RewardModule, env: &EnvDescriptor) -> Vec<(&'static str, bool, TransitionBatch)> {
    let all_flags = [
        TransitionFlags { episode_start: true, terminated: false, truncated: false },
        TransitionFlags { episode_start: false, terminated: false, truncated: false },
        TransitionFlags { episode_start: false, terminated: true, truncated: false },
        TransitionFlags { episode_start: false, terminated: false, truncated: true },
    ];
    let actions: Vec<Vec<f32>> = match &env.action {
        ActionSpace::Discrete { n, .. } => (0..*n).map(|a| vec![a as f32]).collect(),
        ActionSpace::Continuous { dims } => {
            let at = |pick: fn((f64, f64)) -> f64| {
                dims.iter().map(|d| pick(d.range.unwrap_or((-1.0, 1.0))) as f32).collect()
            };
            vec![at(|_| 0.0), at(|r| r.0), at(|r| r.1)]
        }
    };
    let fill = |fields: &[Field], value: &dyn Fn(&Field, usize) -> f32| -> Vec<f32> {
        fields.iter().enumerate().map(|(i, f)| value(f, i)).collect()
    };
    let make = |obs_value: &dyn Fn(&Field, usize) -> f32, q_value: &dyn Fn(&Field, usize) -> f32| {
        let mut b = TransitionBatch::new(module.layout());
        let (obs, q) = (fill(&env.observation, obs_value), fill(&env.quantities, q_value));
        for (k, flags) in all_flags.iter().enumerate() {
            for a in &actions {
                b.push(k % 3, *flags, &obs, a, &obs, &q);
            }
        }
        b
    };
    let low = |f: &Field, _: usize| f.range.map(|r| r.0 as f32).unwrap_or(-10.0);
    let high = |f: &Field, _: usize| f.range.map(|r| r.1 as f32).unwrap_or(10.0);
    let alternate = |f: &Field, i: usize| if i.is_multiple_of(2) { low(f, i) } else { high(f, i) };
    let mut bounds = make(&low, &low);
    for w in [make(&high, &high), make(&alternate, &alternate)] {
        extend(&mut bounds, &w);
    }
    vec![
        ("zeros", true, make(&|_, _| 0.0, &|_, _| 0.0)),
        ("range_bounds", true, bounds),
        ("huge_values", false, make(&|_, i| if i % 2 == 0 { 1e6 } else { -1e6 }, &|_, _| 1e6)),
        ("nan_observations", false, make(&|_, _| f32::NAN, &|_, _| 0.0)),
    ]
}

/// What an optional probe feeds the reward, for the words that explain its warnings.
pub fn probe_feeds(name: &str) -> &'static str {
    match name {
        "huge_values" => "±1e6 in every observation and quantity",
        "nan_observations" => "NaN in every observation",
        _ => "values outside the env's documented ranges",
    }
}

fn extend(into: &mut TransitionBatch, from: &TransitionBatch) {
    let stride = from.words().len() / from.len().max(1);
    for rec in from.words().chunks_exact(stride) {
        into.push_record(rec);
    }
}

/// Runs one probe batch on a fresh instance. Traps fail the probe; invalid outputs fail a
/// required probe and are warnings for an optional one.
fn probe(
    module: &RewardModule,
    name: &'static str,
    required: bool,
    batch: &TransitionBatch,
    warnings: &mut Vec<String>,
) -> ProbeResult {
    let mut result = ProbeResult { name, transitions: batch.len(), required, error: None, warning: None };
    let run = |inst: &mut RewardInstance| inst.evaluate(batch).map(|_| ());
    match module.instantiate().and_then(|mut i| run(&mut i)) {
        Ok(()) => {}
        Err(e @ RewardError::InvalidOutput { .. }) if !required => {
            warnings.push(format!("{name}: {e}"));
            result.warning = Some(e.to_string());
        }
        Err(e) => {
            result.required = true;
            result.error = Some(e);
        }
    }
    result
}

/// A sandbox with the default limits, for the CLI.
pub fn default_sandbox() -> Result<Sandbox, RewardError> {
    Sandbox::new(Limits::default())
}
