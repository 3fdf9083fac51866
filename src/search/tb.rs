//! The search's TensorBoard logs (see [`crate::tensorboard`]): each candidate's training in
//! `tb/iter-KK/candidate-JJ/`, the search's own record in `tb/search/`. A log that cannot be
//! written is said once and left out; it never stops a run.

use std::time::{Duration, Instant};

use dycot_ppo::TrainEvent;
use serde_json::json;

use super::Search;
use crate::run::Iteration;
use crate::tensorboard::EventLog;

impl Search {
    /// A fresh log for candidate `j`'s training in iteration `k` (an earlier, unfinished
    /// attempt's log is replaced). Its checkpoints, and its updates at most once a second, are
    /// also `train_progress` events of the run (what the dashboard draws the curve from).
    pub(super) fn candidate_log(&self, k: u32, j: usize) -> Option<EventLog> {
        let made = self
            .dir
            .tb_dir(&[&format!("iter-{k:02}"), &format!("candidate-{j:02}")])
            .map_err(|e| e.to_string())
            .and_then(|d| EventLog::create(&d, true).map_err(|e| e.to_string()));
        let (dir, total) = (self.dir.clone(), self.cfg.search.train_steps);
        let mut last = None::<Instant>;
        let watcher = move |e: TrainEvent<'_>| match e {
            TrainEvent::Eval(p) => {
                dir.event(
                    "train_progress",
                    json!({"k": k, "candidate": j, "steps": p.steps, "total": total, "point": p}),
                );
            }
            TrainEvent::Update(u) if last.is_none_or(|t| t.elapsed() >= Duration::from_secs(1)) => {
                last = Some(Instant::now());
                dir.event("train_progress", json!({"k": k, "candidate": j, "steps": u.steps, "total": total}));
            }
            TrainEvent::Update(_) => {}
        };
        made.map(|log| log.watched(Box::new(watcher)))
            .map_err(|e| self.say(format!("    candidate {j}: no TensorBoard log: {e}")))
            .ok()
    }

    /// Iteration `k`'s record in `tb/search/` at step `k`: `T_k`, `H_k`, `C_k`, the best
    /// fitness, each trained candidate's fitness and each stage's model (text). A resumed run
    /// adds its iterations in a file of its own beside the earlier ones.
    pub(super) fn log_iteration(&self, it: &Iteration) {
        let step = u64::from(it.k);
        let mut scalars = vec![
            ("search/temperature".to_string(), it.temperature),
            ("search/entropy".to_string(), it.entropy),
            ("search/confidence".to_string(), it.confidence),
        ];
        if let Some(best) = it.best_candidate().and_then(|c| c.fitness()) {
            scalars.push(("search/best_fitness".into(), best));
        }
        for c in &it.candidates {
            if let Some(t) = c.train.as_ref().filter(|t| t.error.is_none()) {
                scalars.push((format!("search/fitness/candidate_{:02}", c.index), t.fitness));
            }
        }
        let written = self.dir.tb_dir(&["search"]).map_err(|e| e.to_string()).and_then(|d| {
            let mut log = EventLog::create(&d, false).map_err(|e| e.to_string())?;
            log.scalars(step, scalars).map_err(|e| e.to_string())?;
            for (stage, model) in &it.models {
                log.text(step, &format!("search/model/{}", stage.as_str()), model).map_err(|e| e.to_string())?;
            }
            Ok(())
        });
        if let Err(e) = written {
            self.say(format!("  no TensorBoard record of iteration {}: {e}", it.k));
        }
    }
}
