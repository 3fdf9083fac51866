//! The HTTP side of the dashboard tests: a run config built in code, and a small
//! Server-Sent Events reader.

#![allow(dead_code)]

use std::path::Path;
use std::time::Duration;

use dycot::run::{ModeChoice, RunConfig};
use dycot_llm::config::BackendKind;
use serde_json::Value;

/// A small run config answering from `script`: short trainings with four checkpoints.
pub fn config(script: &Path, iterations: u32) -> RunConfig {
    let mut c = RunConfig { env: "cartpole".into(), ..Default::default() };
    c.search.iterations = iterations;
    c.search.candidates = 2;
    c.search.train_steps = 4096;
    c.search.smoke_transitions = 256;
    c.search.fuzz_seconds = 0.0;
    c.search.train_threads = Some(2);
    c.search.mode = ModeChoice::FreeForm;
    c.ppo.n_steps = 512;
    c.ppo.eval_freq = 1024;
    c.ppo.eval_episodes = 2;
    c.llm.backend = BackendKind::Replay;
    c.llm.replay = Some(script.to_path_buf());
    c
}

/// One Server-Sent Events stream, read frame by frame.
pub struct Sse {
    response: reqwest::Response,
    buf: Vec<u8>,
}

/// One SSE frame: its `event:` and `data:` (parsed) and `id:`.
#[derive(Debug, Clone)]
pub struct Frame {
    pub event: String,
    pub data: Value,
    pub id: String,
}

impl Sse {
    /// The stream of a response already received.
    pub fn from_response(response: reqwest::Response) -> Sse {
        Sse { response, buf: Vec::new() }
    }

    pub async fn open(client: &reqwest::Client, url: &str) -> Sse {
        let response = client.get(url).send().await.unwrap();
        assert_eq!(response.status(), 200, "{url}");
        let kind = response.headers()["content-type"].to_str().unwrap().to_string();
        assert!(kind.starts_with("text/event-stream"), "{kind}");
        Sse { response, buf: Vec::new() }
    }

    /// The next frame with data (keep-alive comments skipped); `None` when the stream ends.
    pub async fn next(&mut self) -> Option<Frame> {
        loop {
            if let Some(end) = self.buf.windows(2).position(|w| w == b"\n\n") {
                let bytes: Vec<u8> = self.buf.drain(..end + 2).collect();
                let raw = String::from_utf8(bytes).unwrap();
                let mut f = Frame { event: String::new(), data: Value::Null, id: String::new() };
                let mut data = String::new();
                for line in raw.lines() {
                    if let Some(v) = line.strip_prefix("event:") {
                        f.event = v.trim().into();
                    } else if let Some(v) = line.strip_prefix("data:") {
                        data.push_str(v.trim_start());
                    } else if let Some(v) = line.strip_prefix("id:") {
                        f.id = v.trim().into();
                    }
                }
                if data.is_empty() {
                    continue;
                }
                f.data = serde_json::from_str(&data).unwrap();
                return Some(f);
            }
            let chunk = tokio::time::timeout(Duration::from_secs(300), self.response.chunk()).await.ok()?.ok()??;
            self.buf.extend_from_slice(&chunk);
        }
    }

    /// Frames until one whose event is `name` (included).
    pub async fn until(&mut self, name: &str) -> Vec<Frame> {
        let mut seen = Vec::new();
        while let Some(f) = self.next().await {
            let done = f.data["e"]["event"] == name;
            seen.push(f);
            if done {
                return seen;
            }
        }
        panic!(
            "the stream ended before a `{name}` event; saw {:?}",
            seen.iter().map(|f| f.data["e"]["event"].clone()).collect::<Vec<_>>()
        );
    }
}
