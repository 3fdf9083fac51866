//! Answers from a recorded transcript, for deterministic re-runs of a whole search and for
//! tests. Requests are matched by role and stage, preferring the entry recorded for the same
//! iteration and candidate, else in recorded order; failed calls in the transcript are skipped.

use std::collections::{HashMap, VecDeque};
use std::path::Path;
use std::sync::Mutex;

use super::transcript::{Entry, Transcript};
use super::{LlmError, Request, Response, Role};

/// A replay backend.
#[derive(Debug)]
pub struct Replay {
    queues: Mutex<HashMap<(Role, String), VecDeque<Entry>>>,
    models: Vec<String>,
}

impl Replay {
    /// Loads a transcript file.
    pub fn from_file(path: &Path) -> Result<Self, LlmError> {
        let entries = Transcript::read(path).map_err(|detail| LlmError::Replay { detail })?;
        Ok(Self::from_entries(entries))
    }

    /// Builds a replay from entries (successful ones are kept).
    pub fn from_entries(entries: Vec<Entry>) -> Self {
        let mut queues: HashMap<(Role, String), VecDeque<Entry>> = HashMap::new();
        let mut models = Vec::new();
        for e in entries.into_iter().filter(|e| e.response.is_some()) {
            if !models.contains(&e.model) {
                models.push(e.model.clone());
            }
            queues.entry((e.role, e.tag.stage.clone())).or_default().push_back(e);
        }
        Replay { queues: Mutex::new(queues), models }
    }

    /// Models that appear in the transcript.
    pub fn models(&self) -> Vec<String> {
        self.models.clone()
    }

    /// The next recorded answer for this request's role and stage.
    pub fn complete(&self, req: &Request) -> Result<Response, LlmError> {
        let mut q = self.queues.lock().unwrap_or_else(|p| p.into_inner());
        let key = (req.role, req.tag.stage.clone());
        // Concurrent requests arrive in any order: prefer the answer recorded for this exact
        // iteration and candidate, else the next one of the stage.
        let e = q
            .get_mut(&key)
            .and_then(|queue| {
                let exact = queue.iter().position(|e| e.tag.iteration == req.tag.iteration && e.tag.candidate == req.tag.candidate);
                match exact {
                    Some(i) => queue.remove(i),
                    None => queue.pop_front(),
                }
            })
            .ok_or_else(|| LlmError::Replay {
                detail: format!(
                    "no recorded answer left for role {:?}, stage `{}` (iteration {:?}, candidate {:?})",
                    req.role, req.tag.stage, req.tag.iteration, req.tag.candidate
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
