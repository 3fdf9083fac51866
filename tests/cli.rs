//! The `dycot` binary, driven as a user would.

use std::path::{Path, PathBuf};
use std::process::Command;

fn dycot(args: &[&str]) -> (i32, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_dycot")).args(args).current_dir(env!("CARGO_MANIFEST_DIR")).output().unwrap();
    (out.status.code().unwrap_or(-1), String::from_utf8_lossy(&out.stdout).into_owned(), String::from_utf8_lossy(&out.stderr).into_owned())
}

fn json(stdout: &str) -> serde_json::Value {
    serde_json::from_str(stdout).unwrap_or_else(|e| panic!("not JSON ({e}): {stdout}"))
}

fn golden(name: &str) -> PathBuf {
    let shared = std::env::var_os("DYCOT_SHARED").map(PathBuf::from).unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared"));
    shared.join("golden").join(name)
}

#[test]
fn env_describe_prints_the_descriptor() {
    let (code, out, _) = dycot(&["env", "describe", "cartpole"]);
    assert_eq!(code, 0);
    let v = json(&out);
    assert_eq!(v["id"], "cartpole");
    assert_eq!(v["observation"][2]["name"], "pole_angle");
    assert_eq!(v["action"]["kind"], "discrete");
    assert_eq!(v["success"]["fitness_threshold"], 475.0);
    let (code, _, err) = dycot(&["env", "describe", "pong"]);
    assert_eq!(code, 2);
    assert!(err.contains("unknown env `pong`") && err.contains("cartpole"), "{err}");
}

#[test]
fn env_replay_agrees_on_golden_files_and_fails_on_a_perturbed_one() {
    for name in ["cartpole-seed2.json", "cartpole-controller-seed5.json"] {
        let (code, out, err) = dycot(&["env", "replay", golden(name).to_str().unwrap(), "--json"]);
        assert_eq!(code, 0, "{name}: {out}{err}");
        assert_eq!(json(&out)["ok"], true);
    }
    let text = std::fs::read_to_string(golden("cartpole-seed3.json")).unwrap();
    let mut doc: serde_json::Value = serde_json::from_str(&text).unwrap();
    doc["steps"][2]["action"] = serde_json::json!(1 - doc["steps"][2]["action"].as_i64().unwrap());
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("bad.json");
    std::fs::write(&bad, doc.to_string()).unwrap();
    let (code, out, _) = dycot(&["env", "replay", bad.to_str().unwrap()]);
    assert_eq!(code, 1, "{out}");
    assert!(out.contains("DISAGREEMENT") && out.contains("step.state"), "{out}");
    std::fs::write(&bad, "{ not json").unwrap();
    let (code, _, err) = dycot(&["env", "replay", bad.to_str().unwrap()]);
    assert_eq!(code, 2);
    assert!(err.contains("not a JSON trajectory"), "{err}");
}

#[test]
fn reward_check_accepts_the_examples_in_both_languages() {
    let mut stats = Vec::new();
    for file in ["examples/rewards/cartpole_upright.rs", "examples/rewards/cartpole_upright.ts"] {
        let (code, out, err) = dycot(&["reward", "check", file, "--env", "cartpole", "--json", "--transitions", "512"]);
        assert_eq!(code, 0, "{file}: {out}{err}");
        let v = json(&out);
        assert_eq!(v["ok"], true);
        assert_eq!(v["outputs"].as_array().unwrap().len(), 5);
        assert!(v["fuel_per_transition"].as_f64().unwrap() > 10.0);
        stats.push(v["outputs"].clone());
    }
    assert_eq!(stats[0], stats[1], "Rust and AssemblyScript versions disagree");
}

#[test]
fn reward_check_names_the_failure_class() {
    for (file, kind) in [
        ("tests/fixtures/spin.rs", "trap"),
        ("tests/fixtures/steal.rs", "rejected"),
        ("tests/fixtures/nan_on_start.rs", "invalid_output"),
        ("tests/fixtures/typo.rs", "compile"),
    ] {
        let (code, out, err) = dycot(&["reward", "check", file, "--env", "cartpole", "--json", "--transitions", "64"]);
        assert_eq!(code, 1, "{file}: {out}{err}");
        let v = json(&out);
        assert_eq!(v["ok"], false);
        assert_eq!(v["error"]["kind"], kind, "{file}: {out}");
        assert!(!v["error"]["message"].as_str().unwrap().is_empty());
    }
    let (_, out, _) = dycot(&["reward", "check", "tests/fixtures/typo.rs", "--env", "cartpole"]);
    assert!(out.contains("line 2") && out.contains("pole_angel"), "{out}");
    let (code, _, err) = dycot(&["reward", "check", "README.md", "--env", "cartpole"]);
    assert_eq!(code, 2);
    assert!(err.contains("--lang"), "{err}");
}

#[test]
fn doctor_finds_both_toolchains() {
    let (code, out, _) = dycot(&["doctor", "--json"]);
    let v = json(&out);
    assert_eq!(code, 0, "{out}");
    assert_eq!(v["ok"], true);
    for r in v["requirements"].as_array().unwrap() {
        assert!(r["selected"].is_string(), "{r}");
    }
}
