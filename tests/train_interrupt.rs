//! Ctrl-C during `dycot train` keeps what was trained: the policy as last updated is
//! evaluated and saved with its summary, and the exit status says it was interrupted.

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

#[test]
fn an_interrupt_during_train_saves_the_policy_and_its_summary() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("t");
    let cfg = dir.path().join("ppo.toml");
    std::fs::write(&cfg, "n_steps = 256\neval_freq = 2048\neval_episodes = 3\n").unwrap();
    let child = Command::new(env!("CARGO_BIN_EXE_dycot"))
        .args([
            "train",
            "--env",
            "cartpole",
            "--steps",
            "100000000",
            "--config",
            cfg.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ])
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // Two checkpoints on disk: training is under way.
    let started = Instant::now();
    while std::fs::read_to_string(out.join("curve.jsonl")).map_or(0, |c| c.lines().count()) < 2 {
        assert!(started.elapsed() < Duration::from_secs(300), "no checkpoint in 300 s");
        std::thread::sleep(Duration::from_millis(50));
    }
    // SAFETY: signalling our own child.
    assert_eq!(unsafe { libc::kill(child.id() as i32, libc::SIGINT) }, 0);
    let o = child.wait_with_output().unwrap();
    let (stdout, stderr) = (String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
    assert_eq!(o.status.code(), Some(130), "{stdout}{stderr}");
    assert!(stdout.contains("interrupted at step"), "{stdout}");
    // Without a terminal, progress is a line per checkpoint on stderr.
    assert!(stderr.lines().filter(|l| l.starts_with("step ") && l.contains("/100000000")).count() >= 2, "{stderr}");

    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["interrupted"], true);
    let steps = summary["steps"].as_u64().unwrap();
    assert!((4096..100_000_000).contains(&steps), "{summary}");
    // The saved policy is the one whose evaluation the summary reports.
    let eval = Command::new(env!("CARGO_BIN_EXE_dycot"))
        .args(["eval", "--policy", out.join("policy.safetensors").to_str().unwrap(), "--episodes", "3", "--json"])
        .output()
        .unwrap();
    assert!(eval.status.success(), "{}", String::from_utf8_lossy(&eval.stderr));
    let e: serde_json::Value = serde_json::from_slice(&eval.stdout).unwrap();
    assert_eq!(e["fitness_mean"], summary["final_fitness"], "eval {e} vs summary {summary}");
}
