//! What both dashboard tests share (`tests/dashboard.rs`, and the browser test in
//! `tests/browser/`, which depends on nothing of the workspace): a scripted free-form search
//! (replay backend) whose LLM answers carry markup that must stay text, its run config as
//! TOML, and readers of what the run wrote.

#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use serde_json::{json, Value};

/// Markup an LLM answer carries: it must show as text and run nothing.
pub const XSS: &str = "</textarea></pre><script>window.__dycot_xss = 1; alert(1)</script><img src=x onerror=\"window.__dycot_xss = 2; alert(2)\">";

/// The Analysis model's name, with markup in it.
pub const ANALYSIS_MODEL: &str = "gemma3:4b<img src=x onerror=\"window.__dycot_xss = 3\">";

pub fn good(comment: &str) -> String {
    upright(comment, "0.21")
}

/// An upright reward normalised by `scale` radians.
pub fn upright(comment: &str, scale: &str) -> String {
    format!(
        "fn compute_reward(t: &Transition, c: &mut Components) -> f32 {{\n    // {comment}\n    let upright = 1.0 - (t.pole_angle().abs() / {scale}).min(1.0);\n    c.add(\"upright\", upright);\n    upright\n}}\n"
    )
}

/// Does not compile (line 2: no such accessor); Repair fixes it.
pub const TYPO: &str = "fn compute_reward(t: &Transition, c: &mut Components) -> f32 {\n    let upright = 1.0 - t.pole_angel().abs();\n    c.add(\"upright\", upright);\n    upright\n}\n";

/// This test's scratch directory `dycot-dashboard-NAME-PID`, removed when the test passes.
pub fn tmp(name: &str) -> crate::scratch::Scratch {
    crate::scratch::Scratch::new(&format!("dashboard-{name}"))
}

fn entry(role: &str, k: u32, j: Option<u32>, model: &str, text: &str) -> Value {
    json!({"time": 0.0, "role": role, "stage": role, "iteration": k, "candidate": j, "backend": "scripted", "model": model,
           "temperature": 0.7, "seed": null, "messages": [], "response": text, "prompt_tokens": 1, "completion_tokens": 1, "latency_ms": 0.0, "error": null})
}

/// A free-form search of `iterations` × 2 candidates: candidate 0 good, candidate 1 a typo that
/// Repair fixes, the Analysis's improved reward candidate 0 of the next iteration; every answer
/// carries [`XSS`]. Returns the transcript's path.
pub fn script(dir: &Path, iterations: u32) -> PathBuf {
    let block = |code: &str| format!("Here is the reward {XSS}:\n```rust\n{code}```\n");
    let mut e = vec![entry(
        "think",
        0,
        None,
        "deepseek-r1:8b",
        &format!("1. Keep the pole upright {XSS}.\n2. Primary: pole angle near zero."),
    )];
    for k in 0..iterations {
        let code_model = if k == 0 { "qwen2.5-coder:7b" } else { "codegemma:7b" };
        if k == 0 {
            e.push(entry("code", 0, Some(0), code_model, &block(&good(XSS))));
        }
        e.push(entry("code", k, Some(1), code_model, &block(TYPO)));
        e.push(entry("repair", k, Some(1), "deepseek-coder:6.7b", &block(&upright("repaired", "0.1"))));
        if k + 1 < iterations {
            let analysis = format!("Part 1: the upright component works {XSS}.\nPart 2:\n{}", block(&good("improved")));
            e.push(entry("analysis", k, None, ANALYSIS_MODEL, &analysis));
        }
    }
    let path = dir.join("script.jsonl");
    std::fs::write(&path, e.iter().map(|v| format!("{v}\n")).collect::<String>()).unwrap();
    path
}

/// The same settings as a `run.toml` for `dycot run --config` (the replay named on the
/// command line).
pub fn config_toml(iterations: u32) -> String {
    format!(
        "env = \"cartpole\"\n[search]\niterations = {iterations}\ncandidates = 2\ntrain_steps = 4096\nsmoke_transitions = 256\nfuzz_seconds = 0.0\ntrain_threads = 2\nmode = \"free_form\"\n[ppo]\nn_steps = 512\neval_freq = 1024\neval_episodes = 2\n"
    )
}

/// Every Analysis request's prompt in a run's transcript.
pub fn analysis_prompts(run: &Path) -> Vec<String> {
    std::fs::read_to_string(run.join("transcript.jsonl"))
        .unwrap_or_default()
        .lines()
        .filter_map(|l| serde_json::from_str::<Value>(l).ok())
        .filter(|v| v["role"] == "analysis")
        .map(|v| v["messages"][0]["content"].as_str().unwrap_or("").to_string())
        .collect()
}

/// Polls `f` until it gives `Some`, at most `secs` seconds.
pub fn wait_for<T>(secs: u64, what: &str, mut f: impl FnMut() -> Option<T>) -> T {
    let until = Instant::now() + Duration::from_secs(secs);
    loop {
        if let Some(v) = f() {
            return v;
        }
        assert!(Instant::now() < until, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// The event names of a run's `events.jsonl`, in order.
pub fn logged_events(run: &Path) -> Vec<String> {
    std::fs::read_to_string(run.join("events.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str::<Value>(l).unwrap()["event"].as_str().unwrap().to_string())
        .collect()
}
