//! Envs that live in Python: a gymnasium env stepped by an env worker process
//! (`python -m dycot.envworker`, from the `dycot` package) that the host drives over pipes.
//!
//! The worker holds a batch of `n` copies of the env and answers one binary frame per batched
//! step ([`protocol`]); PPO, the sandboxed reward and everything else stay in Rust. The worker
//! runs the user's own env code, so it is as trusted as that code, but what it sends back is
//! not: every frame is bounded and checked (sizes, flags, finite values), and a worker that
//! dies, hangs past its timeout or answers in the wrong shape is an [`EnvError`] that ends the
//! training using it, never the host.
//!
//! [`register`] makes a gymnasium env known to this process under `gym:<id>` with its
//! descriptor (the interface reward code sees and the fitness rule); from then on
//! [`crate::descriptor`] finds it and [`crate::vec_env`] starts workers for it.

mod process;
pub mod protocol;

use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use dycot_interface::text::escape_controls;
use dycot_interface::EnvDescriptor;

pub use process::Worker;

/// The prefix of an env id that names a gymnasium env (`gym:Pendulum-v1`).
pub const GYM_PREFIX: &str = "gym:";

/// Longest gymnasium id accepted, in bytes.
pub const MAX_GYM_ID_BYTES: usize = 256;

/// A gymnasium env and how to run its worker.
#[derive(Debug, Clone, PartialEq)]
pub struct GymEnv {
    /// The id `gymnasium.make` takes (`Pendulum-v1`, or `my_module:MyEnv-v0`, which imports
    /// `my_module` first so that it registers its envs).
    pub id: String,
    /// The interface reward code sees, and the fitness rule ([`EnvDescriptor::fitness_key`]).
    pub descriptor: EnvDescriptor,
    /// The Python interpreter that has the `dycot` package (and the env's own packages).
    pub python: PathBuf,
    /// How long one reset or step of the whole batch may take before the worker counts as hung.
    pub step_timeout: Duration,
    /// How long the worker may take to start (import gymnasium, make the envs).
    pub start_timeout: Duration,
}

impl GymEnv {
    /// A gymnasium env run by `python` with the default timeouts (30 s per step, 120 s to
    /// start).
    pub fn new(id: impl Into<String>, descriptor: EnvDescriptor, python: impl Into<PathBuf>) -> Self {
        GymEnv {
            id: id.into(),
            descriptor,
            python: python.into(),
            step_timeout: Duration::from_secs(30),
            start_timeout: Duration::from_secs(120),
        }
    }

    /// The env id this env answers to in configs and on the command line (`gym:<id>`).
    pub fn key(&self) -> String {
        format!("{GYM_PREFIX}{}", self.id)
    }
}

/// Why an env could not be made, reset or stepped.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum EnvError {
    /// The descriptor describes an interface only (a descriptor file that is not registered
    /// with a gymnasium env): there are no dynamics to step.
    #[error("`{id}` is an interface without dynamics: only the built-in envs and registered gymnasium envs (`gym:<id>` with a descriptor) can be stepped")]
    NoDynamics {
        /// The descriptor's id, as shown.
        id: String,
    },
    /// A gymnasium env cannot be registered as given.
    #[error("gymnasium env: {0}")]
    Registration(String),
    /// The worker process could not be started.
    #[error("cannot start the env worker `{python} -m dycot.envworker`: {message}")]
    Spawn {
        /// The interpreter.
        python: String,
        /// Why.
        message: String,
    },
    /// The worker reported a Python exception (making, resetting or stepping the env).
    #[error("the env worker failed: {message}")]
    Worker {
        /// The exception, as the worker reported it (escaped, bounded).
        message: String,
    },
    /// The worker process ended without being asked to.
    #[error("the env worker exited ({status}){}", stderr_tail(stderr))]
    Exited {
        /// Its exit status.
        status: String,
        /// The end of what it wrote to stderr (escaped, bounded).
        stderr: String,
    },
    /// The worker did not answer in time; it was killed.
    #[error("the env worker did not answer within {seconds} s ({what}); it was stopped{}", stderr_tail(stderr))]
    Timeout {
        /// What it was asked to do.
        what: &'static str,
        /// The timeout.
        seconds: f64,
        /// The end of what it wrote to stderr (escaped, bounded).
        stderr: String,
    },
    /// The env's spaces or values do not have the descriptor's shape.
    #[error("the env does not match its descriptor: {0}")]
    Shape(String),
    /// The worker sent something that is not a valid frame (sizes, flags, non-finite values).
    #[error("the env worker sent an invalid frame: {0}")]
    Protocol(String),
}

/// The tail of a worker's stderr as an error shows it: each line behind `  | `, so that no
/// line of it can pass for the host's own output.
fn stderr_tail(s: &str) -> String {
    if s.trim().is_empty() {
        String::new()
    } else {
        let lines: Vec<String> = s.trim_end().lines().map(|l| format!("  | {l}")).collect();
        format!("; its stderr ended with:\n{}", lines.join("\n"))
    }
}

/// Text a worker wrote, as an error may show it: control characters escaped (newlines too,
/// except in a stderr `tail`, whose lines [`EnvError`] marks), at most `max` bytes (the end
/// kept when `tail`).
pub(crate) fn shown(bytes: &[u8], max: usize, tail: bool) -> String {
    let text = String::from_utf8_lossy(bytes);
    let text: String = if text.len() <= max {
        text.into_owned()
    } else if tail {
        let start = text.char_indices().map(|(i, _)| i).find(|&i| i >= text.len() - max).unwrap_or(0);
        format!("…{}", &text[start..])
    } else {
        let end = text.char_indices().map(|(i, _)| i).take_while(|&i| i <= max).last().unwrap_or(0);
        format!("{}…", &text[..end])
    };
    escape_controls(&text, tail)
}

/// A registered env: its descriptor (alive as long as the process) and how to run it.
struct Registered {
    key: String,
    descriptor: &'static EnvDescriptor,
    env: Arc<GymEnv>,
}

static REGISTRY: Mutex<Vec<Registered>> = Mutex::new(Vec::new());

/// Most gymnasium envs one process registers (each keeps its descriptor for the process's life).
pub const MAX_REGISTERED: usize = 64;

/// Makes `env` known to this process as `gym:<id>`, returning its descriptor.
///
/// The descriptor is validated like a file; its id may not be a built-in env's, and the same
/// key registered again must come with the same env (registering it again is then a no-op).
pub fn register(env: GymEnv) -> Result<&'static EnvDescriptor, EnvError> {
    if env.id.is_empty()
        || env.id.len() > MAX_GYM_ID_BYTES
        || !env.id.chars().all(|c| c.is_ascii_alphanumeric() || "_-.:/".contains(c))
    {
        return Err(EnvError::Registration(format!(
            "`{}` is not a gymnasium id (1 to {MAX_GYM_ID_BYTES} of A-Z a-z 0-9 _ - . : /, as in `ALE/Pong-v5` or `my_module:MyEnv-v0`)",
            crate::shown_id(&env.id)
        )));
    }
    env.descriptor.validate().map_err(|e| EnvError::Registration(format!("its descriptor: {e}")))?;
    if crate::descriptor(&env.descriptor.id).is_some() {
        return Err(EnvError::Registration(format!(
            "the descriptor's id `{}` is a built-in env's; give it an id of its own",
            env.descriptor.id
        )));
    }
    if env.step_timeout.is_zero() || env.start_timeout.is_zero() {
        return Err(EnvError::Registration("the worker's timeouts must be positive".into()));
    }
    let key = env.key();
    let mut reg = REGISTRY.lock().unwrap_or_else(|p| p.into_inner());
    if let Some(r) = reg.iter().find(|r| r.key == key) {
        return if *r.env == env {
            Ok(r.descriptor)
        } else {
            Err(EnvError::Registration(format!("`{key}` is already registered with another descriptor or worker")))
        };
    }
    if reg.len() >= MAX_REGISTERED {
        return Err(EnvError::Registration(format!("at most {MAX_REGISTERED} gymnasium envs per process")));
    }
    let descriptor: &'static EnvDescriptor = Box::leak(Box::new(env.descriptor.clone()));
    reg.push(Registered { key, descriptor, env: Arc::new(env) });
    Ok(descriptor)
}

/// The descriptor registered under `key` (`gym:<id>`).
pub fn lookup(key: &str) -> Option<&'static EnvDescriptor> {
    let reg = REGISTRY.lock().unwrap_or_else(|p| p.into_inner());
    reg.iter().find(|r| r.key == key).map(|r| r.descriptor)
}

/// The gymnasium env whose registered descriptor is `d` (the very one [`register`] returned).
pub fn registered(d: &EnvDescriptor) -> Option<Arc<GymEnv>> {
    let reg = REGISTRY.lock().unwrap_or_else(|p| p.into_inner());
    reg.iter().find(|r| std::ptr::eq(r.descriptor, d)).map(|r| r.env.clone())
}

/// The key (`gym:<id>`) of the registered descriptor `d`.
pub fn key_of(d: &EnvDescriptor) -> Option<String> {
    registered(d).map(|e| e.key())
}
