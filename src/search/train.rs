//! Step 5 of an iteration: PPO on every usable candidate at once, each result written as it
//! lands, so a resumed run trains only what had not finished.

use super::*;
use crate::run::RunError;

impl Search {
    /// Step 5: trains the usable candidates concurrently; each result is written as it lands.
    pub(super) async fn train(&self, k: u32, idir: &Path, cands: &mut [Candidate]) -> Result<()> {
        let mut jobs = Vec::new();
        let mut slots = Vec::new();
        for c in cands.iter_mut() {
            let path = idir.join(format!("train-{:02}.json", c.index));
            if let Some(t) = self
                .dir
                .read_json::<TrainOutcome>(RunFile::Training(k, c.index))
                .map_err(|e| RunError::State(format!("{e} (delete it to redo that training)")))?
            {
                c.train = Some(t);
                continue;
            }
            let reward = if c.origin == Origin::Builtin {
                RewardSource::Builtin
            } else {
                let Some(src) = &c.snippet else { continue };
                let snippet = Snippet { lang: c.lang, source: src.clone() };
                let compiled = self
                    .ctx
                    .compiler
                    .compile(&snippet, self.env)
                    .map_err(|error| SearchError::Sandbox { what: "recompiling a checked candidate", error })?;
                RewardSource::Module(
                    self.ctx
                        .sandbox
                        .load(&compiled, self.env)
                        .map_err(|error| SearchError::Sandbox { what: "loading a checked candidate", error })?,
                )
            };
            let seed = if c.origin == Origin::Builtin {
                self.cfg.search.seed.wrapping_add(u64::from(c.index))
            } else {
                self.cfg.search.seed
            };
            let config = PpoConfig { total_timesteps: self.cfg.search.train_steps, seed, ..self.cfg.ppo.clone() };
            jobs.push(TrainJob { env: self.env, reward, config });
            slots.push((c.index as usize, path));
        }
        if jobs.is_empty() {
            return Ok(());
        }
        self.say(format!("  train: {} candidates x {} steps", jobs.len(), self.cfg.search.train_steps));
        let threads = self.cfg.search.train_threads;
        let started = Instant::now();
        let results = tokio::task::spawn_blocking(move || dycot_ppo::train_many(jobs, threads))
            .await
            .map_err(|e| SearchError::Host(format!("training pool: {e}")))?;
        for ((i, path), r) in slots.into_iter().zip(results) {
            let c = &mut cands[i];
            let outcome = match r {
                Ok((report, policy)) => {
                    let policy_path = idir.join(format!("policy-{:02}.safetensors", c.index));
                    if let Err(e) = dycot_ppo::checkpoint::save(&policy, &policy_path) {
                        self.say(format!("    candidate {}: policy not saved: {e}", c.index));
                    }
                    let last = report.curve.last();
                    let fitness = last.map_or(self.state.random_fitness, |p| p.fitness_mean);
                    TrainOutcome {
                        fitness,
                        fitness_std: last.map_or(0.0, |p| p.fitness_std),
                        success_rate: last.map_or(0.0, |p| p.success_rate),
                        best_fitness: report.curve.iter().map(|p| p.fitness_mean).fold(f64::NEG_INFINITY, f64::max),
                        steps_to_threshold: report.steps_to_threshold,
                        steps: report.steps,
                        wall_seconds: report.wall_seconds,
                        curve: report.curve.clone(),
                        error: report.error.as_ref().map(TrainError::from),
                        score: normalise(self.env, self.state.random_fitness, fitness),
                    }
                }
                Err(e) => TrainOutcome {
                    fitness: f64::NAN,
                    fitness_std: 0.0,
                    success_rate: 0.0,
                    best_fitness: f64::NAN,
                    steps_to_threshold: None,
                    steps: 0,
                    wall_seconds: 0.0,
                    curve: Vec::new(),
                    error: Some(TrainError { step: 0, kind: FailureKind::Training, message: e.to_string() }),
                    score: 0.0,
                },
            };
            match &outcome.error {
                Some(e) => self.say(format!("    candidate {}: {e}", c.index)),
                None => self.say(format!(
                    "    candidate {}: fitness {:.1} (success {:.0}%)",
                    c.index,
                    outcome.fitness,
                    outcome.success_rate * 100.0
                )),
            }
            self.dir.event("trained", serde_json::json!({"k": k, "candidate": c.index, "fitness": outcome.fitness, "success_rate": outcome.success_rate, "error": outcome.error}));
            self.dir.write_json(&path, &outcome)?;
            c.train = Some(outcome);
        }
        self.say(format!("  train: done in {:.1} s", started.elapsed().as_secs_f64()));
        Ok(())
    }
}
