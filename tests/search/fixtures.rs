//! Scripted LLM answers and a fake Ollama server for the search tests.

use std::path::Path;
use std::sync::{Arc, Mutex};

use axum::extract::State as AxState;
use axum::routing::post;
use axum::{Json, Router};
use dycot::search::prompt::{stream_seed, SeedStream};
use serde_json::{json, Value};

/// The Think plan the scripted searches answer with.
pub const PLAN: &str = r#"{"objective":"keep the pole up","components":[
  {"name":"upright","why":"the pole must stay vertical","observables":["pole_angle"],"intent":"encourage","normalization":"none","weight":1.0},
  {"name":"centered","why":"stay near the middle","observables":["cart_position"],"intent":"discourage","normalization":"tanh","weight":0.2}]}"#;
/// Structured Code lines that pass every check.
pub const GOOD: &str = "upright = 1.0 - t.pole_angle().abs() * 4.0\ncentered = t.cart_position().abs()\n";

pub fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let dest = to.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            copy_dir(&e.path(), &dest);
        } else {
            std::fs::copy(e.path(), dest).unwrap();
        }
    }
}

pub const RUST_GOOD: &str = "fn compute_reward(t: &Transition, c: &mut Components) -> f32 {\n    let upright = 1.0 - (t.pole_angle().abs() / 0.21).min(1.0);\n    c.add(\"upright\", upright);\n    upright\n}\n";
pub const RUST_TYPO: &str = "fn compute_reward(t: &Transition, c: &mut Components) -> f32 {\n    let upright = 1.0 - t.pole_angel().abs();\n    c.add(\"upright\", upright);\n    upright\n}\n";
// Passes the smoke checks (random episodes are short) but panics once training balances the pole.
pub const RUST_LATE_TRAP: &str = "fn compute_reward(t: &Transition, c: &mut Components) -> f32 {\n    c.add(\"alive\", 1.0);\n    if t.step_index() > 60.0 && t.step_index() < 400.0 {\n        panic!(\"the pole stayed up too long\");\n    }\n    1.0\n}\n";
pub const RUST_NEVER: &str =
    "fn compute_reward(t: &Transition, c: &mut Components) -> f32 {\n    let x: i32 = \"no\";\n    c.add(\"x\", 1.0);\n    1.0\n}\n";

pub fn block(code: &str) -> String {
    format!("Here is the reward:\n```rust\n{code}```\n")
}

/// The iteration, candidate and repair a request's seed belongs to in a search seeded with 0
/// (Think and Analysis calls give candidate and repair 0).
pub fn seed_slot(seed: u64) -> Option<(SeedStream, u32, u32, u32)> {
    let streams = [SeedStream::Think, SeedStream::Code, SeedStream::Repair, SeedStream::Analysis];
    streams.into_iter().find_map(|st| {
        (0..10)
            .flat_map(|k| (0..10).flat_map(move |j| (0..4).map(move |n| (k, j, n))))
            .find_map(|(k, j, n)| (stream_seed(0, st, k, j, n) == seed).then_some((st, k, j, n)))
    })
}

/// The fake model: answers by what the prompt asks, and for Code by the candidate's seed.
pub fn scripted(prompt: &str, seed: u64) -> String {
    if prompt.contains("DO NOT WRITE ANY CODE") {
        return "1. The goal is to keep the pole upright.\n2. Primary: pole angle near zero.\n3. Use pole_angle, normalise by 0.21.\n4. Edge case: the cart leaving the track.".into();
    }
    if prompt.contains("code debugging specialist") {
        return if prompt.contains("pole_angel") { block(RUST_GOOD) } else { block(RUST_NEVER) };
    }
    if prompt.contains("performance analysis specialist") {
        return format!("Part 1: the upright component correlates with fitness.\nPart 2:\n{}", block(RUST_GOOD));
    }
    if prompt.contains("name = formula") {
        return "alive = 1.0 - t.pole_angle().abs()\n".into();
    }
    match seed_slot(seed) {
        Some((SeedStream::Code, k, _, _)) if k > 0 => block(RUST_GOOD),
        Some((SeedStream::Code, 0, 0, _)) => block(RUST_GOOD),
        Some((SeedStream::Code, 0, 1, _)) => block(RUST_TYPO),
        Some((SeedStream::Code, 0, 2, _)) => block(RUST_LATE_TRAP),
        _ => block(RUST_NEVER),
    }
}

pub const AS_GOOD: &str = "function compute_reward(t: Transition, c: Components): f32 {\n  const upright: f32 = 1.0 - Mathf.min(Mathf.abs(t.pole_angle()) / 0.21, 1.0);\n  c.add(\"upright\", upright);\n  return upright;\n}\n";
pub const AS_TYPO: &str = "function compute_reward(t: Transition, c: Components): f32 {\n  const upright: f32 = 1.0 - Mathf.abs(t.pole_angel());\n  c.add(\"upright\", upright);\n  return upright;\n}\n";
pub const AS_LATE_TRAP: &str = "function compute_reward(t: Transition, c: Components): f32 {\n  c.add(\"alive\", 1.0);\n  if (t.step_index() > 60.0 && t.step_index() < 400.0) {\n    abort(\"the pole stayed up too long\");\n  }\n  return 1.0;\n}\n";

/// The fake model for AssemblyScript runs: like [`scripted`], answering in ```ts blocks.
pub fn scripted_as(prompt: &str, seed: u64) -> String {
    let ts = |code: &str| format!("Here is the reward:\n```ts\n{code}```\n");
    if prompt.contains("DO NOT WRITE ANY CODE") {
        return "1. Keep the pole upright.\n2. Primary: pole angle near zero.".into();
    }
    if prompt.contains("code debugging specialist") {
        // The typo, or the late trap when the prompt says it failed during training.
        let fixable = prompt.contains("pole_angel") || prompt.contains("during PPO training, at environment step");
        return ts(if fixable { AS_GOOD } else { AS_NEVER });
    }
    if prompt.contains("performance analysis specialist") {
        return format!("Part 1: upright works.\nPart 2:\n{}", ts(AS_GOOD));
    }
    match seed_slot(seed) {
        Some((SeedStream::Code, 0, 1, _)) => ts(AS_TYPO),
        Some((SeedStream::Code, 0, 2, _)) => ts(AS_LATE_TRAP),
        _ => ts(AS_GOOD),
    }
}

pub const AS_NEVER: &str =
    "function compute_reward(t: Transition, c: Components): f32 {\n  const x: i32 = \"no\";\n  c.add(\"x\", 1.0);\n  return 1.0;\n}\n";

/// A free-form Code answer for candidate slot `j` of the share test, in the language of the
/// given snippets: good, a typo Repair fixes, an error no repair fixes, a late trap.
pub fn share_answer(prompt: &str, seed: u64, wrap: fn(&str) -> String, [good, typo, never, late]: [&str; 4]) -> String {
    if prompt.contains("DO NOT WRITE ANY CODE") {
        return "1. Keep the pole upright.\n2. Primary: pole angle near zero.".into();
    }
    match seed_slot(seed) {
        Some((SeedStream::Repair, 0, 1, _)) => wrap(good),
        Some((SeedStream::Code, 0, 0, _)) => wrap(good),
        Some((SeedStream::Code, 0, 1, _)) => wrap(typo),
        Some((SeedStream::Code, 0, 3, _)) => wrap(late),
        _ => wrap(never),
    }
}

pub fn share_rust(prompt: &str, seed: u64) -> String {
    share_answer(prompt, seed, block, [RUST_GOOD, RUST_TYPO, RUST_NEVER, RUST_LATE_TRAP])
}

pub fn share_as(prompt: &str, seed: u64) -> String {
    share_answer(prompt, seed, |c| format!("```ts\n{c}```\n"), [AS_GOOD, AS_TYPO, AS_NEVER, AS_LATE_TRAP])
}

/// The structured answers (language-neutral: the host writes the code): good formulas, 0/0
/// that Repair fixes, formulas outside the grammar that no repair fixes, and 0/0 only
/// between steps 60 and 400 (passes the smoke checks, fails in training).
pub fn share_structured(prompt: &str, seed: u64) -> String {
    if prompt.contains("Answer as JSON") {
        return PLAN.into();
    }
    let late = "((60.0 - t.step_index()).max(0.0) + (t.step_index() - 400.0).max(0.0))";
    match seed_slot(seed) {
        Some((SeedStream::Repair, 0, 1, _)) | Some((SeedStream::Code, 0, 0, _)) => GOOD.into(),
        Some((SeedStream::Code, 0, 1, _)) => {
            "upright = (t.pole_angle() - t.pole_angle()) / (t.pole_angle() - t.pole_angle())\ncentered = t.cart_position().abs()\n".into()
        }
        Some((SeedStream::Code, 0, 3, _)) => format!("upright = {late} / {late}\ncentered = t.cart_position().abs()\n"),
        _ => "upright = t.pole_angle().ln()\ncentered = 1.0\n".into(),
    }
}

/// The share of candidates that compile and that train, per language and mode, from one
/// scripted fake server: the same four kinds of answer give the same counts in Rust and
/// AssemblyScript, free-form and structured, and `dycot compare` reports them.
/// A fake model: the answer to a prompt with a seed.
pub type Answer = fn(&str, u64) -> String;

/// A fake Ollama answering with [`scripted`]; returns its URL and a count of the calls it got.
pub fn fake_ollama(rt: &tokio::runtime::Runtime) -> (String, Arc<Mutex<u32>>) {
    fake_ollama_answering(rt, scripted)
}

/// A fake Ollama answering with `answer(prompt, seed)`.
pub fn fake_ollama_answering(
    rt: &tokio::runtime::Runtime,
    answer: fn(&str, u64) -> String,
) -> (String, Arc<Mutex<u32>>) {
    let calls: Arc<Mutex<u32>> = Arc::default();
    let url = rt.block_on(async {
        let app = Router::new()
            .route(
                "/api/chat",
                post(move |AxState(calls): AxState<Arc<Mutex<u32>>>, Json(body): Json<Value>| async move {
                    *calls.lock().unwrap() += 1;
                    let prompt = body["messages"][0]["content"].as_str().unwrap_or("").to_string();
                    let seed = body["options"]["seed"].as_u64().unwrap_or(0);
                    let model = body["model"].clone();
                    Json(json!({"model": model, "message": {"role": "assistant", "content": answer(&prompt, seed)}, "done": true, "prompt_eval_count": 10, "eval_count": 10}))
                }),
            )
            .with_state(calls.clone());
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap();
        tokio::spawn(async move { axum::serve(listener, app).await.unwrap() });
        format!("http://{addr}")
    });
    (url, calls)
}

pub const RUST_TERMINATION_PAYING: &str = "fn compute_reward(t: &Transition, c: &mut Components) -> f32 {\n    if t.terminated() {\n        c.add(\"ending\", 10.0);\n    }\n    c.get(\"ending\")\n}\n";
pub const RUST_MAGIC_TRAP: &str = "fn compute_reward(t: &Transition, c: &mut Components) -> f32 {\n    let v = t.cart_velocity();\n    if v > 1.2345 && v < 1.2346 {\n        panic!(\"planted\");\n    }\n    c.add(\"upright\", 1.0 - t.pole_angle().abs());\n    c.get(\"upright\")\n}\n";

/// The fake model of the fuzzing test: candidate 0 pays for falling, candidate 1 traps in a
/// rare state the smoke check does not reach; Repair answers a sound reward only when its
/// prompt carries the fuzzer's finding.
pub fn scripted_fuzz(prompt: &str, seed: u64) -> String {
    if prompt.contains("DO NOT WRITE ANY CODE") {
        return "1. Keep the pole upright.\n2. Primary: pole angle near zero.".into();
    }
    if prompt.contains("code debugging specialist") {
        let found = (prompt.contains("reward_hacking") && prompt.contains("degenerate play"))
            || (prompt.contains("dycot fuzz") && prompt.contains("next_obs.cart_velocity = 1.2345"));
        return if found { block(RUST_GOOD) } else { block(RUST_NEVER) };
    }
    if prompt.contains("performance analysis specialist") {
        return format!("Part 1: upright works.\nPart 2:\n{}", block(RUST_GOOD));
    }
    match seed_slot(seed) {
        Some((SeedStream::Code, 0, 0, _)) => block(RUST_TERMINATION_PAYING),
        Some((SeedStream::Code, 0, 1, _)) => block(RUST_MAGIC_TRAP),
        _ => block(RUST_GOOD),
    }
}
