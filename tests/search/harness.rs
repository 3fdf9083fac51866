//! The search tests' harness: scratch directories, a small run config, running a search, and
//! recorded transcript entries.

use std::path::Path;

use dycot::run::{RunConfig, RunOptions, State};
use dycot::search;
use dycot_llm::config::BackendKind;
use serde_json::{json, Value};

/// This test's scratch directory `dycot-search-NAME-PID`, removed when the test passes.
pub fn tmp(name: &str) -> crate::common::Scratch {
    crate::common::Scratch::new(&format!("search-{name}"))
}

/// A run config sized for tests: small PPO budgets, few evaluation episodes.
pub fn small(iterations: u32, candidates: u32) -> RunConfig {
    let mut c = RunConfig::default();
    c.search.iterations = iterations;
    c.search.candidates = candidates;
    c.search.train_steps = 10_240;
    c.search.smoke_transitions = 256;
    // These tests script rewards that trap late in training on purpose; the fuzzer would send
    // them to Repair first (that path has its own test, with fuzzing on).
    c.search.fuzz_seconds = 0.0;
    c.search.train_threads = Some(2);
    c.ppo.n_steps = 512;
    c.ppo.eval_freq = 5_120;
    c.ppo.eval_episodes = 3;
    c
}

/// A [`small`] config whose LLM answers are `script`, replayed from `dir/script.jsonl`.
pub fn replayed(dir: &Path, script: &[Value], iterations: u32, candidates: u32) -> RunConfig {
    let transcript = dir.join("script.jsonl");
    std::fs::write(&transcript, script.iter().map(|e| format!("{e}\n")).collect::<String>()).unwrap();
    let mut c = small(iterations, candidates);
    c.llm.backend = BackendKind::Replay;
    c.llm.replay = Some(transcript);
    c
}

pub fn run(cfg: RunConfig, dir: &Path, resume: bool) -> State {
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
    rt.block_on(search::run(
        cfg,
        RunOptions { dir: dir.to_path_buf(), resume, verbose: true, iterations: None, ..Default::default() },
    ))
    .unwrap()
}

/// A recorded answer, by the Table 1 model a DyCoT run would have asked (the replay takes
/// its pools from the transcript).
pub fn entry(role: &str, stage: &str, k: u32, j: Option<u32>, text: &str) -> Value {
    let model = match (role, k) {
        ("think", _) => "deepseek-r1:8b",
        ("code", 0) => "qwen2.5-coder:7b",
        ("code", _) => "codegemma:7b",
        ("repair", _) => "deepseek-coder:6.7b",
        _ => "gemma3:4b",
    };
    json!({"time": 0.0, "role": role, "stage": stage, "iteration": k, "candidate": j, "backend": "scripted", "model": model,
           "temperature": 0.7, "seed": null, "messages": [], "response": text, "prompt_tokens": 1, "completion_tokens": 1, "latency_ms": 0.0, "error": null})
}

pub fn try_run(
    cfg: RunConfig,
    dir: &Path,
    resume: bool,
    iterations: Option<u32>,
) -> Result<State, search::SearchError> {
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
    rt.block_on(search::run(
        cfg,
        RunOptions { dir: dir.to_path_buf(), resume, verbose: false, iterations, ..Default::default() },
    ))
}

pub fn outcome(s: &State) -> Vec<Vec<(String, Option<f64>)>> {
    s.iterations
        .iter()
        .map(|it| it.candidates.iter().map(|c| (c.status().to_string(), c.fitness())).collect())
        .collect()
}

/// The iterations whose Think stage answered, from the run's `events.jsonl`.
pub fn think_iterations(run: &Path) -> Vec<u64> {
    let events = std::fs::read_to_string(run.join("events.jsonl")).unwrap();
    events
        .lines()
        .filter_map(|l| serde_json::from_str::<Value>(l).ok())
        .filter(|e| e["event"] == "think")
        .map(|e| e["k"].as_u64().unwrap())
        .collect()
}
