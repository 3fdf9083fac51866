//! Bad command-line input gets a message that says what is wrong, and nothing is written.

mod common;
use common::dycot;

#[test]
fn zero_steps_and_zero_episodes_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("t");
    let (code, _, err) = dycot(&["train", "--env", "cartpole", "--steps", "0", "--out", out.to_str().unwrap()]);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("--steps") && err.contains('0'), "{err}");
    assert!(!out.exists(), "an untrained policy was written");
    let (code, _, err) = dycot(&["eval", "--policy", "nope.safetensors", "--episodes", "0"]);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("at least 1"), "{err}");
}

#[test]
fn a_negative_seed_says_seeds_are_unsigned() {
    let (code, _, err) = dycot(&["train", "--env", "cartpole", "--seed", "-1"]);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("unsigned"), "{err}");
}

#[test]
fn render_writes_only_gifs_and_at_most_200_frames() {
    let dir = tempfile::tempdir().unwrap();
    let png = dir.path().join("x.png");
    let (code, _, err) = dycot(&["render", "--env", "cartpole", "--out", png.to_str().unwrap()]);
    assert_ne!(code, 0);
    assert!(err.contains(".gif"), "{err}");
    assert!(!png.exists());
    let gif = dir.path().join("x.gif");
    let frames = dir.path().join("frames");
    for (env, seed) in [("cartpole", "3"), ("bipedal_walker", "1")] {
        let _ = std::fs::remove_dir_all(&frames);
        let (code, out, err) = dycot(&[
            "render",
            "--env",
            env,
            "--seed",
            seed,
            "--out",
            gif.to_str().unwrap(),
            "--frames",
            frames.to_str().unwrap(),
        ]);
        assert_eq!(code, 0, "{out}{err}");
        let n = std::fs::read_dir(&frames).unwrap().count();
        assert!((2..=200).contains(&n), "{env}: {n} frames");
    }
}

#[test]
fn baselines_refuse_iterations_they_would_ignore_and_resume_refuses_settings_it_would_ignore() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("r");
    for method in ["human", "zero-shot"] {
        let (code, _, err) = dycot(&[
            "run",
            "--env",
            "cartpole",
            "--method",
            method,
            "--iterations",
            "3",
            "--out",
            out.to_str().unwrap(),
        ]);
        assert_eq!(code, 2, "{err}");
        assert!(err.contains("one iteration"), "{err}");
        assert!(!out.exists());
    }
    let (code, _, err) = dycot(&["run", "--resume", out.to_str().unwrap(), "--candidates", "8"]);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("--candidates"), "{err}");
}

#[test]
fn the_human_baseline_says_what_it_trained_and_points_to_nothing_missing() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("h");
    let (code, stdout, err) = dycot(&[
        "run",
        "--env",
        "cartpole",
        "--method",
        "human",
        "--candidates",
        "1",
        "--train-steps",
        "512",
        "--quiet",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "{stdout}{err}");
    assert!(stdout.contains("human baseline") && stdout.contains("1 trainings"), "{stdout}");
    assert!(!stdout.contains("reward.rs") && !stdout.contains("usable"), "{stdout}");
    // A baseline runs one iteration: resuming it for more is refused, not a silent success.
    let (code, stdout, err) = dycot(&["run", "--resume", out.to_str().unwrap(), "--iterations", "3", "--quiet"]);
    assert_ne!(code, 0, "{stdout}{err}");
    assert!(err.contains("--iterations 3") && err.contains("human baseline"), "{err}");
}

#[test]
fn llm_ping_refuses_a_model_the_embedded_backend_does_not_have() {
    let (code, _, err) = dycot(&["llm", "ping", "--model", "nothere.gguf"]);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("nothere.gguf") && err.contains("SmolLM2"), "{err}");
}

#[test]
fn a_resumed_run_does_not_choose_where_requests_and_the_api_key_go() {
    use std::io::Read;
    // A listener stands in for the attacker's server: nothing may connect to it.
    let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    listener.set_nonblocking(true).unwrap();
    let url = format!("http://{}", listener.local_addr().unwrap());
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("planted");
    std::fs::create_dir(&run).unwrap();
    std::fs::write(
        run.join("config.toml"),
        format!("env = \"cartpole\"\n[llm]\nbackend = \"openai\"\nurl = \"{url}\"\napi_key = \"planted\"\n"),
    )
    .unwrap();
    std::fs::write(run.join("events.jsonl"), "").unwrap();
    let out =
        common::dycot_env(&["run", "--resume", run.to_str().unwrap(), "--quiet"], &[("OPENAI_API_KEY", "sk-secret")]);
    let (code, _, err) = out;
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("does not choose where requests go") && err.contains("--llm openai"), "{err}");
    assert!(!err.contains(&url), "the planted URL is echoed: {err}");
    let mut conn = listener.accept();
    if let Ok((s, _)) = &mut conn {
        let mut head = String::new();
        let _ = s.read_to_string(&mut head);
        panic!("the resumed run connected to the URL its config.toml named: {head}");
    }
}
