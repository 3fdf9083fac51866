//! What the dashboard shows of a run, read from its directory: the summary `/state` gives
//! (config, finished iterations, the best candidate, `compare`'s row, and a live summary folded
//! from the event log) and one iteration in full (its candidates with code, attempts, fuzz
//! findings, curves and components), finished (`state.json`) or still running (its stage
//! checkpoints, candidate records and trainings on disk).
//!
//! Every file is read through [`RunFile`] (bounded, no symbolic link followed); what cannot be
//! read is reported in the JSON, never a panic. The text is sent as it is: the page shows it as
//! text, never as markup.

use std::collections::BTreeMap;
use std::os::unix::fs::MetadataExt;
use std::path::Path;
use std::sync::{Arc, Mutex};

use serde::Serialize;
use serde_json::{json, Value};

use crate::human::NoteRecord;
use crate::report::CompareRow;
use crate::run::dir::RunFile;
use crate::run::{Candidate, CodeCheckpoint, Iteration, Plan, RunConfig, State, TrainOutcome};

/// Most candidates per iteration read from their records while the iteration runs.
const MAX_CANDIDATES: u32 = 256;

/// What `state.json` and `config.toml` held when last read.
struct Loaded {
    stamp: (u64, i64, i64, u64, i64, i64),
    state: Option<Arc<State>>,
    state_error: Option<String>,
    config_text: Option<String>,
    config_error: Option<String>,
    candidates: u32,
    compare: Option<CompareRow>,
}

/// A run directory's files, read again only when `state.json` or `config.toml` changed.
pub struct RunFiles {
    dir: std::path::PathBuf,
    cache: Mutex<Option<Arc<Loaded>>>,
}

/// Size and modification time of a run file as opened (no link followed), zeros when missing.
fn stamp_of(dir: &Path, file: RunFile) -> (u64, i64, i64) {
    dycot_interface::files::open_in(dir, &file.rel())
        .and_then(|f| f.metadata().map_err(dycot_interface::files::ReadError::Io))
        .map_or((0, 0, 0), |m| (m.len(), m.mtime(), m.mtime_nsec()))
}

impl RunFiles {
    /// The files of the run in `dir`.
    pub fn new(dir: &Path) -> Self {
        RunFiles { dir: dir.to_path_buf(), cache: Mutex::new(None) }
    }

    fn loaded(&self) -> Arc<Loaded> {
        let (a, b, c) = stamp_of(&self.dir, RunFile::State);
        let (d, e, f) = stamp_of(&self.dir, RunFile::Config);
        let stamp = (a, b, c, d, e, f);
        let mut cache = self.cache.lock().unwrap_or_else(|p| p.into_inner());
        if let Some(l) = cache.as_ref().filter(|l| l.stamp == stamp) {
            return l.clone();
        }
        let (state, state_error) = match RunFile::State.read_json::<State>(&self.dir) {
            Ok(s) => (s.map(Arc::new), None),
            Err(e) => (None, Some(e.to_string())),
        };
        let (config_text, config_error) = match RunFile::Config.read_text(&self.dir) {
            Ok(t) => (Some(t), None),
            Err(e) if e.is_not_found() => (None, None),
            Err(e) => (None, Some(e.to_string())),
        };
        let cfg = RunConfig::load_in(&self.dir).ok();
        let candidates = cfg.as_ref().map_or(0, |c| c.search.candidates.min(MAX_CANDIDATES));
        let compare = state.as_ref().and_then(|_| crate::report::compare_row(&self.dir).ok());
        let loaded = Arc::new(Loaded { stamp, state, state_error, config_text, config_error, candidates, compare });
        *cache = Some(loaded.clone());
        loaded
    }

    /// `compare`'s row of the run, once it has a finished iteration.
    pub fn compare(&self) -> Option<CompareRow> {
        self.loaded().compare.clone()
    }

    /// The run's summary (see the module doc); `events` is its event history.
    pub fn summary(&self, events: &[Value]) -> Value {
        let l = self.loaded();
        let iterations: Vec<Value> = l.state.iter().flat_map(|s| s.iterations.iter()).map(iteration_summary).collect();
        let best = l.state.as_ref().and_then(|s| s.best()).map(|b| {
            json!({"iteration": b.iteration, "candidate": b.index, "fitness": b.fitness(), "model": b.model, "lang": b.lang.as_str(), "snippet": b.snippet})
        });
        json!({
            "dir": self.dir.display().to_string(),
            "name": self.dir.file_name().map_or_else(|| self.dir.display().to_string(), |n| n.to_string_lossy().into_owned()),
            "config": {"toml": l.config_text, "error": l.config_error},
            "state_error": l.state_error,
            "env": l.state.as_ref().map(|s| s.env.clone()),
            "method": l.state.as_ref().map(|s| s.method.as_str()),
            "random_fitness": l.state.as_ref().map(|s| s.random_fitness),
            "finished": l.state.as_ref().is_some_and(|s| s.finished),
            "iterations": iterations,
            "best": best,
            "has_episode": dycot_interface::files::open_in(&self.dir, &RunFile::BestEpisode.rel()).is_ok(),
            "compare": l.compare,
            "live": live(events),
        })
    }

    /// Iteration `k` in full: from `state.json` once finished, else from its files on disk;
    /// `None` when the run has no such iteration yet.
    pub fn iteration(&self, k: u32) -> Option<Value> {
        let l = self.loaded();
        if let Some(it) = l.state.as_ref().and_then(|s| s.iterations.get(k as usize)) {
            let mut v = serde_json::to_value(it).ok()?;
            decorate(&mut v, &it.candidates, it.plan.as_ref());
            v["finished"] = true.into();
            return Some(v);
        }
        let checkpoint = RunFile::Candidates(k).read_json::<CodeCheckpoint>(&self.dir);
        let (models, plan, analysis_content, mut candidates, mut errors) = match checkpoint {
            Ok(Some(c)) => (c.models, c.plan, c.analysis_content, c.candidates, Vec::new()),
            other => {
                let mut errors: Vec<String> = other.err().map(|e| e.to_string()).into_iter().collect();
                let mut found = Vec::new();
                for j in 0..l.candidates {
                    match RunFile::CandidateRecord(k, j).read_json::<Candidate>(&self.dir) {
                        Ok(Some(c)) if c.index == j && c.iteration == k => found.push(c),
                        Ok(_) => {}
                        Err(e) => errors.push(e.to_string()),
                    }
                }
                (BTreeMap::new(), None, None, found, errors)
            }
        };
        let real_dir = std::fs::symlink_metadata(self.dir.join(format!("iter-{k:02}"))).is_ok_and(|m| m.is_dir());
        if candidates.is_empty() && !real_dir {
            return None;
        }
        for c in candidates.iter_mut().filter(|c| c.train.is_none()) {
            match RunFile::Training(k, c.index).read_json::<TrainOutcome>(&self.dir) {
                Ok(t) => c.train = t,
                Err(e) => errors.push(e.to_string()),
            }
        }
        let feedback = match RunFile::Feedback(k).read_json::<NoteRecord>(&self.dir) {
            Ok(r) => r.and_then(|r| r.checked(k).ok()).and_then(|r| r.note),
            Err(e) => {
                errors.push(e.to_string());
                None
            }
        };
        let mut v = json!({
            "k": k, "models": models, "plan": plan, "analysis_content": analysis_content,
            "candidates": candidates, "feedback": feedback, "finished": false, "errors": errors,
        });
        decorate(&mut v, &candidates, plan.as_ref());
        Some(v)
    }
}

/// Adds each candidate's status and its components' contributions (as in the report).
fn decorate(v: &mut Value, candidates: &[Candidate], plan: Option<&Plan>) {
    let Some(list) = v.get_mut("candidates").and_then(Value::as_array_mut) else { return };
    for (cv, c) in list.iter_mut().zip(candidates) {
        cv["status"] = c.status().to_string().into();
        let contributions: Vec<Value> = crate::report::contributions(c, plan)
            .into_iter()
            .map(|(name, weight, contribution)| json!({"name": name, "weight": weight, "contribution": contribution}))
            .collect();
        cv["contributions"] = contributions.into();
    }
}

/// One finished iteration in brief.
fn iteration_summary(it: &Iteration) -> Value {
    let candidates: Vec<Value> = it
        .candidates
        .iter()
        .map(|c| json!({"index": c.index, "status": c.status().to_string(), "fitness": c.fitness(), "model": c.model, "origin": c.origin.as_str()}))
        .collect();
    json!({
        "k": it.k, "mode": it.mode.as_str(), "temperature": it.temperature, "entropy": it.entropy,
        "confidence": it.confidence.is_finite().then_some(it.confidence), "best": it.best,
        "best_fitness": it.best_candidate().and_then(Candidate::fitness), "best_score": it.best_score,
        "models": it.models, "feedback": it.feedback, "seconds": it.seconds,
        "analysis": it.analysis.as_ref().map(|a| json!({"model": a.model, "error": a.error, "improved": a.improved.is_some()})),
        "candidates": candidates,
    })
}

/// One candidate as the events tell it.
#[derive(Debug, Default, Serialize)]
pub struct LiveCandidate {
    /// `generating`, `checking`, `fuzzing`, `repairing`, `usable`, `unusable`, `training`,
    /// `trained`, `failed_in_training`.
    pub state: String,
    /// Training steps done.
    pub steps: u64,
    /// Training steps to do.
    pub total: u64,
    /// Trained fitness.
    pub fitness: Option<f64>,
    /// Fuzzer findings so far.
    pub findings: usize,
    /// The last failure shown (a repair's cause, an unusable verdict, a training failure).
    pub error: Option<String>,
}

/// One iteration as the events tell it.
#[derive(Debug, Default, Serialize)]
pub struct LiveIteration {
    /// `T_k`.
    pub temperature: Option<f64>,
    /// The models named so far, per stage.
    pub models: BTreeMap<String, String>,
    /// Candidates by index.
    pub candidates: BTreeMap<u64, LiveCandidate>,
    /// Its `iteration_end` came.
    pub ended: bool,
    /// The note given for its Analysis.
    pub feedback: Option<String>,
}

/// The run as its events tell it, for scripts.
#[derive(Debug, Default, Serialize)]
pub struct Live {
    /// The last iteration started.
    pub k: Option<u64>,
    /// The run ended (`run_end`).
    pub finished: bool,
    /// The iteration waiting for a person's note.
    pub waiting_feedback: Option<u64>,
    /// Iterations by k.
    pub iterations: BTreeMap<u64, LiveIteration>,
}

/// Folds the events into [`Live`].
pub fn live(events: &[Value]) -> Live {
    let mut live = Live::default();
    let text = |e: &Value, key: &str| e.get(key).and_then(Value::as_str).map(str::to_string);
    for e in events {
        let name = e.get("event").and_then(Value::as_str).unwrap_or("");
        let k = e.get("k").and_then(Value::as_u64);
        match (name, k) {
            ("run_start", _) => live.finished = false,
            ("run_end", _) => live.finished = true,
            ("iteration_start", Some(k)) => {
                live.k = Some(k);
                live.iterations.entry(k).or_default().temperature = e.get("temperature").and_then(Value::as_f64);
            }
            ("iteration_end", Some(k)) => live.iterations.entry(k).or_default().ended = true,
            ("feedback_wait", Some(k)) => live.waiting_feedback = Some(k),
            ("feedback", Some(k)) => {
                live.waiting_feedback = None;
                live.iterations.entry(k).or_default().feedback = text(e, "note");
            }
            ("think" | "analysis", Some(k)) => {
                if let Some(m) = text(e, "model") {
                    live.iterations.entry(k).or_default().models.insert(name.to_string(), m);
                }
            }
            (_, Some(k)) => {
                let Some(j) = e.get("candidate").and_then(Value::as_u64) else { continue };
                let it = live.iterations.entry(k).or_default();
                if name == "repair" {
                    if let Some(m) = text(e, "model") {
                        it.models.insert("repair".into(), m);
                    }
                }
                let c = it.candidates.entry(j).or_default();
                match name {
                    "candidate_stage" => c.state = text(e, "stage").unwrap_or_default(),
                    "repair" => {
                        c.state = "repairing".into();
                        c.error = text(e, "error");
                    }
                    "fuzz_finding" => c.findings += 1,
                    "candidate" => {
                        let usable = e.get("usable").and_then(Value::as_bool).unwrap_or(false);
                        c.state = if usable { "usable" } else { "unusable" }.into();
                        if !usable {
                            c.error = text(e, "status");
                        }
                    }
                    "train_progress" => {
                        c.state = "training".into();
                        c.steps = e.get("steps").and_then(Value::as_u64).unwrap_or(c.steps);
                        c.total = e.get("total").and_then(Value::as_u64).unwrap_or(c.total);
                    }
                    "trained" => {
                        let failed = e.get("error").is_some_and(|v| !v.is_null());
                        c.state = if failed { "failed_in_training" } else { "trained" }.into();
                        c.fitness = e.get("fitness").and_then(Value::as_f64);
                        c.error =
                            failed.then(|| e["error"].get("message").and_then(Value::as_str).unwrap_or("").into());
                    }
                    "training_failure_to_repair" => c.state = "repairing".into(),
                    _ => {}
                }
            }
            _ => {}
        }
    }
    live
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_live_summary_follows_candidates_through_their_stages() {
        let events: Vec<Value> = [
            r#"{"event":"run_start"}"#,
            r#"{"event":"iteration_start","k":0,"temperature":0.7}"#,
            r#"{"event":"candidate_stage","k":0,"candidate":1,"stage":"checking"}"#,
            r#"{"event":"repair","k":0,"candidate":1,"model":"m","error":"line 2: no"}"#,
            r#"{"event":"candidate","k":0,"candidate":0,"usable":false,"status":"failed:compile"}"#,
            r#"{"event":"train_progress","k":0,"candidate":1,"steps":512,"total":1024}"#,
            r#"{"event":"trained","k":0,"candidate":1,"fitness":42.0,"error":null}"#,
            r#"{"event":"feedback_wait","k":0}"#,
        ]
        .iter()
        .map(|s| serde_json::from_str(s).unwrap())
        .collect();
        let l = live(&events);
        let it = &l.iterations[&0];
        assert_eq!((it.candidates[&0].state.as_str(), it.candidates[&1].state.as_str()), ("unusable", "trained"));
        assert_eq!((it.candidates[&1].steps, it.candidates[&1].fitness), (512, Some(42.0)));
        assert_eq!(it.models["repair"], "m");
        assert_eq!(l.waiting_feedback, Some(0));
        assert!(!l.finished);
    }
}
