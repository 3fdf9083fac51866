//! Warm AssemblyScript workers: the same modules and diagnostics as a cold `asc` run, reuse
//! across snippets, and replacement after a limit.

use std::time::Duration;

use dycot_engine::*;
use dycot_envs::cartpole;

const GOOD: &str = "function compute_reward(t: Transition, c: Components): f32 {
  c.add(\"upright\", 1.0 - Mathf.abs(t.pole_angle()));
  return c.get(\"upright\");
}
";

const BROKEN: &str = "function compute_reward(t: Transition, c: Components): f32 {
  return nope;
}
";

fn uncached(limits: CompileLimits) -> Compiler {
    Compiler::new(None, limits)
}

fn installed() -> bool {
    toolchain::require_asc("asc_worker").is_some()
}

#[test]
fn a_warm_worker_builds_the_same_module_as_a_cold_run_and_is_reused() {
    if !installed() {
        return;
    }
    let warm = uncached(CompileLimits::default());
    let cold = uncached(CompileLimits::default()).cold_asc();
    let d = &*cartpole::DESCRIPTOR;
    let w = warm.compile(&Snippet::assemblyscript(GOOD), d).unwrap();
    let c = cold.compile(&Snippet::assemblyscript(GOOD), d).unwrap();
    assert_eq!(w.wasm, c.wasm, "warm and cold asc differ");
    assert_eq!(w.components, ["upright"]);

    let we = warm.compile(&Snippet::assemblyscript(BROKEN), d).unwrap_err();
    let ce = cold.compile(&Snippet::assemblyscript(BROKEN), d).unwrap_err();
    assert_eq!(we.to_string(), ce.to_string(), "warm and cold diagnostics differ");
    let RewardError::Compile { diagnostics } = &we else { panic!("{we}") };
    assert!(diagnostics.iter().any(|x| x.line == Some(2) && x.message.contains("nope")), "{diagnostics:?}");

    // A compile error is ordinary output: the same worker takes the next snippet, and a
    // snippet changed after the error compiles fresh (nothing of the last job is left).
    let again = warm.compile(&Snippet::assemblyscript(GOOD.replace("1.0", "2.0")), d).unwrap();
    assert_ne!(again.wasm, w.wasm);
    assert_eq!(warm.asc_workers_started(), 1);
    assert_eq!(cold.asc_workers_started(), 0);
}

#[test]
fn the_worker_survives_a_snippet_that_hits_the_time_limit_and_compiles_the_next_one() {
    if !installed() {
        return;
    }
    // Long enough for a worker to start on a loaded machine (node + asc: up to ~6 s), far
    // shorter than the slow snippet below (over 60 s).
    let limits = CompileLimits { timeout: Duration::from_secs(15), ..CompileLimits::default() };
    let c = uncached(limits);
    let d = &*cartpole::DESCRIPTOR;
    c.compile(&Snippet::assemblyscript(GOOD), d).unwrap();
    // Thousands of inlined, optimised statements take asc far longer than the limit.
    let mut slow =
        String::from("function compute_reward(t: Transition, c: Components): f32 {\n  let x: f32 = t.pole_angle();\n");
    while slow.len() < 200 * 1024 {
        slow.push_str("  x = Mathf.sin(x * 1.5 + Mathf.cos(x)) * 0.9 + Mathf.sqrt(Mathf.abs(x)) - 0.25;\n");
    }
    slow.push_str("  return x;\n}\n");
    let e = c.compile(&Snippet::assemblyscript(&slow), d).unwrap_err();
    assert!(
        matches!(&e, RewardError::CompilerLimit { resource, .. } if *resource == dycot_engine::LimitResource::Time),
        "expected the time limit, got {e}"
    );
    let next = c.compile(&Snippet::assemblyscript(GOOD), d).expect("the next snippet compiles");
    assert_eq!(next.components, ["upright"]);
    assert_eq!(c.asc_workers_started(), 2, "the timed-out worker is replaced once");
}

#[test]
fn a_worker_outlives_the_thread_that_started_it() {
    if !installed() {
        return;
    }
    // The jail's parent-death signal fires when the spawning thread exits; the search compiles
    // on tokio's blocking threads, which come and go.
    let c = std::sync::Arc::new(uncached(CompileLimits::default()));
    let d = &*cartpole::DESCRIPTOR;
    let first = {
        let c = c.clone();
        std::thread::spawn(move || c.compile(&Snippet::assemblyscript(GOOD), &cartpole::DESCRIPTOR).map(|m| m.wasm))
            .join()
            .unwrap()
            .unwrap()
    };
    std::thread::sleep(Duration::from_millis(300));
    let again = c.compile(&Snippet::assemblyscript(GOOD), d).unwrap();
    assert_eq!(*again.wasm, *first);
    assert_eq!(c.asc_workers_started(), 1, "the same warm worker compiled both");
}
