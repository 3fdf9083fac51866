//! The `dycot` binary, driven as a user would.

use std::path::{Path, PathBuf};
use std::process::Command;

mod common;
use common::dycot;

fn json(stdout: &str) -> serde_json::Value {
    serde_json::from_str(stdout).unwrap_or_else(|e| panic!("not JSON ({e}): {stdout}"))
}

fn golden(name: &str) -> PathBuf {
    let shared = std::env::var_os("DYCOT_SHARED")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(&std::env::var("CARGO_MANIFEST_DIR").expect("cargo sets it")).join("../shared"));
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

#[test]
fn train_writes_curve_checkpoint_and_summary_and_eval_reads_it() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run");
    let cfg = dir.path().join("ppo.toml");
    std::fs::write(&cfg, "n_steps = 256\neval_freq = 2000\neval_episodes = 3\n").unwrap();
    let (code, stdout, err) = dycot(&[
        "train",
        "--env",
        "cartpole",
        "--reward",
        "examples/rewards/cartpole_upright.rs",
        "--steps",
        "4000",
        "--config",
        cfg.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--json",
    ]);
    assert_eq!(code, 0, "{stdout}{err}");
    let summary = json(&stdout);
    assert_eq!(summary["steps"], 4000);
    assert!(summary["final_fitness"].as_f64().unwrap() > 0.0);
    assert!(summary["error"].is_null());
    let curve = std::fs::read_to_string(out.join("curve.jsonl")).unwrap();
    assert_eq!(curve.lines().count(), 2);
    let point: serde_json::Value = serde_json::from_str(curve.lines().next().unwrap()).unwrap();
    assert_eq!(point["components"][0][0], "upright");
    assert_eq!(std::fs::read_to_string(out.join("curve.csv")).unwrap().lines().count(), 3);
    assert!(std::fs::read_to_string(out.join("config.toml")).unwrap().contains("n_steps = 256"));
    let (code, stdout, err) =
        dycot(&["eval", "--policy", out.join("policy.safetensors").to_str().unwrap(), "--episodes", "2", "--json"]);
    assert_eq!(code, 0, "{err}");
    assert_eq!(json(&stdout)["episodes"], 2);
    let (code, _, err) =
        dycot(&["eval", "--env", "other", "--policy", out.join("policy.safetensors").to_str().unwrap()]);
    assert_eq!(code, 2);
    assert!(err.contains("trained on `cartpole`"), "{err}");
}

#[test]
fn a_trap_mid_training_stops_that_run_with_the_error_and_its_step() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run");
    let (code, stdout, err) = dycot(&[
        "train",
        "--env",
        "cartpole",
        "--reward",
        "tests/fixtures/late_panic.rs",
        "--steps",
        "20000",
        "--out",
        out.to_str().unwrap(),
        "--json",
    ]);
    assert_eq!(code, 1, "{stdout}{err}");
    let s = json(&stdout);
    assert_eq!(s["error"]["kind"], "trap");
    assert_eq!(s["error"]["trap"], "panic");
    assert_eq!(s["error"]["line"], 5);
    let step = s["error"]["step"].as_u64().unwrap();
    assert!(step > 30 && step < 20000, "{step}");
    assert_eq!(s["steps"], step);
    // The checkpoint of what was trained so far is still written.
    assert!(out.join("policy.safetensors").exists());
}

#[test]
fn bad_configs_and_inputs_are_explained() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("bad.toml");
    std::fs::write(&cfg, "n_stepz = 5\n").unwrap();
    let (code, _, err) = dycot(&[
        "train",
        "--env",
        "cartpole",
        "--config",
        cfg.to_str().unwrap(),
        "--out",
        dir.path().join("o").to_str().unwrap(),
    ]);
    assert_eq!(code, 2);
    assert!(err.contains("n_stepz"), "{err}");
    std::fs::write(&cfg, "gamma = 3.0\n").unwrap();
    let (code, _, err) = dycot(&[
        "train",
        "--env",
        "cartpole",
        "--config",
        cfg.to_str().unwrap(),
        "--out",
        dir.path().join("o").to_str().unwrap(),
    ]);
    assert_eq!(code, 2);
    assert!(err.contains("gamma"), "{err}");
    let bogus = dir.path().join("bogus.safetensors");
    std::fs::write(&bogus, b"not a checkpoint at all").unwrap();
    let (code, _, err) = dycot(&["eval", "--policy", bogus.to_str().unwrap()]);
    assert_eq!(code, 2);
    assert!(err.contains("not a dycot PPO checkpoint"), "{err}");
}

#[test]
fn reward_prelude_shows_the_generated_accessors() {
    let (code, out, _) = dycot(&["reward", "prelude", "--env", "spacemining"]);
    assert_eq!(code, 0);
    assert!(
        out.contains("pub fn mining_amount(&self) -> f32")
            && out.contains("pub fn asteroid_14_resources(&self) -> f32"),
        "{out}"
    );
    let (code, out, _) = dycot(&["reward", "prelude", "--env", "cartpole", "--lang", "as"]);
    assert_eq!(code, 0);
    assert!(out.contains("pole_angle(): f32"), "{out}");
}

#[test]
fn render_writes_a_gif_and_png_frames_and_eval_renders_a_trained_policy() {
    let dir = common::Scratch::new("cli-render");
    let gif = dir.join("random.gif");
    let frames = dir.join("frames");
    let (code, out, err) = dycot(&[
        "render",
        "--env",
        "spacemining",
        "--seed",
        "3",
        "--out",
        gif.to_str().unwrap(),
        "--frames",
        frames.to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "{err}");
    assert!(out.contains("random actions"), "{out}");
    assert_eq!(&std::fs::read(&gif).unwrap()[..6], b"GIF89a");
    let pngs = std::fs::read_dir(&frames).unwrap().count();
    assert!(pngs > 2, "{pngs}");
    // A short training, then eval --render with its policy.
    let run = dir.join("train");
    let (code, _, err) = dycot(&["train", "--env", "cartpole", "--steps", "4096", "--out", run.to_str().unwrap()]);
    assert_eq!(code, 0, "{err}");
    let policy = run.join("policy.safetensors");
    let trained = dir.join("trained.gif");
    let (code, out, err) = dycot(&[
        "eval",
        "--policy",
        policy.to_str().unwrap(),
        "--episodes",
        "2",
        "--render",
        trained.to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "{err}");
    assert!(out.contains("(policy)"), "{out}");
    assert!(trained.is_file());
    let (code, _, err) = dycot(&[
        "render",
        "--env",
        "spacemining",
        "--policy",
        policy.to_str().unwrap(),
        "--out",
        trained.to_str().unwrap(),
    ]);
    assert_eq!(code, 2);
    assert!(err.contains("trained on `cartpole`"), "{err}");
}

#[test]
fn reward_check_json_reports_input_failures_as_json_too() {
    let dir = tempfile::tempdir().unwrap();
    let not_utf8 = dir.path().join("latin1.rs");
    std::fs::write(&not_utf8, b"// caf\xe9\nfn compute_reward(t: &Transition, c: &mut Components) -> f32 { 0.0 }\n")
        .unwrap();
    let missing = dir.path().join("missing.rs");
    let (nu, mi) = (not_utf8.to_str().unwrap(), missing.to_str().unwrap());
    for (args, kind, says) in [
        (vec!["reward", "check", nu, "--env", "cartpole", "--json"], "invalid_input", "not UTF-8 text"),
        (vec!["reward", "check", mi, "--env", "cartpole", "--json"], "io", "missing.rs"),
        (
            vec!["reward", "check", "examples/rewards/cartpole_upright.rs", "--env", "pong", "--json"],
            "invalid_input",
            "unknown env `pong`",
        ),
        (vec!["reward", "check", "README.md", "--env", "cartpole", "--json"], "invalid_input", "--lang"),
        (vec!["reward", "check", "--json", "examples/rewards/cartpole_upright.rs"], "usage", "--env"),
    ] {
        let (code, out, err) = dycot(&args);
        assert_eq!(code, 2, "{args:?}: {out}{err}");
        let v = json(&out);
        assert_eq!(v["ok"], false, "{args:?}");
        assert_eq!(v["error"]["kind"], kind, "{args:?}: {out}");
        let message = v["error"]["message"].as_str().unwrap();
        assert!(message.contains(says), "{args:?}: {message}");
        assert!(!err.contains("panicked"), "{err}");
    }
    // Without --json the same failures stay one readable line on stderr, the cause once.
    let (code, out, err) = dycot(&["reward", "check", mi, "--env", "cartpole"]);
    assert_eq!(code, 2);
    assert!(out.is_empty(), "{out}");
    assert_eq!(err.matches("no such file").count(), 1, "{err}");
    let (code, _, err) = dycot(&["eval", "--policy", mi]);
    assert_eq!(code, 2);
    assert_eq!(err.matches("no such file").count(), 1, "{err}");
}

#[test]
fn guest_text_cannot_drive_the_terminal() {
    let dir = tempfile::tempdir().unwrap();
    let f = dir.path().join("escape.rs");
    std::fs::write(&f, "fn compute_reward(t: &Transition, c: &mut Components) -> f32 {\n    c.add(\"x\", 1.0);\n    panic!(\"\\u{1b}[2J\\u{1b}]0;owned\\u{7}\\nOK: the reward is usable\");\n}\n").unwrap();
    let file = f.to_str().unwrap();
    let (code, out, err) = dycot(&["reward", "check", file, "--env", "cartpole", "--transitions", "16"]);
    assert_eq!(code, 1, "{out}{err}");
    assert!(!out.contains('\u{1b}') && !out.contains('\u{7}'), "raw control characters: {out:?}");
    assert!(out.contains("\\x1b[2J\\x1b]0;owned\\x07\\nOK: the reward is usable"), "{out}");
    assert!(!out.lines().any(|l| l.starts_with("OK")), "a forged line: {out}");
    // JSON carries the exact text, escaped by the JSON encoder.
    let (code, out, _) = dycot(&["reward", "check", file, "--env", "cartpole", "--transitions", "16", "--json"]);
    assert_eq!(code, 1);
    assert!(!out.contains('\u{1b}'), "{out:?}");
    let v = json(&out);
    assert_eq!(v["error"]["trap"], "panic");
    assert!(v["error"]["message"].as_str().unwrap().contains("\u{1b}[2J\u{1b}]0;owned\u{7}\nOK"), "{out}");
}

#[test]
fn a_closed_stdout_ends_commands_quietly() {
    use std::io::{BufRead, BufReader};
    use std::process::Stdio;
    let root = std::env::var("CARGO_MANIFEST_DIR").expect("cargo sets it");
    let commands: [&[&str]; 5] = [
        &["env", "list"],
        &["env", "describe", "cartpole"],
        &["reward", "prelude", "--env", "spacemining"],
        &[
            "reward",
            "check",
            "examples/rewards/cartpole_upright.rs",
            "--env",
            "cartpole",
            "--json",
            "--transitions",
            "64",
        ],
        &["reward", "check", "examples/rewards/cartpole_upright.rs", "--env", "cartpole", "--transitions", "64"],
    ];
    let quiet = |args: &[&str], status: std::process::ExitStatus, stderr: &str| {
        assert!(!stderr.contains("panicked") && !stderr.contains("Broken pipe"), "{args:?}: {stderr}");
        assert!(status.success() || status.code() == Some(141), "{args:?}: {status}");
    };
    for args in commands {
        // Nobody reads at all: the read end is closed before the command starts.
        let (reader, writer) = std::io::pipe().unwrap();
        drop(reader);
        let out = Command::new(env!("CARGO_BIN_EXE_dycot"))
            .args(args)
            .current_dir(&root)
            .stdout(writer)
            .stderr(Stdio::piped())
            .output()
            .unwrap();
        quiet(args, out.status, &String::from_utf8_lossy(&out.stderr));
        assert_eq!(out.status.code(), Some(141), "{args:?}: output was cut short");
        // `| head -1`: one line is read, then the reader goes away.
        let mut child = Command::new(env!("CARGO_BIN_EXE_dycot"))
            .args(args)
            .current_dir(&root)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        let mut line = String::new();
        BufReader::new(child.stdout.take().unwrap()).read_line(&mut line).unwrap();
        assert!(!line.is_empty(), "{args:?}");
        let out = child.wait_with_output().unwrap();
        quiet(args, out.status, &String::from_utf8_lossy(&out.stderr));
    }
}

use common::tensorboard_tags;

#[test]
fn train_logs_sb3_tags_that_tensorboard_reads_back_as_the_curve_says() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run");
    let cfg = dir.path().join("ppo.toml");
    std::fs::write(&cfg, "n_steps = 512\neval_freq = 1000\neval_episodes = 2\n").unwrap();
    let (code, stdout, err) = dycot(&[
        "train",
        "--env",
        "cartpole",
        "--reward",
        "examples/rewards/cartpole_upright.rs",
        "--steps",
        "3072",
        "--config",
        cfg.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--json",
    ]);
    assert_eq!(code, 0, "{stdout}{err}");
    let runs = tensorboard_tags(&out.join("tb"));
    let tags = &runs["."];
    let curve: Vec<serde_json::Value> = std::fs::read_to_string(out.join("curve.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    // Evaluations at 1000, 2000, 3000 and the final one at 3072.
    assert_eq!(curve.len(), 4);
    let at = |tag: &str| -> Vec<(u64, f64)> {
        tags[tag]
            .as_array()
            .unwrap_or_else(|| panic!("no {tag} in {tags}"))
            .iter()
            .map(|e| (e[0].as_u64().unwrap(), e[1].as_f64().unwrap()))
            .collect()
    };
    for (tag, key) in [("eval/mean_reward", "fitness_mean"), ("eval/success_rate", "success_rate")] {
        let logged = at(tag);
        assert_eq!(logged.len(), curve.len(), "{tag}");
        for ((step, v), p) in logged.iter().zip(&curve) {
            assert_eq!(*step, p["steps"].as_u64().unwrap(), "{tag}");
            let want = p[key].as_f64().unwrap();
            assert!((v - want).abs() <= 1e-5 * want.abs().max(1.0), "{tag} at {step}: {v} vs {want}");
        }
    }
    let upright = at("reward/upright");
    for ((_, v), p) in upright.iter().zip(&curve) {
        let want = p["components"][0][1].as_f64().unwrap();
        assert!((v - want).abs() <= 1e-5 * want.abs().max(1.0), "reward/upright: {v} vs {want}");
    }
    // One record per PPO update (6 rollouts of 512 steps), under SB3's tag names.
    for tag in [
        "rollout/ep_rew_mean",
        "rollout/ep_len_mean",
        "train/approx_kl",
        "train/clip_fraction",
        "train/entropy_loss",
        "train/policy_gradient_loss",
        "train/value_loss",
        "train/explained_variance",
        "train/learning_rate",
        "time/fps",
    ] {
        let steps: Vec<u64> = at(tag).iter().map(|e| e.0).collect();
        assert_eq!(steps, [512, 1024, 1536, 2048, 2560, 3072], "{tag}");
    }
    // The linear schedule: 3e-4 at the first update, falling.
    let lr = at("train/learning_rate");
    assert!((lr[0].1 - 3e-4).abs() < 1e-9 && lr[5].1 < lr[0].1, "{lr:?}");
    assert!(at("train/entropy_loss").iter().all(|e| e.1 < 0.0), "SB3's sign: minus the entropy");
    // A second training into the same directory replaces the log rather than adding to it.
    let (code, _, err) = dycot(&[
        "train",
        "--env",
        "cartpole",
        "--steps",
        "1024",
        "--config",
        cfg.to_str().unwrap(),
        "--out",
        dir.path().join("other").to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "{err}");
    assert_eq!(tensorboard_tags(&dir.path().join("other/tb"))["."]["eval/mean_reward"].as_array().unwrap().len(), 2);
}

#[test]
fn patience_stops_a_training_that_stopped_improving() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run");
    let cfg = dir.path().join("ppo.toml");
    // A learning rate that cannot move the policy: no evaluation after the first improves.
    std::fs::write(&cfg, "n_steps = 256\neval_freq = 256\neval_episodes = 2\nlearning_rate = 1e-12\npatience = 2\n")
        .unwrap();
    let (code, stdout, err) = dycot(&[
        "train",
        "--env",
        "cartpole",
        "--steps",
        "20000",
        "--config",
        cfg.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--json",
    ]);
    assert_eq!(code, 0, "{stdout}{err}");
    let s = json(&stdout);
    assert_eq!(s["early_stopped"], true, "{s}");
    // The first evaluation sets the best; the next two do not beat it.
    assert_eq!(s["steps"], 3 * 256, "{s}");
    let curve = std::fs::read_to_string(out.join("curve.jsonl")).unwrap();
    assert_eq!(curve.lines().count(), 3, "the last checkpoint is not taken twice: {curve}");
    std::fs::write(&cfg, "patience = 0\n").unwrap();
    let (code, _, err) = dycot(&[
        "train",
        "--env",
        "cartpole",
        "--config",
        cfg.to_str().unwrap(),
        "--out",
        dir.path().join("o").to_str().unwrap(),
    ]);
    assert_eq!(code, 2);
    assert!(err.contains("patience"), "{err}");
}

#[test]
fn reward_eval_prints_rewards_for_given_transitions_and_names_a_failing_one() {
    let dir = tempfile::tempdir().unwrap();
    let code = dir.path().join("r.rs");
    std::fs::write(
        &code,
        "fn compute_reward(t: &Transition, c: &mut Components) -> f32 {\n    let v = [t.cart_position()];\n    c.add(\"x\", v[if t.terminated() { 2 } else { 0 }]);\n    c.get(\"x\")\n}\n",
    )
    .unwrap();
    let t = |x: f32, terminated: bool| serde_json::json!({"obs": [0, 0, 0, 0], "action": [1], "next_obs": [x, 0, 0, 0], "terminated": terminated, "quantities": [10, 1]});
    let write = |name: &str, ts: Vec<serde_json::Value>| {
        let p = dir.path().join(name);
        std::fs::write(&p, serde_json::json!({ "transitions": ts }).to_string()).unwrap();
        p
    };
    let eval = |file: &Path| {
        let (code, out, _) = dycot(&[
            "reward",
            "eval",
            code.to_str().unwrap(),
            "--env",
            "cartpole",
            "--transitions",
            file.to_str().unwrap(),
        ]);
        (code, json(&out))
    };
    let (status, v) = eval(&write("ok.json", vec![t(0.5, false), t(-1.25, false)]));
    assert_eq!(status, 0, "{v}");
    assert_eq!(v["rewards"], serde_json::json!([0.5, -1.25]));
    assert_eq!(v["components"]["x"], serde_json::json!([0.5, -1.25]));
    let (status, v) = eval(&write("trap.json", vec![t(0.5, false), t(0.5, false), t(0.5, true)]));
    assert_eq!((status, v["ok"].as_bool()), (1, Some(false)), "{v}");
    assert_eq!((v["error"]["kind"].as_str(), v["error"]["transition"].as_u64()), (Some("trap"), Some(2)), "{v}");
    let (status, v) = eval(&write("bad.json", vec![serde_json::json!({"obs": [0, 0]})]));
    assert_eq!((status, v["error"]["kind"].as_str()), (1, Some("invalid_input")), "{v}");
    // An action the env cannot take never reaches the guest.
    for bad in [serde_json::json!([7]), serde_json::json!([0.5]), serde_json::json!([-1])] {
        let mut one = t(0.5, false);
        one["action"] = bad;
        let (status, v) = eval(&write("action.json", vec![one]));
        assert_eq!((status, v["error"]["kind"].as_str()), (1, Some("invalid_input")), "{v}");
        assert!(v["error"]["message"].as_str().unwrap().contains("discrete action"), "{v}");
    }
}
