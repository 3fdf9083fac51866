//! Answers from a recorded transcript, for deterministic re-runs of a whole search and for
//! tests. Requests are matched by role, preferring the entry recorded for the same
//! iteration and candidate, else in recorded order; failed calls in the transcript are skipped.

use std::collections::{HashMap, VecDeque};
use std::path::Path;
use std::sync::Mutex;

use super::pools::Pools;
use super::transcript::{Entry, Transcript};
use super::{LlmError, Request, Response, Role, Stage};

/// A replay backend.
#[derive(Debug)]
pub struct Replay {
    queues: Mutex<HashMap<Role, VecDeque<Entry>>>,
    models: Vec<String>,
    pools: Vec<(Stage, String)>,
    structured: Option<bool>,
}

impl Replay {
    /// Loads a transcript file.
    pub fn from_file(path: &Path) -> Result<Self, LlmError> {
        let entries = Transcript::read(path).map_err(|e| LlmError::Replay { detail: e.to_string() })?;
        Ok(Self::from_entries(entries))
    }

    /// Builds a replay from entries (successful ones are kept).
    pub fn from_entries(entries: Vec<Entry>) -> Self {
        let mut queues: HashMap<Role, VecDeque<Entry>> = HashMap::new();
        let (mut models, mut pools) = (Vec::new(), Vec::new());
        // The mode of the recorded run shows in its first plan or code request (a free-form
        // run may regenerate a failed candidate in structured mode later).
        let structured =
            entries.iter().find(|e| matches!(e.role, Role::Stage(Stage::Think | Stage::Code))).map(|e| e.constrained);
        for e in entries.into_iter().filter(|e| e.response.is_some()) {
            if !models.contains(&e.model) {
                models.push(e.model.clone());
            }
            if let Some(stage) = e.role.stage().filter(|s| !pools.contains(&(*s, e.model.clone()))) {
                pools.push((stage, e.model.clone()));
            }
            queues.entry(e.role).or_default().push_back(e);
        }
        Replay { queues: Mutex::new(queues), models, pools, structured }
    }

    /// Models that appear in the transcript.
    pub fn models(&self) -> Vec<String> {
        self.models.clone()
    }

    /// The recorded run's pools: each stage's models in the order they first answered; a stage
    /// the transcript never asked keeps its pool from `configured`.
    pub fn pools(&self, configured: &Pools) -> Pools {
        let of = |stage: Stage, fallback: &[String]| {
            let m: Vec<String> = self.pools.iter().filter(|(s, _)| *s == stage).map(|(_, m)| m.clone()).collect();
            if m.is_empty() {
                fallback.to_vec()
            } else {
                m
            }
        };
        Pools {
            think: of(Stage::Think, &configured.think),
            code: of(Stage::Code, &configured.code),
            repair: of(Stage::Repair, &configured.repair),
            analysis: of(Stage::Analysis, &configured.analysis),
        }
    }

    /// Whether the recorded run was in structured mode (its first Think or Code request was
    /// constrained); `None` when the transcript has neither.
    pub fn structured(&self) -> Option<bool> {
        self.structured
    }

    /// The next recorded answer for this request's role.
    pub fn complete(&self, req: &Request) -> Result<Response, LlmError> {
        let mut q = self.queues.lock().unwrap_or_else(|p| p.into_inner());
        let key = req.role;
        // Concurrent requests arrive in any order: prefer the answer recorded for this exact
        // iteration and candidate, else the next one of the stage.
        let e = q
            .get_mut(&key)
            .and_then(|queue| {
                let exact = queue
                    .iter()
                    .position(|e| e.tag.iteration == req.tag.iteration && e.tag.candidate == req.tag.candidate);
                match exact {
                    Some(i) => queue.remove(i),
                    None => queue.pop_front(),
                }
            })
            .ok_or_else(|| LlmError::Replay {
                detail: format!(
                    "no recorded answer left for stage `{}` (iteration {:?}, candidate {:?})",
                    req.role.as_str(),
                    req.tag.iteration,
                    req.tag.candidate
                ),
            })?;
        Ok(Response {
            text: e.response.unwrap_or_default(),
            prompt_tokens: e.prompt_tokens,
            completion_tokens: e.completion_tokens,
            latency_ms: 0.0,
            backend: "replay".into(),
            model: e.model,
        })
    }
}
