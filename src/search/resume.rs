//! What a resumed run takes from its directory, and what it does not: the env's code is the
//! caller's to choose, and the recorded state must be of the env the run steps.

use std::path::Path;

use dycot_envs::EnvDescriptor;
use sha2::{Digest, Sha256};

use super::{Result, RunConfig, RunOptions, SearchError, State};

/// A resumed run's env: a gymnasium env only when the caller names it again (`--env`), run by
/// the caller's interpreter (`$DYCOT_PYTHON`, `./.venv`), never the directory's `[gym] python`;
/// a built-in env named again must be the recorded one.
pub(super) fn resumed_env(opts: &RunOptions, recorded: &mut RunConfig, caller: &RunConfig) -> Result<()> {
    let shown = |e: &str| dycot_envs::shown_id(e);
    let named = opts
        .env
        .as_deref()
        .map(|e| dycot_envs::descriptor(e).filter(|_| !crate::gym::is_gym(e)).map_or(e, |d| d.id.as_str()));
    if crate::gym::is_gym(&recorded.env) {
        if named != Some(recorded.env.as_str()) {
            return Err(SearchError::Refused(format!(
                "{} is a run on the gymnasium env `{}`: stepping it runs that env's code, which a run directory does not choose; name it again: dycot run --resume {} --env {}",
                opts.dir.display(),
                shown(&recorded.env),
                opts.dir.display(),
                shown(&recorded.env)
            )));
        }
        recorded.gym.python = caller.gym.python.clone();
    } else if let Some(n) = named.filter(|n| *n != recorded.env) {
        return Err(SearchError::Refused(format!(
            "--env {}: {} is a run on `{}`",
            shown(n),
            opts.dir.display(),
            shown(&recorded.env)
        )));
    }
    Ok(())
}

/// ` --env gym:<id>` for the resume command of a run on a gymnasium env.
pub(super) fn env_flag(c: &RunConfig) -> String {
    if crate::gym::is_gym(&c.env) {
        format!(" --env {}", dycot_interface::text::escape_controls(&c.env, false))
    } else {
        String::new()
    }
}

/// The SHA-256 of a gymnasium env's descriptor, which the state records (`None` for a built-in
/// env, whose descriptor is the binary's).
pub(super) fn descriptor_hash(env: &EnvDescriptor) -> Option<String> {
    dycot_envs::worker::registered(env).map(|_| hex::encode(Sha256::digest(env.to_json().as_bytes())))
}

/// Refuses a state recorded for another env than the one the run steps now (a config.toml or
/// env.json edited since).
pub(super) fn same_env(s: &State, env: &'static EnvDescriptor, file: &Path) -> Result<()> {
    let name = dycot_envs::name_of(env);
    if s.env != name {
        return Err(SearchError::Refused(format!(
            "{} is a run on `{}`, its config.toml names `{}`",
            file.display(),
            dycot_envs::shown_id(&s.env),
            dycot_envs::shown_id(&name)
        )));
    }
    if s.descriptor_sha256 != descriptor_hash(env) {
        return Err(SearchError::Refused(format!(
            "{}: the env's descriptor (env.json) is not the one this run started with",
            file.display()
        )));
    }
    Ok(())
}
