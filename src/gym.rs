//! Gymnasium envs from the host's side: `--env gym:<id>` with `--descriptor FILE` (or a run
//! config's `[gym]` table), registered for this process so that training, the fuzzer and the
//! search step it through an env worker (`dycot_envs::worker`).

use std::path::{Path, PathBuf};
use std::time::Duration;

use dycot_envs::worker::{self, GymEnv, GYM_PREFIX};
use dycot_envs::{EnvDescriptor, EnvError, SpecError};
use serde::{Deserialize, Serialize};

/// How a gymnasium env is run (the `[gym]` table of a run config).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GymSettings {
    /// The descriptor file of a `gym:<id>` env (required for one): the interface reward code
    /// sees, and the fitness rule (`fitness_key`).
    pub descriptor: Option<PathBuf>,
    /// The Python interpreter that has the `dycot` package and the env's own packages
    /// (default: `$DYCOT_PYTHON`, else `./.venv/bin/python` where it exists, else `python3`).
    pub python: Option<PathBuf>,
    /// Seconds one batched reset or step may take before the worker counts as hung.
    pub step_timeout_seconds: f64,
}

impl Default for GymSettings {
    fn default() -> Self {
        GymSettings { descriptor: None, python: None, step_timeout_seconds: 30.0 }
    }
}

/// Why a gymnasium env could not be set up.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum GymSetupError {
    /// A `gym:<id>` env came without a descriptor.
    #[error("`{0}` needs a descriptor (--descriptor FILE, or `descriptor` in the config's [gym] table); `dycot.Descriptor.from_gymnasium(env, names=...).save(FILE)` writes one")]
    NoDescriptor(String),
    /// The descriptor file cannot be used.
    #[error("{}", descriptor_error(path, error))]
    Descriptor {
        /// The file.
        path: String,
        /// Why.
        error: SpecError,
    },
    /// The settings cannot be used.
    #[error("gym.step_timeout_seconds must lie in (0, 3600], got {0}")]
    Timeout(f64),
    /// Registration refused the env.
    #[error(transparent)]
    Env(#[from] EnvError),
    /// The run directory's copy of the descriptor cannot be read or written.
    #[error("{0}")]
    RunDir(String),
}

fn descriptor_error(path: &str, error: &SpecError) -> String {
    match error {
        // It names the file itself.
        SpecError::Io { .. } => error.to_string(),
        e => format!("{path}: {e}"),
    }
}

/// `env` as part of a directory name (`runs/train-<this>-0`): every character but
/// `A-Z a-z 0-9 . _ -` as `-`, so that no id (`ALE/Pong-v5`, `../x`) names another directory.
pub fn dir_name(env: &str) -> String {
    env.chars().map(|c| if c.is_ascii_alphanumeric() || "._-".contains(c) { c } else { '-' }).collect()
}

/// Whether `env` names a gymnasium env (`gym:<id>`).
pub fn is_gym(env: &str) -> bool {
    env.starts_with(GYM_PREFIX)
}

impl GymSettings {
    /// The interpreter the worker runs on.
    pub fn python(&self) -> PathBuf {
        if let Some(p) = &self.python {
            return p.clone();
        }
        if let Some(p) = std::env::var_os("DYCOT_PYTHON").filter(|p| !p.is_empty()) {
            return p.into();
        }
        let venv = Path::new(".venv/bin/python");
        if venv.exists() {
            return std::path::absolute(venv).unwrap_or_else(|_| venv.to_path_buf());
        }
        "python3".into()
    }

    /// Checks the values make sense.
    pub fn validate(&self, env: &str) -> Result<(), GymSetupError> {
        if !(self.step_timeout_seconds > 0.0 && self.step_timeout_seconds <= 3600.0) {
            return Err(GymSetupError::Timeout(self.step_timeout_seconds));
        }
        if is_gym(env) && self.descriptor.is_none() {
            return Err(GymSetupError::NoDescriptor(dycot_envs::shown_id(env)));
        }
        Ok(())
    }

    /// Reads the descriptor file (untrusted: bounded, validated).
    pub fn read_descriptor(&self, env: &str) -> Result<EnvDescriptor, GymSetupError> {
        let path = self.descriptor.as_ref().ok_or_else(|| GymSetupError::NoDescriptor(dycot_envs::shown_id(env)))?;
        EnvDescriptor::load(path).map_err(|error| GymSetupError::Descriptor { path: path.display().to_string(), error })
    }

    /// Registers `gym:<id>` with `descriptor` for this process and returns the descriptor
    /// every part of the host then uses for it.
    pub fn register(&self, env: &str, descriptor: EnvDescriptor) -> Result<&'static EnvDescriptor, GymSetupError> {
        self.validate(env)?;
        let id = env.strip_prefix(GYM_PREFIX).unwrap_or(env);
        let mut gym = GymEnv::new(id, descriptor, self.python());
        gym.step_timeout = Duration::from_secs_f64(self.step_timeout_seconds);
        Ok(worker::register(gym)?)
    }

    /// [`Self::read_descriptor`], then [`Self::register`].
    pub fn load(&self, env: &str) -> Result<&'static EnvDescriptor, GymSetupError> {
        let d = self.read_descriptor(env)?;
        self.register(env, d)
    }

    /// The settings with the descriptor path made absolute (a run's config.toml must name it
    /// from anywhere).
    pub fn absolute(mut self) -> Self {
        if let Some(p) = &self.descriptor {
            if let Ok(a) = std::path::absolute(p) {
                self.descriptor = Some(a);
            }
        }
        self
    }
}
