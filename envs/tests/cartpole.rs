use std::path::PathBuf;

use dycot_envs::cartpole::CartPole;
use dycot_envs::{golden, Env, VecEnv};

fn golden_dir() -> PathBuf {
    match std::env::var_os("DYCOT_SHARED") {
        Some(p) => PathBuf::from(p).join("golden"),
        None => PathBuf::from(std::env::var("CARGO_MANIFEST_DIR").expect("cargo sets it")).join("../../shared/golden"),
    }
}

fn replay(name: &str) -> golden::ReplayReport {
    let path = golden_dir().join(name);
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    golden::replay_str(&text).unwrap()
}

#[test]
fn random_action_files_reproduce_exactly_open_loop_and_step_wise() {
    for seed in 1..=4 {
        let r = replay(&format!("cartpole-seed{seed}.json"));
        assert!(r.ok, "seed {seed}: {r:#?}");
        assert!(r.branch_mismatches.is_empty(), "seed {seed}: {r:#?}");
        let ol = r.fields.iter().find(|f| f.field == "open_loop.state").unwrap();
        assert!(ol.max_abs <= 1e-12, "seed {seed}: open loop drifted {}", ol.max_abs);
        assert!(r.steps > 5);
    }
}

#[test]
fn controller_files_reproduce_step_wise_over_500_steps() {
    for seed in 5..=6 {
        let r = replay(&format!("cartpole-controller-seed{seed}.json"));
        assert_eq!(r.steps, 500);
        assert!(r.ok, "seed {seed}: {r:#?}");
        let st = r.fields.iter().find(|f| f.field == "step.state").unwrap();
        assert!(st.max_abs <= 1e-12);
    }
}

#[test]
fn a_perturbed_trajectory_is_reported_with_the_failing_field() {
    let path = golden_dir().join("cartpole-seed1.json");
    let mut doc: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    doc["steps"][3]["state"][2] = serde_json::json!(doc["steps"][3]["state"][2].as_f64().unwrap() + 1e-6);
    let last = doc["steps"].as_array().unwrap().len() - 1;
    doc["steps"][last]["terminated"] = serde_json::json!(false);
    let r = golden::replay_str(&doc.to_string()).unwrap();
    assert!(!r.ok);
    let st = r.fields.iter().find(|f| f.field == "step.state").unwrap();
    assert!(!st.within && st.at_step == 3, "{st:?}");
    let m = r.branch_mismatches.iter().find(|m| m.check == "step").unwrap();
    assert_eq!(m.step, last);
}

#[test]
fn malformed_and_unknown_files_are_typed_errors() {
    assert!(matches!(golden::replay_str("{"), Err(golden::ReplayError::Json(_))));
    assert!(matches!(golden::replay_str(r#"{"env":"Pong-v5"}"#), Err(golden::ReplayError::UnknownEnv(_))));
    assert!(matches!(
        golden::replay_str(r#"{"env":"CartPole-v1","initial_state":[1,2],"steps":[]}"#),
        Err(golden::ReplayError::Malformed(_))
    ));
}

#[test]
fn same_seed_same_episode_and_truncation_at_500() {
    let run = |seed| {
        let mut env = CartPole::new();
        let (mut obs, mut q) = ([0f32; 4], [0f32; 2]);
        env.reset(Some(seed), &mut obs);
        let mut trace = vec![obs];
        // A simple balancing controller keeps the pole up to the step limit.
        loop {
            let a = if obs[2] + 0.5 * obs[3] > 0.0 { 1.0 } else { 0.0 };
            let out = env.step(&[a], &mut obs, &mut q);
            trace.push(obs);
            if out.terminated || out.truncated {
                return (trace, out, env.fitness());
            }
        }
    };
    let (a, out, fit) = run(7);
    let (b, _, _) = run(7);
    assert_eq!(a, b);
    assert!(out.truncated && !out.terminated);
    assert_eq!(fit, 500.0);
    assert_ne!(run(8).0, a);
}

#[test]
fn vec_env_auto_resets_and_keeps_the_final_observation() {
    let mut v = VecEnv::new(3, 11, || Box::new(CartPole::new()));
    let mut episodes = 0;
    for _ in 0..200 {
        let before = v.obs.clone();
        v.step(&[1.0, 1.0, 1.0]).unwrap(); // always right: the pole falls within ~10-40 steps
        for (i, _) in &v.finished {
            episodes += 1;
            assert!(v.flags[*i].terminated);
            // next_obs is the terminal observation, obs the fresh reset one.
            assert!(v.next_obs[i * 4 + 2].abs() > 0.2 || v.next_obs[i * 4].abs() > 2.4);
            assert!(v.obs[i * 4 + 2].abs() <= 0.05);
        }
        for i in 0..3 {
            if !v.flags[i].terminated {
                assert_ne!(before[i * 4..i * 4 + 4], v.obs[i * 4..i * 4 + 4]);
            }
        }
    }
    assert!(episodes >= 6);
}
