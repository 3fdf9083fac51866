//! Fuzzer speed and power. Prints one JSON object:
//! - `throughput`: transitions per second on one core for a CartPole-sized reward, without
//!   instrumentation (plain random sampling) and with coverage guidance, and their ratio;
//! - `planted`: for each planted bug (`examples/rewards/planted/`), the seconds and
//!   executions until it was found with coverage guidance and with plain random sampling at
//!   the same budget (`null` when not found);
//! - `sound`: the findings on the sound example rewards (must be zero).
//!
//! `cargo run --example bench_fuzz [-- --budget SECONDS]` (the dev profile is optimised here)

use std::time::Duration;

use dycot::fuzz::{self, Budget, Guidance, Options};
use dycot_engine::{CompiledReward, Compiler, Lang, Limits, Sandbox, Snippet};
use serde_json::json;

fn compile(env: &str, file: &str) -> (CompiledReward, &'static dycot_envs::EnvDescriptor) {
    let d = dycot_envs::descriptor(env).expect("built-in env");
    let path = format!("{}/examples/rewards/{file}", env!("CARGO_MANIFEST_DIR"));
    let code = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{path}: {e}"));
    let lang = if file.ends_with(".ts") { Lang::AssemblyScript } else { Lang::Rust };
    let c = Compiler::default().compile(&Snippet { lang, source: code }, d).unwrap_or_else(|e| panic!("{file}: {e}"));
    (c, d)
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let budget =
        args.iter().position(|a| a == "--budget").and_then(|i| args.get(i + 1)).map_or(10.0, |b| b.parse().unwrap());
    let sandbox = Sandbox::new(Limits::default()).unwrap();

    let (c, d) = compile("cartpole", "cartpole_upright.rs");
    let speed = |guidance| {
        let opts = Options {
            budget: Budget::Time(Duration::from_secs(3)),
            guidance,
            hacking_probe: false,
            ..Options::default()
        };
        let r = fuzz::fuzz(&sandbox, &c, d, &opts).unwrap();
        r.executions as f64 / r.seconds
    };
    let (plain, guided) = (speed(Guidance::Random), speed(Guidance::Coverage));

    let planted = [
        ("cartpole", "planted/magic_nested.rs"),
        ("cartpole", "planted/nan_when_falling.rs"),
        ("cartpole", "planted/late_state.rs"),
        ("cartpole", "planted/termination_paying.rs"),
        ("spacemining", "planted/spacemining_magic.rs"),
    ];
    let mut found = Vec::new();
    for (env, file) in planted {
        let (c, d) = compile(env, file);
        let mut row = json!({"env": env, "reward": file});
        for (key, guidance) in [("coverage", Guidance::Coverage), ("random", Guidance::Random)] {
            let opts = Options {
                budget: Budget::Time(Duration::from_secs_f64(budget)),
                guidance,
                stop_on_finding: true,
                // Only the reward that pays termination is planted for the probe; the others'
                // bug is a trap or an invalid output.
                hacking_probe: file.contains("termination_paying"),
                ..Options::default()
            };
            let r = fuzz::fuzz(&sandbox, &c, d, &opts).unwrap();
            row[key] = match r.findings.first() {
                Some(f) => {
                    json!({"kind": f.kind.as_str(), "class": f.class, "seconds": f.after_seconds, "executions": f.after_executions})
                }
                None => json!(null),
            };
            eprintln!("{file} {key}: {}", row[key]);
        }
        found.push(row);
    }

    let sound = [
        ("cartpole", "cartpole_upright.rs"),
        ("cartpole", "cartpole_upright.ts"),
        ("spacemining", "spacemining_miner.rs"),
        ("bipedal_walker", "bipedal_forward.rs"),
        ("ant", "ant_forward.rs"),
    ];
    let mut false_findings = Vec::new();
    for (env, file) in sound {
        let (c, d) = compile(env, file);
        let opts = Options { budget: Budget::Time(Duration::from_secs_f64(budget)), ..Options::default() };
        let r = fuzz::fuzz(&sandbox, &c, d, &opts).unwrap();
        eprintln!(
            "{file}: {} findings, {} of {} edges",
            r.findings.len(),
            r.coverage.edges_hit,
            r.coverage.edges_total
        );
        false_findings.push(json!({
            "env": env,
            "reward": file,
            "findings": r.findings.iter().map(|f| format!("{} [{}]: {}", f.kind.as_str(), f.class, f.detail)).collect::<Vec<_>>(),
            "executions": r.executions,
            "edges_hit": r.coverage.edges_hit,
            "edges_total": r.coverage.edges_total,
        }));
    }
    println!(
        "{}",
        serde_json::to_string_pretty(&json!({
            "budget_seconds": budget,
            "throughput": {
                "plain_per_second": plain,
                "coverage_per_second": guided,
                "instrumentation_slowdown": plain / guided,
            },
            "planted": found,
            "sound": false_findings,
        }))
        .unwrap()
    );
}
