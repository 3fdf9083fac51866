//! Policy checkpoints in safetensors: the networks (torch layout: `weight` is `out × in`,
//! row-major), `log_std`, the normalisation statistics, and the config and env as metadata.
//! Loading validates everything, so a corrupt or foreign file is a typed error.

use std::collections::HashMap;
use std::path::Path;

use nalgebra::{DMatrix, DVector};
use safetensors::tensor::{Dtype, TensorView};
use safetensors::SafeTensors;

use super::nn::{Linear, Mlp};
use super::policy::{ActionHead, ActorCritic};
use super::{head_for, Normalizer, PpoConfig, RunningMeanStd, TrainedPolicy};

const FORMAT: &str = "dycot-ppo-v1";

/// Why a checkpoint could not be written or read.
#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    /// Reading or writing the file failed.
    // The I/O error is part of the message, not a `source`: an error chain would print it twice.
    #[error("{path}: {error}")]
    Io {
        /// The file.
        path: String,
        /// The I/O error.
        error: std::io::Error,
    },
    /// The file could not be read (missing, a link where none is followed, not a regular
    /// file, over [`MAX_CHECKPOINT_BYTES`]).
    #[error("{path}: {error}")]
    Read {
        /// The file.
        path: String,
        /// Why it was not read.
        error: dycot_interface::files::ReadError,
    },
    /// The file is not a dycot PPO checkpoint.
    #[error("not a dycot PPO checkpoint: {0}")]
    Format(String),
    /// The file is a checkpoint, but its contents do not fit together.
    #[error("inconsistent checkpoint: {0}")]
    Inconsistent(String),
}

fn f32_bytes(v: &[f32]) -> Vec<u8> {
    bytemuck::cast_slice(v).to_vec()
}

fn f64_bytes(v: &[f64]) -> Vec<u8> {
    bytemuck::cast_slice(v).to_vec()
}

/// Serialises `policy` to bytes.
pub fn to_bytes(policy: &TrainedPolicy) -> Result<Vec<u8>, CheckpointError> {
    let mut tensors: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> = Vec::new();
    for (net, mlp) in [("pi", &policy.model.pi), ("vf", &policy.model.vf)] {
        for (i, l) in mlp.layers.iter().enumerate() {
            let row_major: Vec<f32> = l.w.transpose().as_slice().to_vec();
            tensors.push((format!("{net}.{i}.weight"), Dtype::F32, vec![l.output(), l.input()], f32_bytes(&row_major)));
            tensors.push((format!("{net}.{i}.bias"), Dtype::F32, vec![l.output()], f32_bytes(l.b.as_slice())));
        }
    }
    tensors.push((
        "log_std".into(),
        Dtype::F32,
        vec![policy.model.log_std.len()],
        f32_bytes(policy.model.log_std.as_slice()),
    ));
    for (name, s) in [("obs_rms", &policy.norm.obs), ("ret_rms", &policy.norm.ret)] {
        if let Some(s) = s {
            tensors.push((format!("{name}.mean"), Dtype::F64, vec![s.mean.len()], f64_bytes(&s.mean)));
            tensors.push((format!("{name}.var"), Dtype::F64, vec![s.var.len()], f64_bytes(&s.var)));
            tensors.push((format!("{name}.count"), Dtype::F64, vec![1], f64_bytes(&[s.count])));
        }
    }
    let views: Vec<(String, TensorView<'_>)> = tensors
        .iter()
        .map(|(n, d, s, b)| {
            Ok((n.clone(), TensorView::new(*d, s.clone(), b).map_err(|e| CheckpointError::Format(e.to_string()))?))
        })
        .collect::<Result<_, CheckpointError>>()?;
    let mut meta = HashMap::new();
    meta.insert("format".to_string(), FORMAT.to_string());
    meta.insert("env".to_string(), policy.env.clone());
    meta.insert("config".to_string(), serde_json::to_string(&policy.config).expect("config serialises"));
    safetensors::serialize(views, Some(meta)).map_err(|e| CheckpointError::Format(e.to_string()))
}

/// Writes `policy` to `path` atomically (temporary file, then rename).
pub fn save(policy: &TrainedPolicy, path: &Path) -> Result<(), CheckpointError> {
    let bytes = to_bytes(policy)?;
    dycot_interface::files::write_replacing(path, &bytes, 0o644)
        .map_err(|error| CheckpointError::Io { path: path.display().to_string(), error })
}

/// The largest checkpoint read, bytes: far above any policy PPO here trains (a few MiB), so a
/// hostile or mistaken path (a disk image, `/dev/zero`) cannot exhaust memory.
pub const MAX_CHECKPOINT_BYTES: u64 = 256 << 20;

/// Reads a policy from `path`, a path a person named (at most [`MAX_CHECKPOINT_BYTES`]).
pub fn load(path: &Path) -> Result<TrainedPolicy, CheckpointError> {
    let bytes = dycot_interface::files::read_file(path, MAX_CHECKPOINT_BYTES)
        .map_err(|error| CheckpointError::Read { path: path.display().to_string(), error })?;
    from_bytes(&bytes)
}

/// Reads a policy from `rel` inside `dir` (a run directory) with no link followed below `dir`.
pub fn load_in(dir: &Path, rel: &Path) -> Result<TrainedPolicy, CheckpointError> {
    let bytes = dycot_interface::files::read_in(dir, rel, MAX_CHECKPOINT_BYTES)
        .map_err(|error| CheckpointError::Read { path: rel.display().to_string(), error })?;
    from_bytes(&bytes)
}

fn tensor_f32(st: &SafeTensors<'_>, name: &str, shape: &[usize]) -> Result<Vec<f32>, CheckpointError> {
    let t = st.tensor(name).map_err(|_| CheckpointError::Inconsistent(format!("missing tensor `{name}`")))?;
    if t.dtype() != Dtype::F32 || t.shape() != shape {
        return Err(CheckpointError::Inconsistent(format!(
            "`{name}` is {:?} {:?}, expected F32 {shape:?}",
            t.dtype(),
            t.shape()
        )));
    }
    Ok(bytemuck::pod_collect_to_vec(t.data()))
}

fn tensor_f64(st: &SafeTensors<'_>, name: &str, len: usize) -> Result<Vec<f64>, CheckpointError> {
    let t = st.tensor(name).map_err(|_| CheckpointError::Inconsistent(format!("missing tensor `{name}`")))?;
    if t.dtype() != Dtype::F64 || t.shape() != [len] {
        return Err(CheckpointError::Inconsistent(format!(
            "`{name}` is {:?} {:?}, expected F64 [{len}]",
            t.dtype(),
            t.shape()
        )));
    }
    Ok(bytemuck::pod_collect_to_vec(t.data()))
}

/// Reads a policy from bytes, checking format, env, shapes and values.
pub fn from_bytes(bytes: &[u8]) -> Result<TrainedPolicy, CheckpointError> {
    let (_, meta) = SafeTensors::read_metadata(bytes).map_err(|e| CheckpointError::Format(e.to_string()))?;
    let st = SafeTensors::deserialize(bytes).map_err(|e| CheckpointError::Format(e.to_string()))?;
    let meta = meta.metadata().clone().unwrap_or_default();
    if meta.get("format").map(String::as_str) != Some(FORMAT) {
        return Err(CheckpointError::Format(format!("metadata `format` is not `{FORMAT}`")));
    }
    let env_id = meta.get("env").cloned().unwrap_or_default();
    let env = dycot_envs::descriptor(&env_id)
        .ok_or_else(|| CheckpointError::Inconsistent(format!("unknown env `{}`", dycot_envs::shown_id(&env_id))))?;
    let config: PpoConfig = serde_json::from_str(meta.get("config").map(String::as_str).unwrap_or(""))
        .map_err(|e| CheckpointError::Inconsistent(format!("config: {e}")))?;
    config.validate().map_err(|e| CheckpointError::Inconsistent(e.to_string()))?;
    let head: ActionHead = head_for(env);
    let widths = |out: usize| {
        let mut w = vec![env.obs_dim()];
        w.extend(&config.hidden);
        w.push(out);
        w
    };
    let read_mlp = |net: &str, out: usize| -> Result<Mlp, CheckpointError> {
        let w = widths(out);
        let layers = w
            .windows(2)
            .enumerate()
            .map(|(i, io)| {
                let (input, output) = (io[0], io[1]);
                let weight = tensor_f32(&st, &format!("{net}.{i}.weight"), &[output, input])?;
                let bias = tensor_f32(&st, &format!("{net}.{i}.bias"), &[output])?;
                Ok(Linear { w: DMatrix::from_row_slice(output, input, &weight), b: DVector::from_vec(bias) })
            })
            .collect::<Result<Vec<_>, CheckpointError>>()?;
        Ok(Mlp { layers })
    };
    let pi = read_mlp("pi", head.logits_dim())?;
    let vf = read_mlp("vf", 1)?;
    let log_std_len = match &head {
        ActionHead::Categorical { .. } => 0,
        ActionHead::Gaussian { low, .. } => low.len(),
    };
    let log_std = DVector::from_vec(tensor_f32(&st, "log_std", &[log_std_len])?);
    let stats = |name: &str, on: bool, dim: usize| -> Result<Option<RunningMeanStd>, CheckpointError> {
        if !on {
            return Ok(None);
        }
        Ok(Some(RunningMeanStd {
            mean: tensor_f64(&st, &format!("{name}.mean"), dim)?,
            var: tensor_f64(&st, &format!("{name}.var"), dim)?,
            count: tensor_f64(&st, &format!("{name}.count"), 1)?[0],
        }))
    };
    let norm = Normalizer {
        obs: stats("obs_rms", config.normalize_obs, env.obs_dim())?,
        ret: stats("ret_rms", config.normalize_reward, 1)?,
    };
    let model = ActorCritic { pi, vf, log_std, head };
    let mut finite = true;
    super::nn::Params::visit(&model, &mut |s| finite &= s.iter().all(|v| v.is_finite()));
    if !finite {
        return Err(CheckpointError::Inconsistent("parameters hold NaN or infinity".into()));
    }
    Ok(TrainedPolicy { model, norm, config, env: dycot_envs::name_of(env) })
}
