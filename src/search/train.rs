//! Step 5 of an iteration: PPO on every usable candidate at once, on the run's executor (this
//! process, or one Ray job per candidate), each result written as it lands, so a resumed run
//! trains only what had not finished.

use super::*;
use crate::executor::ray::{RayExecutor, RemoteOutcome, RemoteTraining};
use crate::executor::wire::TrainSummary;
use crate::run::RunError;
use crate::tensorboard::EventLog;
use dycot_ppo::{TrainEvent, TrainedPolicy};

/// A candidate's training, ready to run.
struct Pending {
    index: usize,
    reward: RewardSource,
    /// The module's bytes and components, for a cluster job.
    module: Option<(Arc<Vec<u8>>, Vec<String>)>,
    config: PpoConfig,
}

/// How a training ended, wherever it ran.
enum Finished {
    Trained { summary: TrainSummary, policy: Option<Box<TrainedPolicy>>, failed: Vec<String> },
    Failed { message: String, failed: Vec<String> },
}

impl Search {
    /// Step 5: trains the usable candidates concurrently; each result is written as it lands.
    pub(super) async fn train(&self, k: u32, idir: &Path, cands: &mut [Candidate]) -> Result<()> {
        let mut pending = Vec::new();
        for c in cands.iter_mut() {
            if let Some(t) = self
                .dir
                .read_json::<TrainOutcome>(RunFile::Training(k, c.index))
                .map_err(|e| RunError::State(format!("{e} (delete it to redo that training)")))?
            {
                c.train = Some(t);
                continue;
            }
            let (reward, module) = if c.origin == Origin::Builtin {
                (RewardSource::Builtin, None)
            } else {
                let Some(src) = &c.snippet else { continue };
                let snippet = Snippet { lang: c.lang, source: src.clone() };
                let compiled = self
                    .ctx
                    .compiler
                    .compile(&snippet, self.env)
                    .map_err(|error| SearchError::Sandbox { what: "recompiling a checked candidate", error })?;
                let module = self
                    .ctx
                    .sandbox
                    .load(&compiled, self.env)
                    .map_err(|error| SearchError::Sandbox { what: "loading a checked candidate", error })?;
                (RewardSource::Module(module), Some((compiled.wasm.clone(), compiled.components.clone())))
            };
            let seed = self.train_seed(k, c);
            let config = PpoConfig { total_timesteps: self.cfg.search.train_steps, seed, ..self.cfg.ppo.clone() };
            pending.push(Pending { index: c.index as usize, reward, module, config });
        }
        if pending.is_empty() {
            return Ok(());
        }
        let total = self.cfg.search.train_steps;
        let started = Instant::now();
        match &self.executor {
            None => {
                self.say(format!("  train: {} candidates x {total} steps", pending.len()));
                for (i, fin) in self.train_local(k, pending).await? {
                    self.record(k, idir, &mut cands[i], fin)?;
                }
            }
            Some(ray) => {
                self.say(format!(
                    "  train: {} candidates x {total} steps on the Ray cluster at {}",
                    pending.len(),
                    ray.address()
                ));
                self.train_remote(ray, k, idir, pending, cands).await?;
            }
        }
        self.say(format!("  train: done in {:.1} s", started.elapsed().as_secs_f64()));
        Ok(())
    }

    /// Trains on this machine's threads, each training logging to its TensorBoard log.
    async fn train_local(&self, k: u32, pending: Vec<Pending>) -> Result<Vec<(usize, Finished)>> {
        let slots: Vec<usize> = pending.iter().map(|p| p.index).collect();
        let logs: Vec<Mutex<Option<EventLog>>> = slots.iter().map(|&j| Mutex::new(self.candidate_log(k, j))).collect();
        let jobs: Vec<TrainJob> =
            pending.into_iter().map(|p| TrainJob { env: self.env, reward: p.reward, config: p.config }).collect();
        let threads = self.cfg.search.train_threads;
        let ctx = self.ctx.clone();
        let total = self.cfg.search.train_steps;
        let shown = slots.clone();
        let results = tokio::task::spawn_blocking(move || {
            let on_event = |job: usize, event: TrainEvent<'_>| {
                let mut log = logs[job].lock().unwrap_or_else(|p| p.into_inner());
                let written = match event {
                    TrainEvent::Eval(p) => {
                        ctx.say(format!(
                            "    candidate {}: {}/{total} steps, fitness {:.1}",
                            shown[job], p.steps, p.fitness_mean
                        ));
                        log.as_mut().map(|l| l.eval(p))
                    }
                    TrainEvent::Update(u) => log.as_mut().map(|l| l.update(u)),
                };
                if let Some(Err(e)) = written {
                    ctx.say(format!("    candidate {}: {e}; its TensorBoard log stops there", shown[job]));
                    *log = None;
                }
            };
            dycot_ppo::train_many_watched(jobs, threads, &on_event)
        })
        .await
        .map_err(|e| SearchError::Host(format!("training pool: {e}")))?;
        Ok(slots
            .into_iter()
            .zip(results)
            .map(|(i, r)| {
                let fin = match r {
                    Ok((report, policy)) => Finished::Trained {
                        summary: TrainSummary::of(&report),
                        policy: Some(Box::new(policy)),
                        failed: Vec::new(),
                    },
                    Err(e) => Finished::Failed { message: e.to_string(), failed: Vec::new() },
                };
                (i, fin)
            })
            .collect())
    }

    /// Trains as one Ray job per candidate; each result is recorded as it lands. A cluster that
    /// stops answering stops the run, resumable.
    async fn train_remote(
        &self,
        ray: &Arc<RayExecutor>,
        k: u32,
        idir: &Path,
        pending: Vec<Pending>,
        cands: &mut [Candidate],
    ) -> Result<()> {
        let total = self.cfg.search.train_steps;
        let mut tasks = tokio::task::JoinSet::new();
        for p in pending {
            let t = RemoteTraining {
                k,
                candidate: p.index as u32,
                env: self.env.id.clone(),
                module: p.module,
                config: p.config,
            };
            let (ray, dir, ctx) = (ray.clone(), self.dir.clone(), self.ctx.clone());
            tasks.spawn(async move {
                let progress = |steps: u64| ctx.say(format!("    candidate {}: {steps}/{total} steps", t.candidate));
                (t.candidate as usize, ray.train(&dir, &t, &progress).await)
            });
        }
        let mut stopped = None;
        while let Some(joined) = tasks.join_next().await {
            let (i, r) = joined.map_err(|e| SearchError::Host(format!("cluster training task: {e}")))?;
            let fin = match r {
                Ok(RemoteOutcome::Trained { summary, policy, failed }) => {
                    // The job's updates and evaluations, in the order they happened.
                    if let Some(mut log) = self.candidate_log(k, i) {
                        let (mut evals, mut failed) = (summary.curve.iter().peekable(), None);
                        for u in &summary.updates {
                            while let Some(p) = evals.next_if(|p| p.steps < u.steps) {
                                failed = failed.or(log.eval(p).err());
                            }
                            failed = failed.or(log.update(u).err());
                        }
                        for p in evals {
                            failed = failed.or(log.eval(p).err());
                        }
                        if let Some(e) = failed {
                            self.say(format!("    candidate {i}: {e}"));
                        }
                    }
                    let policy = policy.and_then(|b| match dycot_ppo::checkpoint::from_bytes(&b) {
                        Ok(p) if p.env == self.env.id => Some(Box::new(p)),
                        Ok(_) | Err(_) => {
                            self.say(format!(
                                "    candidate {i}: the worker's policy checkpoint was refused (not a policy for {})",
                                self.env.id
                            ));
                            None
                        }
                    });
                    Finished::Trained { summary, policy, failed }
                }
                Ok(RemoteOutcome::Refused { reason, failed }) => {
                    Finished::Failed { message: format!("the cluster worker refused the job: {reason}"), failed }
                }
                Ok(RemoteOutcome::GaveUp { failed }) => Finished::Failed {
                    message: format!("every one of the {} cluster jobs failed", failed.len()),
                    failed,
                },
                Err(e) => {
                    stopped.get_or_insert(e);
                    continue;
                }
            };
            self.record(k, idir, &mut cands[i], fin)?;
        }
        match stopped {
            None => Ok(()),
            Some(crate::executor::ray::RemoteError::Run(e)) => Err(e.into()),
            Some(crate::executor::ray::RemoteError::Cluster(e)) => {
                let dir = self.dir.root().display();
                Err(SearchError::Cluster(format!(
                    "{e}\nthe run in {dir} stopped while training iteration {k}; its jobs are recorded, and once the cluster answers, `dycot run --resume {dir}{}{}` finds them again",
                    self.cfg.llm.resume_flags(),
                    self.cfg.executor.resume_flags()
                )))
            }
        }
    }

    /// Writes one finished training (`train-JJ.json`, the policy) and shows it.
    /// The PPO seed of candidate `c` in iteration `k`: the run's seed, or iteration k's with
    /// `search.train_seed_per_iteration`; the human baseline's candidates add their index.
    fn train_seed(&self, k: u32, c: &Candidate) -> u64 {
        let base = if self.cfg.search.train_seed_per_iteration {
            iteration_seed(self.cfg.search.seed, k)
        } else {
            self.cfg.search.seed
        };
        if c.origin == Origin::Builtin {
            base.wrapping_add(u64::from(c.index))
        } else {
            base
        }
    }

    fn record(&self, k: u32, idir: &Path, c: &mut Candidate, fin: Finished) -> Result<()> {
        let seed = Some(self.train_seed(k, c));
        let outcome = match fin {
            Finished::Trained { summary, policy, failed } => {
                if let Some(policy) = &policy {
                    let policy_path = idir.join(format!("policy-{:02}.safetensors", c.index));
                    if let Err(e) = dycot_ppo::checkpoint::save(policy, &policy_path) {
                        self.say(format!("    candidate {}: policy not saved: {e}", c.index));
                    }
                }
                let kept = dycot_ppo::kept_point(&summary.curve, summary.policy_steps);
                let (fitness, fitness_std, success_rate) = match (&summary.test, kept) {
                    (Some(t), _) => (t.fitness_mean, t.fitness_std, t.success_rate),
                    (None, Some(p)) => (p.fitness_mean, p.fitness_std, p.success_rate),
                    (None, None) => (self.state.random_fitness, 0.0, 0.0),
                };
                let earlier = kept.filter(|p| Some(p.steps) != summary.curve.last().map(|l| l.steps));
                TrainOutcome {
                    fitness,
                    fitness_std,
                    success_rate,
                    best_fitness: summary.curve.iter().map(|p| p.fitness_mean).fold(f64::NEG_INFINITY, f64::max),
                    steps_to_threshold: summary.steps_to_threshold,
                    steps: summary.steps,
                    wall_seconds: summary.wall_seconds,
                    score: normalise(self.env, self.state.random_fitness, fitness),
                    policy_steps: earlier.map(|p| p.steps),
                    test: summary.test,
                    curve: summary.curve,
                    error: summary.error,
                    failed_attempts: failed,
                    seed,
                }
            }
            Finished::Failed { message, failed } => TrainOutcome {
                fitness: f64::NAN,
                fitness_std: 0.0,
                success_rate: 0.0,
                best_fitness: f64::NAN,
                steps_to_threshold: None,
                steps: 0,
                wall_seconds: 0.0,
                curve: Vec::new(),
                error: Some(TrainError { step: 0, kind: FailureKind::Training, message }),
                score: 0.0,
                failed_attempts: failed,
                seed,
                policy_steps: None,
                test: None,
            },
        };
        for reason in &outcome.failed_attempts {
            self.say(format!("    candidate {}: an attempt failed: {reason}", c.index));
        }
        match &outcome.error {
            Some(e) => self.say(format!("    candidate {}: {e}", c.index)),
            None => self.say(format!(
                "    candidate {}: fitness {:.1} (success {:.0}%)",
                c.index,
                outcome.fitness,
                outcome.success_rate * 100.0
            )),
        }
        self.dir.event("trained", serde_json::json!({"k": k, "candidate": c.index, "fitness": outcome.fitness, "success_rate": outcome.success_rate, "error": outcome.error, "failed_attempts": outcome.failed_attempts}));
        self.dir.write_json(&idir.join(format!("train-{:02}.json", c.index)), &outcome)?;
        c.train = Some(outcome);
        Ok(())
    }
}

/// The training seed of iteration `k` when seeds are drawn per iteration: SplitMix64 of the
/// run's seed and `k` (every candidate of one iteration trains on the same seed).
pub(crate) fn iteration_seed(seed: u64, k: u32) -> u64 {
    let mut z = seed.wrapping_add(u64::from(k).wrapping_add(1).wrapping_mul(0x9E37_79B9_7F4A_7C15));
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

#[cfg(test)]
mod tests {
    use super::iteration_seed;

    #[test]
    fn iteration_seeds_differ_per_iteration_and_run_and_repeat() {
        let seeds: Vec<u64> = (0..8).map(|k| iteration_seed(0, k)).collect();
        let mut unique = seeds.clone();
        unique.sort_unstable();
        unique.dedup();
        assert_eq!(unique.len(), seeds.len(), "{seeds:?}");
        assert_ne!(iteration_seed(0, 1), iteration_seed(1, 1));
        assert_eq!(iteration_seed(7, 3), iteration_seed(7, 3));
    }
}
