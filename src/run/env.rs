//! The env a run steps, from its config and its directory.

use dycot_envs::EnvDescriptor;

use super::dir::{RunDir, RunFile};
use super::RunConfig;
use crate::gym::{is_gym, GymSetupError};

/// The env a run steps: a built-in one, or its gymnasium env registered for this process with
/// the descriptor copied into the run directory when the run started (a resumed run reads that
/// copy, so an edited or deleted original changes nothing).
pub fn env_of_run(config: &RunConfig, dir: &RunDir) -> Result<&'static EnvDescriptor, GymSetupError> {
    if !is_gym(&config.env) {
        return Ok(dycot_envs::descriptor(&config.env).expect("a validated config names a known env"));
    }
    let copy = match RunFile::Descriptor.read_text(dir.root()) {
        Ok(text) => EnvDescriptor::from_json(&text)
            .map_err(|error| GymSetupError::Descriptor { path: RunFile::Descriptor.shown(dir.root()), error })?,
        Err(e) if e.is_not_found() => {
            let d = config.gym.read_descriptor(&config.env)?;
            dir.write_text(&dir.root().join(RunFile::Descriptor.rel()), &d.to_json())
                .map_err(|e| GymSetupError::RunDir(e.to_string()))?;
            d
        }
        Err(e) => return Err(GymSetupError::RunDir(e.to_string())),
    };
    config.gym.register(&config.env, copy)
}
