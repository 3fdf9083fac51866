//! Step 5b of an iteration: Repair for rewards that fail during PPO training.
//!
//! The sandbox checks and the fuzzer see a few thousand transitions; training sees many more,
//! and a reward can trap, run out of fuel or memory, or return NaN in a state only a learning
//! policy reaches. Such a failure ends that training at step N
//! ([`dycot_ppo::TrainFailure`]). With `search.repair_after_training` (on by default) the
//! candidate then goes back through the candidate worker's state machine at
//! [`Step::Repair`], with the repairs it has left, its last attempt carrying the failure and
//! the step; a reward the repair fixes is trained again from scratch, one it cannot fix keeps
//! the failed training as its result.
//!
//! On disk the order makes a resumed run exact: the failed training's files go first, then
//! the iteration's candidate checkpoint is rewritten with the repaired candidate, then the
//! new training writes its own file. A run killed in between resumes from what the last
//! completed write says.

use super::*;

impl Search {
    /// The Code job of candidate `j` of iteration `k` as [`Search::iteration`] builds it: the
    /// iteration's plan and plan text, the previous iteration's best formulas, and (Eureka)
    /// the reward reflection.
    pub(super) fn code_job(&self, k: u32, j: u32, model: &str, it: &Iteration, reflection: &str) -> CodeJob {
        let prev = self.state.iterations.last();
        CodeJob {
            k,
            j,
            model: model.to_string(),
            temperature: it.temperature,
            mode: it.mode,
            method: self.cfg.search.method,
            plan: it.plan.clone(),
            analysis_content: it.analysis_content.clone().unwrap_or_default(),
            previous: prev.and_then(|p| p.best_candidate()).and_then(|c| c.lines.clone()),
            reflection: reflection.to_string(),
        }
    }

    /// Whether candidate `c`'s training failed in its reward and it has repairs left.
    fn repairable_after_training(&self, c: &Candidate) -> bool {
        let failed_in_reward =
            c.train.as_ref().and_then(|t| t.error.as_ref()).is_some_and(|e| matches!(e.kind, FailureKind::Sandbox(_)));
        let used = c.attempts.iter().filter(|a| a.by.stage == Stage::Repair).count();
        self.cfg.search.repair_after_training
            && matches!(self.cfg.search.method, Method::Dycot | Method::ZeroShot)
            && c.origin != Origin::Builtin
            && c.usable()
            && failed_in_reward
            && used < self.cfg.search.repair_attempts as usize
    }

    /// Repairs and retrains the candidates of iteration `k` whose reward failed in training,
    /// until none is left with a failure and repairs to spend (each round spends at least one
    /// repair of each candidate it takes, so the rounds end).
    pub(super) async fn repair_after_training(
        &self,
        k: u32,
        idir: &Path,
        it: &Iteration,
        candidates: &mut [Candidate],
        models: &mut BTreeMap<Stage, String>,
    ) -> Result<()> {
        loop {
            let due: Vec<usize> =
                (0..candidates.len()).filter(|&i| self.repairable_after_training(&candidates[i])).collect();
            if due.is_empty() {
                return Ok(());
            }
            let code_model = models.get(&Stage::Code).cloned().unwrap_or_default();
            let mut tasks = tokio::task::JoinSet::new();
            for &i in &due {
                let mut c = candidates[i].clone();
                let failed = c.train.take().expect("repairable candidates have trained");
                let e = failed.error.clone().expect("repairable candidates failed");
                let used = c.attempts.iter().filter(|a| a.by.stage == Stage::Repair).count() as u32;
                self.say(format!("    candidate {}: its reward failed at training step {} -> repair", c.index, e.step));
                self.dir.event(
                    "training_failure_to_repair",
                    serde_json::json!({"k": k, "candidate": c.index, "step": e.step, "error_kind": e.kind}),
                );
                if let Some(a) = c.attempts.last_mut() {
                    a.error_kind = Some(e.kind.clone());
                    a.error = Some(format!("during PPO training, at environment step {}: {}", e.step, e.message));
                }
                c.snippet = None;
                c.wasm_hash = None;
                c.components.clear();
                let job = self.code_job(k, c.index, &code_model, it, "");
                let ctx = self.ctx.clone();
                tasks.spawn(async move { (i, failed, ctx.work(c, job, Step::Repair { n: used }).await) });
            }
            while let Some(joined) = tasks.join_next().await {
                let (i, failed, mut c) = joined.map_err(|e| SearchError::Host(format!("a repair task failed: {e}")))?;
                if c.usable() {
                    // The failed training's files go before the checkpoint names the new code.
                    let j = c.index;
                    self.dir.remove(RunFile::Training(k, j))?;
                    self.dir.remove(RunFile::Policy(k, j))?;
                    self.dir.remove(RunFile::Remote(k, j))?;
                } else {
                    self.say(format!("    candidate {}: not repaired; its failed training stands", c.index));
                    c.train = Some(failed);
                }
                candidates[i] = c;
            }
            if let Some(m) = self.ctx.repair_model.lock().unwrap_or_else(|p| p.into_inner()).clone() {
                models.insert(Stage::Repair, m);
            }
            self.stop_if_unreachable(Stage::Repair)?;
            let checkpoint = CodeCheckpoint {
                models: models.clone(),
                plan: it.plan.clone(),
                analysis_content: it.analysis_content.clone(),
                candidates: candidates.iter().cloned().map(|c| Candidate { train: None, ..c }).collect(),
            };
            self.dir.write_json(&idir.join("candidates.json"), &checkpoint)?;
            self.train(k, idir, candidates).await?;
        }
    }
}
