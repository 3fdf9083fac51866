//! Embedded model speed: prompt and generation tokens per second of the default GGUF model
//! (SmolLM2-135M-Instruct Q4_1) on 1 thread. Prints one JSON object.
//!
//! `cargo run --release --example bench_llm`

use dycot_embedded::{EmbeddedModel, Sampling};
use dycot_llm::embedded::default_model_path;

fn main() {
    let path = default_model_path();
    let t0 = std::time::Instant::now();
    let model = EmbeddedModel::load(&path).unwrap_or_else(|e| panic!("{e}"));
    let load_s = t0.elapsed().as_secs_f64();
    let task =
        "A pole is attached to a cart. Observations: cart_position, cart_velocity, pole_angle, pole_angular_velocity. \
                Decompose the task of keeping the pole upright into sub-goals and suggest reward components.";
    let prompt =
        model.render(&[("system".into(), "You are a reward engineer.".into()), ("user".into(), task.into())]).unwrap();
    let mut runs = Vec::new();
    for seed in 0..3 {
        let g = model
            .generate(&prompt, &Sampling { temperature: 0.7, seed, max_tokens: 96, ..Sampling::default() })
            .unwrap();
        runs.push((
            g.prompt_tokens as f64 / g.prompt_seconds,
            g.completion_tokens as f64 / g.generate_seconds,
            g.prompt_tokens,
            g.completion_tokens,
        ));
    }
    let mean = |f: fn(&(f64, f64, u32, u32)) -> f64| runs.iter().map(f).sum::<f64>() / runs.len() as f64;
    let rss_kb = std::fs::read_to_string("/proc/self/status").ok().and_then(|s| {
        s.lines().find(|l| l.starts_with("VmHWM")).and_then(|l| l.split_whitespace().nth(1)?.parse::<u64>().ok())
    });
    println!(
        "{}",
        serde_json::to_string_pretty(&serde_json::json!({
            "benchmark": "llm",
            "model": path.file_name().map(|n| n.to_string_lossy().into_owned()),
            "threads": 1,
            "load_seconds": load_s,
            "prompt_tokens_per_second": mean(|r| r.0),
            "generation_tokens_per_second": mean(|r| r.1),
            "prompt_tokens": runs[0].2,
            "generated_tokens": runs.iter().map(|r| r.3).collect::<Vec<_>>(),
            "peak_rss_mb": rss_kb.map(|k| k as f64 / 1024.0),
        }))
        .unwrap()
    );
}
