//! `dycot worker`: one training shipped by the `ray` executor, run in the job's working dir on
//! a cluster node. The node needs the `dycot` binary and nothing else: no snippet source and
//! no compiler reach it, only [`JOB_FILE`] and the compiled module. The module is validated
//! again here (no imports, the ABI version, the env's layout hash, its SHA-256 and component
//! table against the job's) before any of its code runs; a job that fails validation is
//! refused with a [`Line::Refused`] and never executed.

use std::io::Write;
use std::path::Path;

use sha2::{Digest, Sha256};

use super::wire::{encode_policy, JobSpec, Line, RewardSpec, TrainSummary, FORMAT, JOB_FILE, MODULE_FILE};
use dycot_ppo::{RewardSource, Watch};

/// Cap of [`JOB_FILE`], bytes.
const MAX_JOB_BYTES: u64 = 1 << 20;
/// Cap of the module, bytes.
const MAX_MODULE_BYTES: u64 = 64 << 20;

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
    let result = prepare(dir, &spec).and_then(|(env, reward)| train(&spec, env, &reward, out));
    match result {
        Err(e) if !matches!(e, WorkerError::Output(_)) => {
            writeln!(out, "{}", Line::Refused { job: spec.job.clone(), error: e.to_string() }.to_log())?;
            Err(e)
        }
        r => r,
    }
}

/// The env and the validated reward of a job.
fn prepare(dir: &Path, spec: &JobSpec) -> Result<(&'static dycot_envs::EnvDescriptor, RewardSource), WorkerError> {
    if spec.format != FORMAT {
        return Err(WorkerError::Job(format!("format {} (this worker reads format {FORMAT})", spec.format)));
    }
    let env =
        dycot_envs::descriptor(&spec.env).ok_or_else(|| WorkerError::Job("an env this worker does not have".into()))?;
    spec.ppo.validate().map_err(|e| WorkerError::Training(e.to_string()))?;
    let RewardSpec::Module { sha256, components } = &spec.reward else { return Ok((env, RewardSource::Builtin)) };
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
    Ok((env, RewardSource::Module(module)))
}

fn train(
    spec: &JobSpec,
    env: &'static dycot_envs::EnvDescriptor,
    reward: &RewardSource,
    out: &mut impl Write,
) -> Result<(), WorkerError> {
    let mut failed: Option<std::io::Error> = None;
    let mut on_eval = |p: &dycot_ppo::EvalPoint, _: u64| {
        let line = Line::Eval { job: spec.job.clone(), point: p.clone() }.to_log();
        if let Err(e) = writeln!(out, "{line}").and_then(|_| out.flush()) {
            failed.get_or_insert(e);
        }
    };
    let trained = dycot_ppo::train_watched(
        env,
        reward,
        &spec.ppo,
        Watch { on_eval: &mut on_eval, on_update: &mut |_| {}, stop: None },
    );
    if let Some(e) = failed {
        return Err(e.into());
    }
    let (report, policy) = trained.map_err(|e| WorkerError::Training(e.to_string()))?;
    let policy = dycot_ppo::checkpoint::to_bytes(&policy).ok().map(|b| encode_policy(&b));
    let line = Line::Done { job: spec.job.clone(), summary: TrainSummary::of(&report), policy }.to_log();
    writeln!(out, "{line}")?;
    out.flush()?;
    Ok(())
}
