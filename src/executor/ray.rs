//! The `ray` executor: each training is one Ray job, submitted through the Jobs REST API with
//! the compiled module and its settings as the job's package; its result comes back in the
//! job's logs and is read as untrusted input ([`wire::read_logs`]).
//!
//! A training's jobs are recorded in `iter-KK/remote-JJ.json` before each submission, under
//! ids derived from the run, iteration, candidate and attempt, so a resumed run finds the job
//! it had submitted (still running, or finished) instead of submitting it again. A job that
//! fails, is stopped, disappears or sends a result the host refuses is retried up to
//! [`ExecutorConfig::max_attempts`] times, each reason recorded; a cluster that stops answering
//! is an error, and the run stops resumable.

use std::collections::BTreeMap;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use super::wire::{self, Expected, FuzzTask, JobSpec, RewardSpec, Task, TrainSummary, FORMAT, JOB_FILE, MODULE_FILE};
use super::ExecutorConfig;
use crate::fuzz::Finding;
use crate::run::dir::{RunDir, RunFile};
use crate::run::RunError;
use dycot_engine::CompiledReward;
use dycot_envs::EnvDescriptor;
use dycot_ppo::PpoConfig;
use dycot_ray::{JobInfo, JobRequest, JobStatus, JobsClient, Package, RayError, RuntimeEnv, Token};

/// Looks at a job that fail in a row (the cluster not answering) before the run stops.
const MAX_MISSED_LOOKS: u32 = 10;
/// The longest reason recorded for a failed attempt, characters.
const MAX_REASON_CHARS: usize = 1000;

/// Jobs this process submitted and has not seen end, so that Ctrl-C can stop them.
#[derive(Debug, Clone, Default)]
pub struct ActiveJobs(Arc<Mutex<BTreeMap<String, JobsClient>>>);

impl ActiveJobs {
    fn insert(&self, id: &str, client: &JobsClient) {
        self.0.lock().expect("active jobs").insert(id.to_string(), client.clone());
    }

    fn remove(&self, id: &str) {
        self.0.lock().expect("active jobs").remove(id);
    }

    /// Asks the cluster to stop every job still running, all at once and for at most 10 s;
    /// returns how many it stopped.
    pub async fn stop_all(&self) -> usize {
        let jobs: Vec<(String, JobsClient)> =
            std::mem::take(&mut *self.0.lock().expect("active jobs")).into_iter().collect();
        let mut tasks = tokio::task::JoinSet::new();
        for (id, client) in jobs {
            tasks.spawn(async move { matches!(client.stop(&id).await, Ok(true)) });
        }
        let mut stopped = 0;
        let _ = tokio::time::timeout(Duration::from_secs(10), async {
            while let Some(r) = tasks.join_next().await {
                stopped += usize::from(matches!(r, Ok(true)));
            }
        })
        .await;
        stopped
    }
}

/// One training for the cluster.
#[derive(Debug, Clone)]
pub struct RemoteTraining {
    /// Iteration.
    pub k: u32,
    /// Candidate index.
    pub candidate: u32,
    /// Env id.
    pub env: String,
    /// The compiled module and its components; `None`: the env's built-in reward.
    pub module: Option<(Arc<Vec<u8>>, Vec<String>)>,
    /// Settings, budget and seed included.
    pub config: PpoConfig,
}

/// How a remote training ended.
#[derive(Debug, Clone)]
pub enum RemoteOutcome {
    /// A job trained it.
    Trained {
        /// The result.
        summary: TrainSummary,
        /// The policy checkpoint as the worker sent it (validate it before use).
        policy: Option<Vec<u8>>,
        /// Reasons of the attempts that failed before.
        failed: Vec<String>,
    },
    /// The worker refused the job (its module did not validate there, or its settings).
    Refused {
        /// The worker's reason.
        reason: String,
        /// Reasons of the attempts that failed before.
        failed: Vec<String>,
    },
    /// Every attempt failed.
    GaveUp {
        /// The reason of each attempt.
        failed: Vec<String>,
    },
}

/// The cluster's jobs of one training, as `iter-KK/remote-JJ.json` records them.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct Record {
    /// The run's part of the job ids: 16 hex digits, drawn when the record is made.
    run: String,
    /// SHA-256 of the module the jobs train on (`None`: the built-in reward); a record of
    /// another module is not this training's.
    module: Option<String>,
    /// Attempts in order: `None` while a job may still run, else why it ended (`trained` for
    /// the one that did).
    attempts: Vec<Option<String>>,
}

impl Record {
    fn job_id(&self, k: u32, candidate: u32, attempt: usize) -> String {
        format!("dycot-{}-k{k:02}-c{candidate:02}-a{attempt}", self.run)
    }

    fn check(&self, max_attempts: u32) -> Result<(), String> {
        if self.run.len() != 16 || !self.run.bytes().all(|b| b.is_ascii_hexdigit()) {
            return Err("its run id is not 16 hex digits".into());
        }
        if self.attempts.len() > max_attempts.max(20) as usize {
            return Err("it records more attempts than any run makes".into());
        }
        if self.attempts.iter().flatten().any(|r| r.chars().count() > MAX_REASON_CHARS) {
            return Err("a reason is over its length".into());
        }
        Ok(())
    }

    fn failed(&self) -> Vec<String> {
        let shown = |r: &String| dycot_interface::text::escape_controls(r, false);
        self.attempts.iter().flatten().filter(|r| *r != "trained").map(shown).collect()
    }
}

/// How one job ended.
enum JobEnd {
    Trained(TrainSummary, Option<Vec<u8>>),
    Fuzzed(Vec<Finding>),
    Refused(String),
    Failed(String),
}

/// The `ray` executor: a connection to the cluster and the settings.
#[derive(Debug, Clone)]
pub struct RayExecutor {
    client: JobsClient,
    cfg: ExecutorConfig,
    active: ActiveJobs,
    /// Bounds how many jobs' logs are held and parsed at once.
    reading: Arc<tokio::sync::Semaphore>,
    /// Whether the token goes over plain HTTP to another host.
    exposed: bool,
}

impl RayExecutor {
    /// Connects to the configured cluster (checking that its Jobs API answers); jobs it submits
    /// are tracked in `active`.
    pub async fn connect(cfg: &ExecutorConfig, active: ActiveJobs) -> Result<RayExecutor, RayError> {
        let address = cfg.address()?;
        let token = Token::from_env()?;
        let exposed = token.is_some() && address.is_plain_http_to_another_host();
        let client = JobsClient::new(address, token)?;
        client.version().await?;
        let reading = Arc::new(tokio::sync::Semaphore::new(2));
        Ok(RayExecutor { client, cfg: cfg.clone(), active, reading, exposed })
    }

    /// A warning for the user when the cluster's token travels unencrypted to another host.
    pub fn warning(&self) -> Option<String> {
        self.exposed.then(|| {
            format!(
                "warning: the Ray token goes to {} over plain HTTP; put the dashboard behind TLS (https://) or reach it through an SSH tunnel or a port-forward to 127.0.0.1",
                self.client.address()
            )
        })
    }

    /// The cluster's address.
    pub fn address(&self) -> String {
        self.client.address().to_string()
    }

    /// Trains `t` on the cluster, reattaching to the job a killed run had submitted. Calls
    /// `progress(steps)` as evaluation checkpoints come in. An error means the cluster stopped
    /// answering (or the run directory failed): the record keeps the job for `--resume`.
    pub async fn train(
        &self,
        dir: &RunDir,
        t: &RemoteTraining,
        progress: &(dyn Fn(u64) + Send + Sync),
    ) -> Result<RemoteOutcome, RemoteError> {
        let env = dycot_envs::descriptor(&t.env)
            .ok_or_else(|| RunError::State(format!("`{}` is not a built-in env", dycot_envs::shown_id(&t.env))))?;
        let path = dir.iter_dir(t.k)?.join(format!("remote-{:02}.json", t.candidate));
        let module = t.module.as_ref().map(|(wasm, _)| hex::encode(Sha256::digest(wasm.as_slice())));
        let fresh =
            || Record { run: format!("{:016x}", rand::random::<u64>()), module: module.clone(), attempts: Vec::new() };
        let mut rec = match dir.read_json::<Record>(RunFile::Remote(t.k, t.candidate))? {
            Some(r) => {
                r.check(self.cfg.max_attempts).map_err(|e| {
                    RunError::State(format!(
                        "{}: {e} (delete it to train again)",
                        RunFile::Remote(t.k, t.candidate).shown(dir.root())
                    ))
                })?;
                // Jobs of another module (the candidate was generated again) are not this one's.
                if r.module == module {
                    r
                } else {
                    fresh()
                }
            }
            None => fresh(),
        };
        loop {
            let (attempt, fresh) = match rec.attempts.last() {
                // A job that may still run, or the one that trained (its train-JJ.json was not
                // written): follow it again rather than submit another.
                Some(None) => (rec.attempts.len() - 1, false),
                Some(Some(r)) if r == "trained" => (rec.attempts.len() - 1, false),
                _ if rec.attempts.len() >= self.cfg.max_attempts as usize => {
                    return Ok(RemoteOutcome::GaveUp { failed: rec.failed() })
                }
                _ => {
                    rec.attempts.push(None);
                    dir.write_json(&path, &rec)?;
                    (rec.attempts.len() - 1, true)
                }
            };
            let id = rec.job_id(t.k, t.candidate, attempt);
            self.active.insert(&id, &self.client);
            let job = Job {
                env,
                module: t.module.as_ref().map(|(wasm, components)| (wasm.as_slice(), components.as_slice())),
                task: Task::Train { ppo: t.config.clone() },
                steps: t.config.total_timesteps,
                lines: 0,
                labels: vec![("iteration".into(), t.k.to_string()), ("candidate".into(), t.candidate.to_string())],
                stall: Duration::from_secs_f64(self.cfg.stall_seconds),
            };
            let end = self.run_job(&id, &job, fresh, progress).await;
            self.active.remove(&id);
            let short = |r: &str| r.chars().take(MAX_REASON_CHARS - 200).collect::<String>();
            let (recorded, outcome) = match end? {
                JobEnd::Trained(summary, policy) => {
                    ("trained".to_string(), Some(RemoteOutcome::Trained { summary, policy, failed: rec.failed() }))
                }
                JobEnd::Refused(reason) => (
                    format!("job {id}: the worker refused it: {}", short(&reason)),
                    Some(RemoteOutcome::Refused { reason, failed: rec.failed() }),
                ),
                JobEnd::Fuzzed(_) => (format!("job {id}: a fuzz result for a training"), None),
                JobEnd::Failed(reason) => (format!("job {id}: {}", short(&reason)), None),
            };
            rec.attempts[attempt] = Some(recorded);
            dir.write_json(&path, &rec)?;
            if let Some(o) = outcome {
                return Ok(o);
            }
        }
    }

    /// Submits job `id` unless the cluster has it, then follows it to its end. A `fresh`
    /// attempt's id must be new to the cluster: a job already there was not submitted by this
    /// run, and is not adopted.
    async fn run_job(
        &self,
        id: &str,
        job: &Job<'_>,
        fresh: bool,
        progress: &(dyn Fn(u64) + Send + Sync),
    ) -> Result<JobEnd, RayError> {
        match self.client.job(id).await? {
            None => self.submit(id, job).await?,
            Some(_) if fresh => {
                return Ok(JobEnd::Failed("a job with this id that this run did not submit is on the cluster".into()))
            }
            Some(_) => {}
        }
        let want = Expected { job: id, env: job.env, steps: job.steps, lines: job.lines };
        let poll = Duration::from_secs_f64(self.cfg.poll_seconds);
        let (mut missed, mut shown) = (0, 0);
        let stall = job.stall;
        let (mut last_news, mut was_pending) = (std::time::Instant::now(), true);
        loop {
            tokio::time::sleep(poll).await;
            let looked = async {
                let info = self.client.job(id).await?;
                let reading = match &info {
                    Some(i) if i.status != JobStatus::Pending => {
                        let _permit = self.reading.acquire().await.expect("the semaphore is never closed");
                        let logs = self.client.logs(id).await?;
                        Some(wire::read_logs(&logs, want, i.status.is_terminal()))
                    }
                    _ => None,
                };
                Ok::<_, RayError>((info, reading))
            };
            let (info, reading) = match looked.await {
                Ok(l) => {
                    missed = 0;
                    l
                }
                Err(e) if e.is_transient() && missed + 1 < MAX_MISSED_LOOKS => {
                    missed += 1;
                    continue;
                }
                // Answers about this job that cannot be used (logs over their cap, a status
                // that is not one) fail the attempt; the cluster itself still answers.
                Err(e @ RayError::Malformed { .. }) => {
                    let _ = self.client.stop(id).await;
                    return Ok(JobEnd::Failed(format!("its answers were refused: {e}")));
                }
                Err(e) => return Err(e),
            };
            let Some(info) = info else { return Ok(JobEnd::Failed("the cluster lost the job".into())) };
            let reading = match reading.transpose() {
                Ok(r) => r.unwrap_or_default(),
                Err(e) => {
                    let _ = self.client.stop(id).await;
                    return Ok(JobEnd::Failed(format!("its result was refused: {e}")));
                }
            };
            if reading.steps > shown {
                shown = reading.steps;
                progress(shown);
                last_news = std::time::Instant::now();
            }
            if let Some((summary, policy)) = reading.done {
                return Ok(JobEnd::Trained(summary, policy));
            }
            if let Some(findings) = reading.fuzzed {
                return Ok(JobEnd::Fuzzed(findings));
            }
            if let Some(reason) = reading.refused {
                return Ok(JobEnd::Refused(reason));
            }
            if info.status.is_terminal() {
                return Ok(JobEnd::Failed(ended(&info)));
            }
            // The clock runs while the job runs: waiting for CPUs (behind this run's own
            // trainings, say) is not a stall.
            if info.status == JobStatus::Pending {
                last_news = std::time::Instant::now();
            } else if was_pending {
                was_pending = false;
                last_news = std::time::Instant::now();
            }
            if last_news.elapsed() > stall {
                let _ = self.client.stop(id).await;
                return Ok(JobEnd::Failed(format!(
                    "it sent no result for {:.0} s and was stopped",
                    stall.as_secs_f64()
                )));
            }
        }
    }

    /// Uploads the job's package and submits it.
    async fn submit(&self, id: &str, job: &Job<'_>) -> Result<(), RayError> {
        let reward = match job.module {
            Some((wasm, components)) => {
                RewardSpec::Module { sha256: hex::encode(Sha256::digest(wasm)), components: components.to_vec() }
            }
            None => RewardSpec::Builtin,
        };
        let spec =
            JobSpec { format: FORMAT, job: id.to_string(), env: job.env.id.clone(), reward, task: job.task.clone() };
        let spec = serde_json::to_vec_pretty(&spec).expect("a job spec serialises");
        let mut files: Vec<(&str, &[u8])> = vec![(JOB_FILE, &spec)];
        if let Some((wasm, _)) = job.module {
            files.push((MODULE_FILE, wasm));
        }
        let package = Package::zip(&files);
        let working_dir = self.client.upload(&package).await?;
        let mut metadata = BTreeMap::from([
            ("dycot_job".to_string(), id.to_string()),
            ("env".to_string(), job.env.id.clone()),
            ("task".to_string(), if matches!(job.task, Task::Fuzz(_)) { "fuzz" } else { "train" }.to_string()),
        ]);
        metadata.extend(job.labels.iter().cloned());
        self.client
            .submit(&JobRequest {
                entrypoint: format!("{} worker --job-dir .", self.cfg.worker),
                submission_id: id.to_string(),
                runtime_env: RuntimeEnv { working_dir, env_vars: BTreeMap::new() },
                metadata,
                entrypoint_num_cpus: self.cfg.cpus_per_training,
            })
            .await
    }

    /// Fuzzes a candidate's compiled module on the cluster for `seconds` (stopping at the
    /// first finding), as one job tried up to `max_attempts` times. Fuzz passes are not
    /// recorded: a resumed run fuzzes again. The error says why no pass ran.
    pub async fn fuzz(
        &self,
        env: &'static EnvDescriptor,
        compiled: &CompiledReward,
        seconds: f64,
        seed: u64,
        alignment_floor: f64,
    ) -> Result<Vec<Finding>, String> {
        let task = Task::Fuzz(FuzzTask {
            seconds,
            seed,
            alignment_floor,
            lang: compiled.lang,
            first_line: compiled.line_map.first_line,
            lines: compiled.line_map.lines,
            has_state: compiled.has_state,
        });
        let job = Job {
            env,
            module: Some((compiled.wasm.as_slice(), &compiled.components)),
            task,
            steps: 0,
            lines: compiled.line_map.lines,
            labels: Vec::new(),
            // A fuzz pass is silent until it ends.
            stall: Duration::from_secs_f64(self.cfg.stall_seconds.max(seconds + 120.0)),
        };
        let run = format!("{:016x}", rand::random::<u64>());
        let mut failed = Vec::new();
        for attempt in 0..self.cfg.max_attempts {
            let id = format!("dycot-{run}-fuzz-a{attempt}");
            self.active.insert(&id, &self.client);
            let end = self.run_job(&id, &job, true, &|_| {}).await;
            self.active.remove(&id);
            match end.map_err(|e| e.to_string())? {
                JobEnd::Fuzzed(findings) => return Ok(findings),
                JobEnd::Refused(reason) => return Err(format!("the worker refused it: {reason}")),
                JobEnd::Trained(..) => failed.push(format!("job {id}: a training result for a fuzz pass")),
                JobEnd::Failed(reason) => failed.push(format!("job {id}: {reason}")),
            }
        }
        Err(failed.join("; "))
    }
}

/// What one job runs, and what its results must fit.
struct Job<'a> {
    env: &'static EnvDescriptor,
    /// The module's bytes and components; `None`: the built-in reward.
    module: Option<(&'a [u8], &'a [String])>,
    task: Task,
    /// A training's budget (0 for a fuzz pass).
    steps: u64,
    /// The snippet's line count (findings' lines).
    lines: u32,
    /// Metadata beside the job's id, env and task.
    labels: Vec<(String, String)>,
    /// How long it may run without news before it is stopped.
    stall: Duration,
}

/// Why an ended job gave no result, in the cluster's words (escaped, shortened).
fn ended(info: &JobInfo) -> String {
    let mut s = match info.status {
        JobStatus::Stopped => "the job was stopped".to_string(),
        JobStatus::Succeeded => "the job ended without a result".to_string(),
        _ => "the job failed".to_string(),
    };
    if let Some(code) = info.driver_exit_code {
        s.push_str(&format!(" (exit status {code})"));
    }
    if let Some(t) = &info.error_type {
        s.push_str(&format!(
            " [{}]",
            dycot_interface::text::escape_controls(&t.chars().take(80).collect::<String>(), false)
        ));
    }
    if let Some(m) = info.message.as_deref().map(str::trim).filter(|m| !m.is_empty()) {
        let m: String = m.chars().take(300).collect();
        s.push_str(&format!(": {}", dycot_interface::text::escape_controls(&m, false)));
    }
    s
}

/// Why a remote training could not be followed to its end.
#[derive(Debug, thiserror::Error)]
pub enum RemoteError {
    /// The cluster did not answer, or refused a request.
    #[error(transparent)]
    Cluster(#[from] RayError),
    /// The run directory.
    #[error(transparent)]
    Run(#[from] RunError),
}

impl From<dycot_interface::untrusted::FileError> for RemoteError {
    fn from(e: dycot_interface::untrusted::FileError) -> Self {
        RemoteError::Run(RunError::File(e))
    }
}
