//! Training jobs: PPO on a stored reward (or the env's built-in one), queued per tenant and
//! run by a bounded pool of blocking workers, with progress, the curve so far, cancellation,
//! and the summary `dycot train --json` prints when finished.

use std::collections::{BTreeMap, VecDeque};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

use serde::Serialize;

use dycot_ppo::reward::RewardSource;
use dycot_ppo::{EvalPoint, PpoConfig};

use super::App;

/// Where a job is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum JobState {
    /// Waiting for a worker.
    Queued,
    /// Training.
    Running,
    /// Trained the whole budget, or stopped by a reward failure (see `summary.error`).
    Finished,
    /// Stopped by `DELETE` (or a shutdown).
    Cancelled,
    /// Could not run (a config the trainer refused).
    Failed,
}

impl JobState {
    /// The name used in metrics.
    pub fn as_str(self) -> &'static str {
        match self {
            JobState::Queued => "queued",
            JobState::Running => "running",
            JobState::Finished => "finished",
            JobState::Cancelled => "cancelled",
            JobState::Failed => "failed",
        }
    }

    fn active(self) -> bool {
        matches!(self, JobState::Queued | JobState::Running)
    }
}

/// What `GET /v1/jobs/{job}` shows.
#[derive(Debug, Clone, Serialize)]
pub struct JobView {
    /// Job id.
    pub job: String,
    /// Env id.
    pub env: String,
    /// `builtin` or the reward id.
    pub reward: String,
    /// Where it is.
    pub state: JobState,
    /// Environment steps done.
    pub steps_done: u64,
    /// The budget.
    pub steps: u64,
    /// Evaluation checkpoints so far.
    pub curve: Vec<EvalPoint>,
    /// The summary `dycot train --json` prints, once finished.
    pub summary: Option<serde_json::Value>,
    /// Why it failed.
    pub error: Option<String>,
}

/// One job.
pub struct Job {
    view: Mutex<JobView>,
    steps_done: AtomicU64,
    stop: AtomicBool,
}

impl Job {
    /// Its current view.
    pub fn view(&self) -> JobView {
        let mut v = self.view.lock().unwrap_or_else(|e| e.into_inner()).clone();
        v.steps_done = v.steps_done.max(self.steps_done.load(Ordering::Relaxed));
        v
    }

    fn set(&self, f: impl FnOnce(&mut JobView)) {
        f(&mut self.view.lock().unwrap_or_else(|e| e.into_inner()));
    }

    /// Asks it to stop (a queued job never starts).
    pub fn cancel(&self) {
        self.stop.store(true, Ordering::Relaxed);
        self.set(|v| {
            if v.state == JobState::Queued {
                v.state = JobState::Cancelled;
            }
        });
    }
}

/// A tenant's jobs: the active ones and the most recent finished ones.
#[derive(Default)]
pub struct TenantJobs {
    jobs: BTreeMap<String, Arc<Job>>,
    finished_order: VecDeque<String>,
}

impl TenantJobs {
    /// A job by id.
    pub fn get(&self, id: &str) -> Option<Arc<Job>> {
        self.jobs.get(id).cloned()
    }

    /// Jobs queued or running.
    pub fn active(&self) -> usize {
        self.jobs.values().filter(|j| j.view().state.active()).count()
    }

    /// Counts by state, added into `into`.
    pub fn count(&self, into: &mut BTreeMap<&'static str, u64>) {
        for j in self.jobs.values() {
            *into.entry(j.view().state.as_str()).or_default() += 1;
        }
    }

    fn forget_old(&mut self, keep: usize) {
        let done: Vec<String> = self
            .jobs
            .iter()
            .filter(|(id, j)| !j.view().state.active() && !self.finished_order.contains(id))
            .map(|(id, _)| id.clone())
            .collect();
        self.finished_order.extend(done);
        while self.finished_order.len() > keep {
            if let Some(id) = self.finished_order.pop_front() {
                self.jobs.remove(&id);
            }
        }
    }
}

/// Queues a training of `env` with `reward` under `cfg` for tenant `t`; returns its id.
pub fn submit(
    app: &Arc<App>,
    t: usize,
    env: &'static dycot_envs::EnvDescriptor,
    reward: RewardSource,
    reward_name: String,
    cfg: PpoConfig,
) -> String {
    let id = {
        use rand::Rng;
        let bytes: [u8; 12] = rand::rng().random();
        hex::encode(bytes)
    };
    let job = Arc::new(Job {
        view: Mutex::new(JobView {
            job: id.clone(),
            env: env.id.clone(),
            reward: reward_name.clone(),
            state: JobState::Queued,
            steps_done: 0,
            steps: cfg.total_timesteps,
            curve: Vec::new(),
            summary: None,
            error: None,
        }),
        steps_done: AtomicU64::new(0),
        stop: AtomicBool::new(false),
    });
    {
        let mut jobs = app.tenants[t].jobs.lock().unwrap_or_else(|e| e.into_inner());
        jobs.forget_old(app.cfg.max_finished_jobs);
        jobs.jobs.insert(id.clone(), job.clone());
    }
    let slots = app.job_slots.clone();
    tokio::spawn(async move {
        let Ok(_permit) = slots.acquire_owned().await else { return };
        if job.stop.load(Ordering::Relaxed) {
            job.set(|v| v.state = JobState::Cancelled);
            return;
        }
        job.set(|v| v.state = JobState::Running);
        let worker = job.clone();
        let done = tokio::task::spawn_blocking(move || {
            let job = worker;
            let mut on_eval = |p: &EvalPoint, _steps: u64| job.set(|v| v.curve.push(p.clone()));
            let mut on_update = |u: &dycot_ppo::UpdateLog| job.steps_done.store(u.steps, Ordering::Relaxed);
            let watch = dycot_ppo::Watch { on_eval: &mut on_eval, on_update: &mut on_update, stop: Some(&job.stop) };
            let trained = dycot_ppo::train_watched(env, &reward, &cfg, watch);
            match trained {
                Ok((report, _policy)) => {
                    let summary = dycot_ppo::TrainSummary::new(env, reward_name, &report);
                    let value = serde_json::to_value(&summary).expect("summary serialises");
                    job.steps_done.store(report.steps, Ordering::Relaxed);
                    job.set(|v| {
                        v.state = if report.interrupted { JobState::Cancelled } else { JobState::Finished };
                        v.summary = Some(value);
                    });
                }
                Err(e) => job.set(|v| {
                    v.state = JobState::Failed;
                    v.error = Some(e.to_string());
                }),
            }
        })
        .await;
        if done.is_err() {
            job.set(|v| {
                v.state = JobState::Failed;
                v.error = Some("the training worker failed".into());
            });
        }
    });
    id
}

/// Stops every job of every tenant (on shutdown).
pub fn stop_all(app: &App) {
    for t in &app.tenants {
        let jobs = t.jobs.lock().unwrap_or_else(|e| e.into_inner());
        for j in jobs.jobs.values() {
            j.cancel();
        }
    }
}
