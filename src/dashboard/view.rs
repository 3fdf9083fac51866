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
/// Most bytes of files one iteration's page reads, all its files together; the files beyond
/// are left out (the JSON names them in `left_out`).
pub const MAX_ITERATION_BYTES: u64 = 32 << 20;
/// Longest text (an answer, code, a diagnostic) an iteration's JSON carries, characters;
/// longer ones are cut, saying so.
pub const MAX_TEXT_CHARS: usize = 64 << 10;
/// Most reward components shown per candidate.
pub const MAX_COMPONENTS_SHOWN: usize = 256;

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

/// Size of a run file as opened (no link followed), 0 when missing.
fn size_of(dir: &Path, file: RunFile) -> u64 {
    stamp_of(dir, file).0
}

/// What one iteration's page may still read.
struct Budget {
    left: u64,
    left_out: Vec<String>,
}

impl Budget {
    /// Whether `file` fits what is left (and takes its size from it); else it is named in
    /// `left_out`.
    fn take(&mut self, dir: &Path, file: RunFile) -> bool {
        let size = size_of(dir, file);
        if size > self.left {
            self.left_out.push(file.rel().display().to_string());
            return false;
        }
        self.left -= size;
        true
    }
}

/// Cuts every string in `v` longer than `max` characters, saying how much was left out.
pub fn clip_texts(v: &mut Value, max: usize) {
    match v {
        Value::String(s) => {
            let n = s.chars().count();
            if n > max {
                *s = format!("{}\n… ({} more characters not shown)", clip(s, max).trim_end_matches('…'), n - max);
            }
        }
        Value::Array(a) => a.iter_mut().for_each(|x| clip_texts(x, max)),
        Value::Object(o) => o.values_mut().for_each(|x| clip_texts(x, max)),
        _ => {}
    }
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

    /// The run's summary (see the module doc); `live` is what its events tell.
    pub fn summary(&self, live: &Live) -> Value {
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
            "has_episode": dycot_interface::files::open_in(&self.dir, &RunFile::BestEpisode.rel())
                .and_then(|f| f.metadata().map_err(dycot_interface::files::ReadError::Io))
                .is_ok_and(|m| m.is_file()),
            "compare": l.compare,
            "live": live,
        })
    }

    /// Iteration `k` in full: from `state.json` once finished, else from its files on disk
    /// (at most [`MAX_ITERATION_BYTES`] of them); texts cut to [`MAX_TEXT_CHARS`]; `None`
    /// when the run has no such iteration yet.
    pub fn iteration(&self, k: u32) -> Option<Value> {
        let mut v = self.iteration_in_full(k)?;
        clip_texts(&mut v, MAX_TEXT_CHARS);
        Some(v)
    }

    fn iteration_in_full(&self, k: u32) -> Option<Value> {
        let l = self.loaded();
        if let Some(it) = l.state.as_ref().and_then(|s| s.iterations.get(k as usize)) {
            let mut v = serde_json::to_value(it).ok()?;
            decorate(&mut v, &it.candidates, it.plan.as_ref());
            v["finished"] = true.into();
            return Some(v);
        }
        let mut budget = Budget { left: MAX_ITERATION_BYTES, left_out: Vec::new() };
        let checkpoint = if budget.take(&self.dir, RunFile::Candidates(k)) {
            RunFile::Candidates(k).read_json::<CodeCheckpoint>(&self.dir)
        } else {
            Ok(None)
        };
        let (models, plan, analysis_content, mut candidates, mut errors) = match checkpoint {
            Ok(Some(c)) => (c.models, c.plan, c.analysis_content, c.candidates, Vec::new()),
            other => {
                let mut errors: Vec<String> = other.err().map(|e| e.to_string()).into_iter().collect();
                let mut found = Vec::new();
                for j in 0..l.candidates {
                    if !budget.take(&self.dir, RunFile::CandidateRecord(k, j)) {
                        continue;
                    }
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
            if !budget.take(&self.dir, RunFile::Training(k, c.index)) {
                continue;
            }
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
        if !budget.left_out.is_empty() {
            errors.push(format!(
                "{} file(s) of this iteration left out: together they are over the {} MiB one page reads",
                budget.left_out.len(),
                MAX_ITERATION_BYTES >> 20
            ));
        }
        let mut v = json!({
            "k": k, "models": models, "plan": plan, "analysis_content": analysis_content,
            "candidates": candidates, "feedback": feedback, "finished": false, "errors": errors,
            "left_out": budget.left_out,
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
        let all = crate::report::contributions(c, plan);
        let contributions: Vec<Value> = all
            .iter()
            .take(MAX_COMPONENTS_SHOWN)
            .map(|(name, weight, contribution)| json!({"name": name, "weight": weight, "contribution": contribution}))
            .collect();
        cv["contributions"] = contributions.into();
        cv["contributions_left_out"] = all.len().saturating_sub(MAX_COMPONENTS_SHOWN).into();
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
#[derive(Debug, Clone, Default, Serialize)]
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
#[derive(Debug, Clone, Default, Serialize)]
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
#[derive(Debug, Clone, Default, Serialize)]
pub struct Live {
    /// The last iteration started.
    pub k: Option<u64>,
    /// The run ended (`run_end`).
    pub finished: bool,
    /// The iteration waiting for a person's note.
    pub waiting_feedback: Option<u64>,
    /// Iterations by k.
    pub iterations: BTreeMap<u64, LiveIteration>,
    /// Candidates kept, all iterations together.
    pub candidates: usize,
    /// Events about iterations or candidates beyond the bounds, not folded in.
    pub left_out: u64,
}

/// Most iterations [`Live`] keeps (the events of others are left out, and counted).
pub const MAX_LIVE_ITERATIONS: usize = 1024;
/// Most candidates [`Live`] keeps, all iterations together.
pub const MAX_LIVE_CANDIDATES: usize = 8192;
/// Longest text [`Live`] keeps of an event (a model name, an error, a note), characters.
pub const MAX_LIVE_TEXT_CHARS: usize = 400;

/// `s`, cut to at most `max` characters (with `…` where it was cut).
pub fn clip(s: &str, max: usize) -> String {
    match s.char_indices().nth(max) {
        Some((at, _)) => format!("{}…", &s[..at]),
        None => s.to_string(),
    }
}

impl Live {
    /// Folds one more event in: the summary stays bounded whatever the events hold (at most
    /// [`MAX_LIVE_ITERATIONS`] iterations and [`MAX_LIVE_CANDIDATES`] candidates, texts cut
    /// to [`MAX_LIVE_TEXT_CHARS`]); what does not fit is counted in `left_out`.
    pub fn fold(&mut self, e: &Value) {
        let text = |key: &str| e.get(key).and_then(Value::as_str).map(|t| clip(t, MAX_LIVE_TEXT_CHARS));
        let name = e.get("event").and_then(Value::as_str).unwrap_or("");
        let k = e.get("k").and_then(Value::as_u64);
        match (name, k) {
            ("run_start", _) => self.finished = false,
            ("run_end", _) => self.finished = true,
            ("feedback_wait", Some(k)) => self.waiting_feedback = Some(k),
            (_, Some(k)) => {
                if !self.iterations.contains_key(&k) && self.iterations.len() >= MAX_LIVE_ITERATIONS {
                    self.left_out += 1;
                    return;
                }
                let candidate = e.get("candidate").and_then(Value::as_u64);
                let it = self.iterations.entry(k).or_default();
                match name {
                    "iteration_start" => {
                        self.k = Some(k);
                        it.temperature = e.get("temperature").and_then(Value::as_f64);
                        return;
                    }
                    "iteration_end" => {
                        it.ended = true;
                        return;
                    }
                    "feedback" => {
                        self.waiting_feedback = None;
                        it.feedback = text("note");
                        return;
                    }
                    "think" | "analysis" => {
                        if let Some(m) = text("model") {
                            it.models.insert(name.to_string(), m);
                        }
                        return;
                    }
                    _ => {}
                }
                let Some(j) = candidate else { return };
                if name == "repair" {
                    if let Some(m) = text("model") {
                        it.models.insert("repair".into(), m);
                    }
                }
                if !it.candidates.contains_key(&j) {
                    if self.candidates >= MAX_LIVE_CANDIDATES {
                        self.left_out += 1;
                        return;
                    }
                    self.candidates += 1;
                }
                let c = it.candidates.entry(j).or_default();
                match name {
                    "candidate_stage" => c.state = text("stage").unwrap_or_default(),
                    "repair" => {
                        c.state = "repairing".into();
                        c.error = text("error");
                    }
                    "fuzz_finding" => c.findings += 1,
                    "candidate" => {
                        let usable = e.get("usable").and_then(Value::as_bool).unwrap_or(false);
                        c.state = if usable { "usable" } else { "unusable" }.into();
                        if !usable {
                            c.error = text("status");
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
                        c.error = failed.then(|| {
                            clip(e["error"].get("message").and_then(Value::as_str).unwrap_or(""), MAX_LIVE_TEXT_CHARS)
                        });
                    }
                    "training_failure_to_repair" => c.state = "repairing".into(),
                    _ => {}
                }
            }
            _ => {}
        }
    }
}

/// Folds the events into [`Live`].
pub fn live(events: &[Value]) -> Live {
    let mut live = Live::default();
    for e in events {
        live.fold(e);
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

    #[test]
    fn many_components_are_looked_up_by_name_and_capped() {
        use crate::run::{ComponentPlan, Intent, Mode, Normalization, Origin};
        let n = 100_000;
        let names: Vec<String> = (0..n).map(|i| format!("c{i}")).collect();
        let mut c = Candidate::new(0, 0, Origin::Code, Mode::Structured, "m", 0.5);
        c.components = names.clone();
        let plan = Plan {
            objective: "o".into(),
            components: names
                .iter()
                .rev()
                .map(|name| ComponentPlan {
                    name: name.clone(),
                    observables: Vec::new(),
                    intent: Intent::Discourage,
                    normalization: Normalization::None,
                    weight: 2.0,
                    why: String::new(),
                })
                .collect(),
        };
        let mut v = json!({"candidates": [{}]});
        let t = std::time::Instant::now();
        decorate(&mut v, std::slice::from_ref(&c), Some(&plan));
        assert!(t.elapsed().as_secs_f64() < 5.0, "took {:?}", t.elapsed());
        let shown = v["candidates"][0]["contributions"].as_array().unwrap();
        assert_eq!(shown.len(), MAX_COMPONENTS_SHOWN);
        assert_eq!(shown[0]["weight"], -2.0);
        assert_eq!(v["candidates"][0]["contributions_left_out"], n - MAX_COMPONENTS_SHOWN);
    }

    #[test]
    fn long_texts_are_cut_saying_so() {
        let mut v = json!({"a": ["é".repeat(10), {"b": "x".repeat(25)}], "n": 1});
        clip_texts(&mut v, 20);
        assert_eq!(v["a"][0], "é".repeat(10));
        let b = v["a"][1]["b"].as_str().unwrap();
        assert!(b.starts_with(&"x".repeat(20)) && b.ends_with("(5 more characters not shown)"), "{b}");
        assert_eq!(v["n"], 1);
    }
}
