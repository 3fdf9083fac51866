//! How `dycot run` starts and stops for a person: a server that does not answer, or lacks the
//! models, fails once before the run directory exists, with what to do; Ctrl-C says where the
//! run stands and how to resume it; each LLM call reports its tokens and speed.

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use axum::routing::get;
use axum::{Json, Router};
use serde_json::json;

mod common;
use common::dycot;

/// A fake model server that only lists models (Ollama's and the OpenAI API's routes).
fn fake_server() -> String {
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
        rt.block_on(async move {
            let app = Router::new()
                .route("/api/tags", get(|| async { Json(json!({"models": [{"name": "qwen2.5-coder:7b"}]})) }))
                .route("/v1/models", get(|| async { Json(json!({"data": [{"id": "local-model"}]})) }));
            let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
            tx.send(format!("http://{}", listener.local_addr().unwrap())).unwrap();
            axum::serve(listener, app).await.unwrap();
        });
    });
    rx.recv().unwrap()
}

fn closed_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

#[test]
fn a_server_that_does_not_answer_fails_before_the_run_directory_exists() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run");
    let url = format!("http://127.0.0.1:{}", closed_port());
    let started = Instant::now();
    let (code, _, err) =
        dycot(&["run", "--env", "cartpole", "--llm", "ollama", "--url", &url, "--out", out.to_str().unwrap()]);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("does not answer") && err.contains("ollama serve") && err.contains(&url), "{err}");
    assert!(!out.exists(), "the run directory was created");
    assert!(started.elapsed() < Duration::from_secs(20), "{:?}", started.elapsed());
}

#[test]
fn missing_models_are_named_with_what_the_server_offers() {
    let url = fake_server();
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run");
    let (code, _, err) =
        dycot(&["run", "--env", "cartpole", "--llm", "ollama", "--url", &url, "--out", out.to_str().unwrap()]);
    assert_eq!(code, 2, "{err}");
    assert!(
        err.contains("`deepseek-r1:8b`") && err.contains("ollama pull") && err.contains("qwen2.5-coder:7b"),
        "{err}"
    );
    assert!(!out.exists());
    let (code, _, err) =
        dycot(&["run", "--env", "cartpole", "--llm", "openai", "--url", &url, "--out", out.to_str().unwrap()]);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("offers local-model") && err.contains("[llm.pools]"), "{err}");
    assert!(!out.exists());
    // A pool the server has passes the check (the run then starts, and is stopped here).
    let cfg = dir.path().join("run.toml");
    std::fs::write(
        &cfg,
        "env = \"cartpole\"\n[llm.pools]\nthink = [\"local-model\"]\ncode = [\"local-model\"]\nrepair = [\"local-model\"]\nanalysis = [\"local-model\"]\n",
    )
    .unwrap();
    let (_, _, err) = dycot(&[
        "run",
        "--config",
        cfg.to_str().unwrap(),
        "--llm",
        "openai",
        "--url",
        &url,
        "--iterations",
        "1",
        "--candidates",
        "1",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(!err.contains("offers local-model"), "{err}");
    assert!(out.exists(), "{err}");
}

#[test]
fn ctrl_c_says_where_the_run_stands_and_how_to_resume() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run");
    let mut child = Command::new(env!("CARGO_BIN_EXE_dycot"))
        .args(["run", "--env", "cartpole", "--method", "human", "--candidates", "2", "--train-steps", "5000000"])
        .arg("--out")
        .arg(&out)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // Once training runs (the state of iteration 0 is on disk), interrupt it.
    let deadline = Instant::now() + Duration::from_secs(60);
    while !out.join("iter-00").join("candidates.json").is_file() {
        assert!(Instant::now() < deadline, "the run never started training");
        std::thread::sleep(Duration::from_millis(100));
    }
    std::thread::sleep(Duration::from_millis(500));
    // SAFETY: signalling our own child.
    unsafe { libc::kill(child.id() as i32, libc::SIGINT) };
    let started = Instant::now();
    let status = child.wait().unwrap();
    let mut err = String::new();
    std::io::Read::read_to_string(child.stderr.as_mut().unwrap(), &mut err).unwrap();
    assert_eq!(status.code(), Some(130), "{err}");
    assert!(started.elapsed() < Duration::from_secs(10), "took {:?} to stop", started.elapsed());
    assert!(err.contains("interrupted: 0 of 1 iterations finished"), "{err}");
    assert!(err.contains(&format!("dycot run --resume {}", out.display())), "{err}");
}

#[test]
fn each_llm_call_reports_its_tokens_and_speed_without_a_terminal() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run");
    let (code, _, err) = dycot(&[
        "run",
        "--env",
        "cartpole",
        "--iterations",
        "1",
        "--candidates",
        "1",
        "--train-steps",
        "256",
        "--no-fuzz",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "{err}");
    let think = err.lines().find(|l| l.trim_start().starts_with("think:") && l.contains("tokens in"));
    let line = think.unwrap_or_else(|| panic!("no progress line for Think:\n{err}"));
    assert!(line.contains("tokens/s"), "{line}");
    assert!(err.lines().any(|l| l.trim_start().starts_with("code 0:") && l.contains("tokens in")), "{err}");
}
