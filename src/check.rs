//! `dycot reward check`: is a snippet usable as a reward?
//!
//! Compiles and loads the snippet, runs it on transitions from a random policy in the real
//! env (batched as training would; for an env known only by a descriptor file, on transitions
//! sampled from its documented ranges), then on adversarial inputs generated from the env's
//! descriptor (zeros, range bounds, huge values, NaN observations), and reports each
//! component's statistics, fuel per transition and the first failure.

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
    env: &'static EnvDescriptor,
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
    env: &'static EnvDescriptor,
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
            v["error"]["message"] = e.to_string().into();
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
        venv.step(&actions);
        rewarder.score(&venv, &actions, |i, r, c| visit(i, r, c))?;
        Ok(rewarder.last_fuel())
    }))
}

/// Synthetic transitions for an interface without dynamics (a descriptor file): every value
/// uniform over its documented range (`[-10, 10]` where it has none), actions as random play
/// samples them, and episodes of 64 steps per env slot.
fn sampled(module: &RewardModule, env: &'static EnvDescriptor, n: usize, seed: u64) -> Result<Source, RewardError> {
    use rand::Rng;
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
    env: &'static EnvDescriptor,
    opts: CheckOptions,
    report: &mut CheckReport,
) -> ProbeResult {
    let n = opts.num_envs.max(1);
    let built_in = dycot_envs::is_built_in(env);
    let name = if built_in { "random_policy" } else { "sampled" };
    let mut result = ProbeResult { name, transitions: 0, required: true, error: None, warning: None };
    let source = if built_in { rollout(module, env, n, opts.seed) } else { sampled(module, env, n, opts.seed) };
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

/// Why `dycot reward check` could not start: the snippet file, the env id or the sandbox.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error, Serialize)]
#[error("{message}")]
pub struct InputError {
    /// `io` (the file cannot be read), `invalid_input` (not UTF-8 text, an unknown language or
    /// env), or the [`RewardError::kind`] of a sandbox that cannot start.
    pub kind: &'static str,
    /// What is wrong, for a person.
    pub message: String,
}

impl InputError {
    fn invalid(message: String) -> Self {
        InputError { kind: "invalid_input", message }
    }

    /// The JSON object `reward check --json` prints for it: `ok: false` and `error` with
    /// `kind` and `message`, as for a failed check.
    pub fn to_json(&self, env: &str) -> serde_json::Value {
        serde_json::json!({ "ok": false, "env": env, "error": self })
    }
}

/// The built-in env with id `id` (what `train` and `run` need: an env to step).
pub fn env_descriptor(id: &str) -> Result<&'static EnvDescriptor, InputError> {
    dycot_envs::descriptor(id).ok_or_else(|| {
        let hint = if is_descriptor_path(id) {
            " (a descriptor file describes an interface; training needs a built-in env)"
        } else {
            ""
        };
        InputError::invalid(format!(
            "unknown env `{}`; known: {}{hint}",
            dycot_envs::shown_id(id),
            dycot_envs::ids().join(", ")
        ))
    })
}

/// Whether an `--env` argument names a descriptor file rather than an env id.
fn is_descriptor_path(arg: &str) -> bool {
    arg.ends_with(".json") || arg.contains(std::path::MAIN_SEPARATOR)
}

/// The interface `arg` names: a built-in env id, or a descriptor JSON file (a path ending in
/// `.json`) for an env described at run time, read and validated as untrusted input. A
/// descriptor read from a file lives as long as the process (commands read one).
pub fn interface(arg: &str) -> Result<&'static EnvDescriptor, InputError> {
    if !is_descriptor_path(arg) {
        return env_descriptor(arg);
    }
    match EnvDescriptor::load(std::path::Path::new(arg)) {
        Ok(d) => Ok(dycot_envs::descriptor(&d.id).filter(|b| **b == d).unwrap_or_else(|| Box::leak(Box::new(d)))),
        Err(e @ dycot_envs::SpecError::Io { .. }) => Err(InputError { kind: "io", message: e.to_string() }),
        Err(e) => Err(InputError::invalid(e.to_string())),
    }
}

/// Reads a snippet file; the language is `lang`, else taken from the extension (`.rs`,
/// `.ts`/`.as`). The file is read as bytes: text that is not UTF-8 is an `invalid_input`
/// error naming the first bad byte's line.
pub fn read_snippet(file: &std::path::Path, lang: Option<dycot_engine::Lang>) -> Result<Snippet, InputError> {
    let lang = match lang {
        Some(l) => l,
        None => {
            let ext = file.extension().and_then(|e| e.to_str()).unwrap_or("");
            dycot_engine::Lang::from_extension(ext).ok_or_else(|| {
                InputError::invalid(format!(
                    "cannot tell the language of {} from its extension; pass --lang rust|as",
                    file.display()
                ))
            })?
        }
    };
    // Snippets over the compiler's bound are refused there with a precise error; reading
    // stops well before anything could exhaust memory.
    let cap = 4 * dycot_engine::compile::MAX_SNIPPET_BYTES as u64;
    let bytes = dycot_interface::files::read_file(file, cap)
        .map_err(|e| InputError { kind: "io", message: format!("cannot read {}: {e}", file.display()) })?;
    let source = String::from_utf8(bytes).map_err(|e| {
        let at = e.utf8_error().valid_up_to();
        let bytes = e.as_bytes();
        let line = bytes[..at].iter().filter(|b| **b == b'\n').count() + 1;
        InputError::invalid(format!(
            "{} is not UTF-8 text: byte {:#04x} at line {line} (offset {at}); reward snippets must be UTF-8",
            file.display(),
            bytes[at]
        ))
    })?;
    Ok(Snippet { lang, source })
}

/// Everything `reward check` needs before it runs: the env, the snippet and a sandbox.
pub fn prepare(
    file: &std::path::Path,
    lang: Option<dycot_engine::Lang>,
    env: &str,
) -> Result<(&'static EnvDescriptor, Snippet, Sandbox), InputError> {
    let d = interface(env)?;
    let snippet = read_snippet(file, lang)?;
    let sandbox = default_sandbox()
        .map_err(|e| InputError { kind: e.kind(), message: format!("cannot start the sandbox: {e}") })?;
    Ok((d, snippet, sandbox))
}

/// `s` with control characters shown as escapes (`\x1b`, `\u{202e}`), so that text from
/// reward code (a guest's panic message, a trap detail) cannot move the cursor, recolour or
/// reorder a terminal. Newlines are kept when `keep_newlines`, else shown as `\n`.
pub fn escape_controls(s: &str, keep_newlines: bool) -> String {
    let mut out = String::with_capacity(s.len());
    for c in s.chars() {
        // Bidirectional overrides and isolates reorder what a terminal shows.
        let bidi = matches!(c, '\u{200e}' | '\u{200f}' | '\u{202a}'..='\u{202e}' | '\u{2066}'..='\u{2069}');
        match c {
            '\n' if keep_newlines => out.push('\n'),
            '\n' => out.push_str("\\n"),
            '\t' => out.push('\t'),
            c if (c as u32) < 0x80 && c.is_control() => out.push_str(&format!("\\x{:02x}", c as u32)),
            c if c.is_control() || bidi => out.push_str(&format!("\\u{{{:x}}}", c as u32)),
            c => out.push(c),
        }
    }
    out
}

/// A failure as a person reads it: one line (control characters and newlines escaped),
/// except the compiler's and the toolchain's own multi-line reports.
pub fn show(e: &RewardError) -> String {
    escape_controls(&e.to_string(), matches!(e, RewardError::Compile { .. } | RewardError::Toolchain { .. }))
}

/// A sandbox with the default limits, for the CLI.
pub fn default_sandbox() -> Result<Sandbox, RewardError> {
    Sandbox::new(Limits::default())
}

/// Prints the report for a person.
pub fn render(report: &CheckReport) -> String {
    let mut s = String::new();
    let status = if report.ok { "OK: the reward is usable" } else { "FAILED: the reward is not usable" };
    s.push_str(&format!("{status} (env {}, {})\n", report.env, report.lang));
    if let Some(h) = &report.wasm_hash {
        let how = if report.cache_hit {
            "cache hit".to_string()
        } else {
            format!("compiled in {:.2} s", report.compile_seconds)
        };
        s.push_str(&format!("module {} ({how})\n", &h[..16]));
    }
    if !report.outputs.is_empty() && report.outputs[0].n > 0 {
        s.push_str(&format!("{:<24} {:>12} {:>12} {:>12}\n", "output", "min", "mean", "max"));
        for o in &report.outputs {
            s.push_str(&format!("{:<24} {:>12.5} {:>12.5} {:>12.5}\n", o.name, o.min, o.mean, o.max));
        }
    }
    if let Some(f) = report.fuel_per_transition {
        s.push_str(&format!("fuel per transition: {f:.0}\n"));
    }
    for p in &report.probes {
        let verdict = match (&p.error, &p.warning) {
            (Some(e), _) => format!("FAILED: {}", show(e)),
            (None, Some(w)) => format!(
                "warning: {}\n      only a warning: this probe feeds {}, which the env never produces, so training never sees it",
                escape_controls(w, false),
                probe_feeds(p.name)
            ),
            (None, None) => "ok".to_string(),
        };
        s.push_str(&format!("probe {:<18} {:>6} transitions  {verdict}\n", p.name, p.transitions));
    }
    if let Some(e) = &report.error {
        if report.probes.iter().all(|p| p.error.is_none()) {
            s.push_str(&format!("error ({}): {}\n", e.kind(), show(e)));
        }
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn control_characters_are_escaped_for_people() {
        assert_eq!(escape_controls("panicked: \u{1b}[2Jgone\r", false), "panicked: \\x1b[2Jgone\\x0d");
        assert_eq!(escape_controls("a\nb\tc", false), "a\\nb\tc");
        assert_eq!(escape_controls("a\nb", true), "a\nb");
        assert_eq!(escape_controls("x\u{9b}31m \u{202e}evil\u{7f}", true), "x\\u{9b}31m \\u{202e}evil\\x7f");
        assert_eq!(escape_controls("plain ünïcode π", false), "plain ünïcode π");
        let trap = RewardError::Trap {
            trap: dycot_engine::TrapKind::Panic,
            detail: "line 3: panicked: \u{1b}]0;owned\u{7}\nOK: the reward is usable".into(),
            line: Some(3),
        };
        let shown = show(&trap);
        assert!(
            !shown.contains('\u{1b}') && !shown.contains('\n') && shown.contains("\\x1b]0;owned\\x07\\nOK"),
            "{shown}"
        );
    }

    #[test]
    fn snippet_files_that_are_not_utf8_are_invalid_input() {
        let dir = tempfile::tempdir().unwrap();
        let f = dir.path().join("bad.rs");
        std::fs::write(&f, b"fn compute_reward() {}\n// caf\xe9\n").unwrap();
        let e = read_snippet(&f, None).unwrap_err();
        assert_eq!(e.kind, "invalid_input");
        assert!(
            e.message.contains("not UTF-8") && e.message.contains("line 2") && e.message.contains("0xe9"),
            "{}",
            e.message
        );
        let e = read_snippet(&dir.path().join("missing.rs"), None).unwrap_err();
        assert_eq!(e.kind, "io");
        assert_eq!(e.message.matches("no such file").count(), 1, "{}", e.message);
        assert_eq!(env_descriptor("pong").unwrap_err().kind, "invalid_input");
        let v = e.to_json("cartpole");
        assert_eq!((v["ok"].clone(), v["error"]["kind"].clone()), (serde_json::json!(false), serde_json::json!("io")));
    }
}
