//! Where a search's trainings run: `local` (threads of this process) or `ray` (one Ray job per
//! training on a cluster, through Ray's Jobs REST API; [`ray`]). The LLM stages and the
//! sandbox checks stay on the host either way; what crosses the network is described in
//! [`wire`], and what a cluster node runs in [`worker`].

pub mod ray;
pub mod wire;
pub mod worker;

use serde::{Deserialize, Serialize};

use dycot_interface::InvalidSettings;
use dycot_ray::{Address, RayError};

/// The default dashboard address of a Ray head on this machine.
pub const DEFAULT_ADDRESS: &str = "http://127.0.0.1:8265";

/// Which executor runs the trainings.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum ExecutorKind {
    /// Concurrent trainings in this process.
    #[default]
    Local,
    /// One Ray job per training on a Ray cluster.
    Ray,
}

/// The `[executor]` table of a run config.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ExecutorConfig {
    /// `local` or `ray`.
    pub kind: ExecutorKind,
    /// The Ray dashboard's address (`http://HEAD:8265`); default `$RAY_ADDRESS`, else
    /// [`DEFAULT_ADDRESS`].
    pub address: Option<String>,
    /// Tries per training: a job that fails, is stopped, loses its worker or sends a result
    /// the host refuses is submitted again, up to this many times in all.
    pub max_attempts: u32,
    /// The command that starts `dycot` on the cluster's nodes (a program name on their PATH
    /// or an absolute path).
    pub worker: String,
    /// CPUs each training reserves (`entrypoint_num_cpus`): a training steps its envs on one
    /// thread, so 1 unless the nodes run other work beside it.
    pub cpus_per_training: f64,
    /// Seconds between two looks at a running job.
    pub poll_seconds: f64,
    /// Seconds a running job may go without news (no new step count: the worker reports one
    /// at each evaluation and after 2 s without a line) before it is stopped and counted as a
    /// failed attempt; waiting for CPUs does not count, and a fuzz pass gets at least its
    /// seconds plus 120.
    pub stall_seconds: f64,
    /// Whether candidates' fuzz passes run on the cluster too (each is then one job; a pass
    /// that cannot run there runs on the host).
    pub fuzz_on_cluster: bool,
}

impl Default for ExecutorConfig {
    fn default() -> Self {
        ExecutorConfig {
            kind: ExecutorKind::Local,
            address: None,
            max_attempts: 3,
            worker: "dycot".into(),
            cpus_per_training: 1.0,
            poll_seconds: 1.0,
            stall_seconds: 1800.0,
            fuzz_on_cluster: true,
        }
    }
}

impl ExecutorConfig {
    /// Checks the settings.
    pub fn validate(&self) -> Result<(), InvalidSettings> {
        let mut bad = Vec::new();
        if !(1..=20).contains(&self.max_attempts) {
            bad.push(format!("max_attempts must be 1 to 20, not {}", self.max_attempts));
        }
        let plain = |c: char| c.is_ascii_alphanumeric() || "_./-+".contains(c);
        if self.worker.is_empty() || self.worker.len() > 4096 || !self.worker.chars().all(plain) {
            bad.push("worker must be a program name or path of letters, digits and _./-+ (it is run by a shell on the nodes)".into());
        }
        if !(self.cpus_per_training.is_finite() && self.cpus_per_training > 0.0 && self.cpus_per_training <= 1024.0) {
            bad.push("cpus_per_training must be above 0 and at most 1024".into());
        }
        if !(self.poll_seconds.is_finite() && (0.05..=60.0).contains(&self.poll_seconds)) {
            bad.push("poll_seconds must be 0.05 to 60".into());
        }
        if !(self.stall_seconds.is_finite() && (10.0..=1e7).contains(&self.stall_seconds)) {
            bad.push("stall_seconds must be 10 to 10000000".into());
        }
        if let Some(a) = &self.address {
            if let Err(e) = Address::parse(a) {
                bad.push(e.to_string());
            }
        }
        InvalidSettings::check(bad).map_err(|e| e.within("[executor]"))
    }

    /// The cluster's address: the configured one, else `$RAY_ADDRESS`, else
    /// [`DEFAULT_ADDRESS`].
    pub fn address(&self) -> Result<Address, RayError> {
        match &self.address {
            Some(a) => Address::parse(a),
            None => match std::env::var(dycot_ray::ADDRESS_VAR).ok().filter(|a| !a.trim().is_empty()) {
                Some(a) => Address::parse(&a),
                None => Address::parse(DEFAULT_ADDRESS),
            },
        }
    }
}

/// Where a caller wants the trainings (`--executor`, `--ray-address`, `--ray-worker`), over
/// a config's `[executor]`, or over a resumed run's (whose recorded address and worker are
/// never used: a run directory does not choose where jobs and the token go, or what the nodes
/// run).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ExecutorChoice {
    /// The executor.
    pub kind: ExecutorKind,
    /// The cluster's address, when given.
    pub address: Option<String>,
    /// The nodes' command for `dycot`, when given.
    pub worker: Option<String>,
}

impl ExecutorChoice {
    /// Puts the choice into `cfg`, keeping its other settings.
    pub fn apply(&self, cfg: &mut ExecutorConfig) {
        cfg.kind = self.kind;
        if let Some(a) = &self.address {
            cfg.address = Some(a.clone());
        }
        if let Some(w) = &self.worker {
            cfg.worker = w.clone();
        }
    }

    /// Takes over the `[executor]` of a resumed run: its retry and polling settings stay, its
    /// address and worker are dropped for the caller's (or the defaults). `None` is refused
    /// for a run that trained on a cluster: the caller names the executor again.
    pub fn resume(choice: Option<&ExecutorChoice>, recorded: &mut ExecutorConfig) -> Result<(), String> {
        match choice {
            None if recorded.kind == ExecutorKind::Ray => Err(
                "this run trained on a Ray cluster: name it again to resume there (--executor ray, with --ray-address and --ray-worker where they are not the defaults; a run directory never chooses them), or pass --executor local".into(),
            ),
            None => Ok(()),
            Some(c) => {
                recorded.address = None;
                recorded.worker = ExecutorConfig::default().worker;
                c.apply(recorded);
                Ok(())
            }
        }
    }
}

impl ExecutorConfig {
    /// The flags that resume a run on this executor (empty for `local`).
    pub fn resume_flags(&self) -> String {
        if self.kind == ExecutorKind::Local {
            return String::new();
        }
        let shown = |s: &str| dycot_interface::text::escape_controls(s, false);
        let mut f = String::from(" --executor ray");
        if let Some(a) = &self.address {
            f.push_str(&format!(" --ray-address {}", shown(a)));
        }
        if self.worker != ExecutorConfig::default().worker {
            f.push_str(&format!(" --ray-worker {}", shown(&self.worker)));
        }
        f
    }
}

#[cfg(test)]
mod tests;
