use std::path::PathBuf;

use dycot_envs::spacemining::SpaceMining;
use dycot_envs::{golden, Env};

fn golden_file(name: &str) -> String {
    let dir = std::env::var_os("DYCOT_SHARED").map(PathBuf::from).unwrap_or_else(|| {
        PathBuf::from(std::env::var("CARGO_MANIFEST_DIR").expect("cargo sets it")).join("../../shared")
    });
    std::fs::read_to_string(dir.join("golden").join(name)).unwrap()
}

#[test]
fn golden_episodes_reproduce_open_loop() {
    for policy in ["random", "heuristic"] {
        for seed in 1..=3 {
            let r = golden::replay_str(&golden_file(&format!("spacemining-{policy}-seed{seed}.json"))).unwrap();
            assert!(r.ok, "{policy} {seed}: {r:#?}");
            assert!(r.branch_mismatches.is_empty());
            assert!(r.steps > 300);
            let obs = r.fields.iter().find(|f| f.field == "obs").unwrap();
            assert!(obs.max_abs < 1e-6, "{policy} {seed}: obs drift {}", obs.max_abs);
        }
    }
}

#[test]
fn a_wrong_mining_decision_is_a_branch_mismatch() {
    let mut doc: serde_json::Value = serde_json::from_str(&golden_file("spacemining-heuristic-seed1.json")).unwrap();
    // Turn the laser off on every step: mining never happens, inventories and rewards diverge.
    for s in doc["steps"].as_array_mut().unwrap() {
        s["action"][2] = serde_json::json!(0.0);
    }
    let r = golden::replay_str(&doc.to_string()).unwrap();
    assert!(!r.ok);
    assert!(r.fields.iter().any(|f| f.field == "cumulative_mining_amount" && !f.within));
}

#[test]
fn seeded_episodes_are_deterministic_and_end() {
    let run = |seed| {
        let mut env = SpaceMining::new();
        let (mut obs, mut q) = (vec![0f32; 53], vec![0f32; 18]);
        env.reset(Some(seed), &mut obs);
        let mut trace = vec![obs.clone()];
        let mut k = 0u32;
        loop {
            k += 1;
            // Deterministic pseudo-random actions.
            let h = |i: u32| ((k.wrapping_mul(2654435761).wrapping_add(i * 97)) % 1000) as f32 / 500.0 - 1.0;
            let out = env.step(&[h(1), h(2), (h(3) + 1.0) / 2.0], &mut obs, &mut q);
            trace.push(obs.clone());
            assert!(obs.iter().all(|v| v.is_finite()));
            if out.terminated || out.truncated {
                return (trace, env.fitness(), k);
            }
        }
    };
    let (a, fa, ka) = run(3);
    let (b, fb, kb) = run(3);
    assert_eq!((a, fa, ka), (b.clone(), fb, kb));
    assert!(ka <= 2000);
    assert_ne!(run(4).0, b);
}

#[test]
fn every_built_in_descriptor_is_valid_and_round_trips() {
    for d in dycot_envs::all() {
        d.validate().unwrap_or_else(|e| panic!("{}: {e}", d.id));
        assert_eq!(&dycot_envs::EnvDescriptor::from_json(&d.to_json()).unwrap(), *d, "{}", d.id);
        let env = dycot_envs::make(&d.id).unwrap();
        assert_eq!(env.descriptor(), *d);
        assert!(dycot_envs::is_built_in(d));
    }
}
