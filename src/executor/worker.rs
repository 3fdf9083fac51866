//! `dycot worker`: one training or fuzz pass shipped by the `ray` executor, run in the job's
//! working dir on a cluster node. The node needs the `dycot` binary and nothing else: no snippet source and
//! no compiler reach it, only [`JOB_FILE`] and the compiled module. The module is validated
//! again here (no imports, the ABI version, the env's layout hash, its SHA-256 and component
//! table against the job's) before any of its code runs; a job that fails validation is
//! refused with a [`Line::Refused`] and never executed.

use std::io::Write;
use std::path::Path;

use sha2::{Digest, Sha256};

use super::wire::{
    encode_policy, FuzzTask, JobSpec, Line, RemoteFinding, RewardSpec, Task, TrainSummary, FORMAT, JOB_FILE,
    MODULE_FILE,
};
use dycot_engine::snippet::LineMap;
use dycot_engine::CompiledReward;
use dycot_ppo::{PpoConfig, RewardSource, Watch};

/// Cap of [`JOB_FILE`], bytes.
const MAX_JOB_BYTES: u64 = 1 << 20;
/// Cap of the module, bytes.
const MAX_MODULE_BYTES: u64 = 64 << 20;
/// The longest a training goes without a result line: an update line is printed after
/// this much silence, so the host sees it alive between evaluation checkpoints.
const UPDATE_EVERY: std::time::Duration = std::time::Duration::from_secs(2);

/// Why a worker did not train.
#[derive(Debug, thiserror::Error)]
pub enum WorkerError {
    /// The job's files cannot be read or are not a job.
    #[error("job: {0}")]
    Job(String),
    /// The module does not validate for the job's env.
    #[error("reward module: {0}")]
    Module(String),
    /// The training settings cannot be used.
    #[error("training: {0}")]
    Training(String),
    /// The fuzz pass could not run.
    #[error("fuzzing: {0}")]
    Fuzz(String),
    /// The result could not be written to stdout.
    #[error("writing the result: {0}")]
    Output(#[from] std::io::Error),
}

/// Runs the job in `dir`, printing its result lines to `out`. A job that cannot train (its
/// module does not validate, its settings cannot be used) prints a [`Line::Refused`] once its
/// id could be read, and returns the error.
pub fn run(dir: &Path, out: &mut impl Write) -> Result<(), WorkerError> {
    let text = dycot_interface::files::read_in_text(dir, JOB_FILE, MAX_JOB_BYTES)
        .map_err(|e| WorkerError::Job(format!("{JOB_FILE}: {e}")))?;
    let spec: JobSpec =
        dycot_interface::untrusted::json(JOB_FILE, &text).map_err(|e| WorkerError::Job(e.to_string()))?;
    let result = prepare(dir, &spec).and_then(|(env, reward, wasm)| match &spec.task {
        Task::Train { ppo } => train(&spec, ppo, env, &reward, out),
        Task::Fuzz(task) => fuzz(&spec, task, env, wasm, out),
    });
    match result {
        Err(e) if !matches!(e, WorkerError::Output(_)) => {
            writeln!(out, "{}", Line::Refused { job: spec.job.clone(), error: e.to_string() }.to_log())?;
            Err(e)
        }
        r => r,
    }
}

/// The env, the validated reward of a job and the module's bytes.
type Prepared = (&'static dycot_envs::EnvDescriptor, RewardSource, Vec<u8>);

fn prepare(dir: &Path, spec: &JobSpec) -> Result<Prepared, WorkerError> {
    if spec.format != FORMAT {
        return Err(WorkerError::Job(format!("format {} (this worker reads format {FORMAT})", spec.format)));
    }
    let env =
        dycot_envs::descriptor(&spec.env).ok_or_else(|| WorkerError::Job("an env this worker does not have".into()))?;
    match &spec.task {
        Task::Train { ppo } => ppo.validate().map_err(|e| WorkerError::Training(e.to_string()))?,
        Task::Fuzz(t) if !(t.seconds.is_finite() && (0.0..=600.0).contains(&t.seconds)) => {
            return Err(WorkerError::Fuzz("seconds must lie in [0, 600]".into()))
        }
        Task::Fuzz(t) if !(-1.0..=1.0).contains(&t.alignment_floor) => {
            return Err(WorkerError::Fuzz("alignment_floor must lie in [-1, 1]".into()))
        }
        Task::Fuzz(_) => {}
    }
    let RewardSpec::Module { sha256, components } = &spec.reward else {
        return match spec.task {
            Task::Train { .. } => Ok((env, RewardSource::Builtin, Vec::new())),
            Task::Fuzz(_) => Err(WorkerError::Job("a fuzz pass needs a module".into())),
        };
    };
    let wasm = dycot_interface::files::read_in(dir, MODULE_FILE, MAX_MODULE_BYTES)
        .map_err(|e| WorkerError::Module(format!("{MODULE_FILE}: {e}")))?;
    if hex::encode(Sha256::digest(&wasm)) != *sha256 {
        return Err(WorkerError::Module("its SHA-256 is not the one the job names".into()));
    }
    let sandbox = dycot_ppo::smoke::default_sandbox().map_err(|e| WorkerError::Module(e.to_string()))?;
    let module = sandbox.load_wasm(&wasm, env, None).map_err(|e| WorkerError::Module(e.to_string()))?;
    if module.components() != components.as_slice() {
        return Err(WorkerError::Module("it declares other components than the job names".into()));
    }
    Ok((env, RewardSource::Module(module), wasm))
}

fn train(
    spec: &JobSpec,
    ppo: &PpoConfig,
    env: &'static dycot_envs::EnvDescriptor,
    reward: &RewardSource,
    out: &mut impl Write,
) -> Result<(), WorkerError> {
    // Both callbacks print; they share the output and when it last said something.
    let state = std::cell::RefCell::new((out, None::<std::io::Error>, std::time::Instant::now()));
    let say = |line: Line| {
        let mut s = state.borrow_mut();
        let (out, failed, last) = &mut *s;
        if let Err(e) = writeln!(out, "{}", line.to_log()).and_then(|_| out.flush()) {
            failed.get_or_insert(e);
        }
        *last = std::time::Instant::now();
    };
    let mut on_eval = |p: &dycot_ppo::EvalPoint, _: u64| say(Line::Eval { job: spec.job.clone(), point: p.clone() });
    let mut updates = Vec::new();
    let mut on_update = |u: &dycot_ppo::UpdateLog| {
        updates.push(u.clone());
        if state.borrow().2.elapsed() >= UPDATE_EVERY {
            say(Line::Update { job: spec.job.clone(), steps: u.steps });
        }
    };
    let watch = Watch { on_eval: &mut on_eval, on_update: &mut on_update, stop: None };
    let trained = dycot_ppo::train_watched(env, reward, ppo, watch);
    let (out, failed, _) = state.into_inner();
    if let Some(e) = failed {
        return Err(e.into());
    }
    let (report, policy) = trained.map_err(|e| WorkerError::Training(e.to_string()))?;
    let policy = dycot_ppo::checkpoint::to_bytes(&policy).ok().map(|b| encode_policy(&b));
    let summary = TrainSummary { updates, ..TrainSummary::of(&report) };
    let line = Line::Done { job: spec.job.clone(), summary, policy }.to_log();
    writeln!(out, "{line}")?;
    out.flush()?;
    Ok(())
}

/// Fuzzes the validated module for `task.seconds`, stopping at the first finding.
fn fuzz(
    spec: &JobSpec,
    task: &FuzzTask,
    env: &'static dycot_envs::EnvDescriptor,
    wasm: Vec<u8>,
    out: &mut impl Write,
) -> Result<(), WorkerError> {
    let RewardSpec::Module { sha256, components } = &spec.reward else {
        return Err(WorkerError::Job("a fuzz pass needs a module".into()));
    };
    let compiled = CompiledReward {
        lang: task.lang,
        env: env.id.clone(),
        wasm: std::sync::Arc::new(wasm),
        hash: sha256.clone(),
        components: components.clone(),
        has_state: task.has_state,
        line_map: LineMap { first_line: task.first_line, lines: task.lines },
        cache_hit: false,
        compile_seconds: 0.0,
    };
    let opts = crate::fuzz::Options {
        budget: crate::fuzz::Budget::Time(std::time::Duration::from_secs_f64(task.seconds)),
        seed: task.seed,
        stop_on_finding: true,
        alignment_floor: task.alignment_floor,
        ..crate::fuzz::Options::default()
    };
    let sandbox = dycot_ppo::smoke::default_sandbox().map_err(|e| WorkerError::Fuzz(e.to_string()))?;
    let report = crate::fuzz::fuzz(&sandbox, &compiled, env, &opts).map_err(|e| WorkerError::Fuzz(e.to_string()))?;
    let findings = report.findings.iter().map(RemoteFinding::of).collect();
    writeln!(out, "{}", Line::Fuzzed { job: spec.job.clone(), findings }.to_log())?;
    out.flush()?;
    Ok(())
}
