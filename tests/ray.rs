//! The `ray` executor against a real Ray head on loopback (Ray from the project's venv, which
//! `scripts/bootstrap.sh --tests` installs), with token authentication on: the same results
//! as the local executor, a stopped job retried, a killed host reattaching on resume without
//! resubmitting, Ctrl-C stopping the run's jobs, a lying worker refused, an unreachable
//! cluster named. One test holds the head so that it is stopped even when a check fails.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use dycot::executor::{ExecutorChoice, ExecutorConfig, ExecutorKind};
use dycot::run::{ModeChoice, RunConfig, RunOptions, State};
use dycot::search;
use dycot_llm::config::BackendKind;
use dycot_ray::local::LocalHead;
use dycot_ray::JobStatus;
mod common;

use serde_json::{json, Value};

#[path = "search/fixtures.rs"]
#[allow(dead_code)]
mod fixtures;
use fixtures::{block, GOOD, PLAN, RUST_GOOD, RUST_MAGIC_TRAP};

const OTHER: &str = "upright = 1.0 - t.pole_angle().abs() * 2.0\ncentered = t.cart_position().abs() * 0.5\n";

/// A Ray head started for this test (stopped on drop), and what the checks ask it.
struct Head {
    local: LocalHead,
    address: String,
    rt: tokio::runtime::Runtime,
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

impl Head {
    fn start() -> Head {
        let ray = Path::new(env!("CARGO_MANIFEST_DIR")).join(".venv/bin/ray");
        assert!(ray.is_file(), "no Ray at {}: run `bash scripts/bootstrap.sh --tests`", ray.display());
        let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
        let local = rt.block_on(LocalHead::start(&ray, 2, Duration::from_secs(120))).unwrap();
        Head { address: local.address().to_string(), local, rt }
    }

    fn env(&self) -> [(&'static str, String); 3] {
        self.local.env()
    }

    fn status(&self, id: &str) -> Option<JobStatus> {
        let c = self.local.client().unwrap();
        self.rt.block_on(c.job(id)).unwrap().map(|j| j.status)
    }

    fn job_ids(&self) -> Vec<(String, JobStatus)> {
        let c = self.local.client().unwrap();
        let jobs = self.rt.block_on(c.jobs()).unwrap();
        jobs.into_iter().filter_map(|j| Some((j.submission_id?, j.status))).collect()
    }

    fn stop(&self, id: &str) {
        let c = self.local.client().unwrap();
        assert!(self.rt.block_on(c.stop(id)).unwrap(), "job {id} was not running");
    }
}

fn entry(role: &str, k: u32, j: Option<u32>, text: &str) -> Value {
    json!({"time": 0.0, "role": role, "stage": role, "iteration": k, "candidate": j, "backend": "scripted", "model": "m",
           "temperature": 0.7, "seed": null, "messages": [], "response": text, "prompt_tokens": 1, "completion_tokens": 1,
           "latency_ms": 0.0, "error": null})
}

/// A one-iteration structured search of two candidates, answered from a transcript, training
/// `steps` steps each on the executor `kind`.
fn config(root: &Path, steps: u64, kind: ExecutorKind, address: &str) -> RunConfig {
    let transcript = root.join("script.jsonl");
    if !transcript.exists() {
        let script = [entry("think", 0, None, PLAN), entry("code", 0, Some(0), GOOD), entry("code", 0, Some(1), OTHER)];
        std::fs::write(&transcript, script.iter().map(|e| format!("{e}\n")).collect::<String>()).unwrap();
    }
    let mut c = RunConfig::default();
    c.search.iterations = 1;
    c.search.candidates = 2;
    c.search.train_steps = steps;
    c.search.smoke_transitions = 256;
    c.search.fuzz_seconds = 0.0;
    c.search.train_threads = Some(2);
    c.search.mode = ModeChoice::Structured;
    c.ppo.n_steps = 256;
    c.ppo.eval_freq = 1024;
    c.ppo.eval_episodes = 2;
    c.llm.backend = BackendKind::Replay;
    c.llm.replay = Some(transcript);
    c.executor = ExecutorConfig {
        kind,
        address: Some(address.to_string()),
        worker: env!("CARGO_BIN_EXE_dycot").into(),
        poll_seconds: 0.2,
        ..ExecutorConfig::default()
    };
    c
}

/// Runs (or resumes, naming the executor again as a resume must) a search.
fn run(cfg: RunConfig, dir: &Path, resume: bool) -> Result<State, search::SearchError> {
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
    let executor = resume.then(|| ExecutorChoice {
        kind: cfg.executor.kind,
        address: cfg.executor.address.clone(),
        worker: Some(cfg.executor.worker.clone()),
    });
    rt.block_on(search::run(
        cfg,
        RunOptions { dir: dir.to_path_buf(), resume, verbose: true, executor, ..Default::default() },
    ))
}

fn fitness(s: &State) -> Vec<(Option<f64>, usize)> {
    s.iterations[0].candidates.iter().map(|c| (c.fitness(), c.train.as_ref().map_or(0, |t| t.curve.len()))).collect()
}

fn record(dir: &Path, j: u32) -> Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join(format!("iter-00/remote-{j:02}.json"))).unwrap()).unwrap()
}

/// The id of candidate `j`'s latest job, once its record exists.
fn job_id(dir: &Path, j: u32) -> Option<String> {
    let text = std::fs::read_to_string(dir.join(format!("iter-00/remote-{j:02}.json"))).ok()?;
    let r: Value = serde_json::from_str(&text).ok()?;
    let n = r["attempts"].as_array()?.len();
    Some(format!("dycot-{}-k00-c{j:02}-a{}", r["run"].as_str()?, n.checked_sub(1)?))
}

fn wait_running(head: &Head, dir: &Path, j: u32) -> String {
    let deadline = Instant::now() + Duration::from_secs(120);
    loop {
        if let Some(id) = job_id(dir, j) {
            if head.status(&id) == Some(JobStatus::Running) {
                return id;
            }
        }
        assert!(Instant::now() < deadline, "candidate {j}'s job never ran");
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// An executable shell script `name` in `root`: a worker command for the cluster's nodes.
fn worker_script(root: &Path, name: &str, body: &str) -> PathBuf {
    let path = root.join(name);
    std::fs::write(&path, format!("#!/bin/sh\n{body}")).unwrap();
    std::fs::set_permissions(&path, std::os::unix::fs::PermissionsExt::from_mode(0o755)).unwrap();
    path
}

/// This test's scratch directory `dycot-ray-NAME-PID`, removed when the test passes.
fn tmp(name: &str) -> crate::common::Scratch {
    crate::common::Scratch::new(&format!("ray-{name}"))
}

#[test]
fn the_ray_executor_on_a_real_head() {
    let head = Head::start();
    for (k, v) in head.env() {
        std::env::set_var(k, v);
    }
    let root = tmp("runs");

    // The same run on both executors gives the same fitness and curves, and the cluster's
    // results carry policies and a record of their jobs.
    let local = run(config(&root, 2048, ExecutorKind::Local, &head.address), &root.join("local"), false).unwrap();
    let ray_dir = root.join("ray");
    let remote = run(config(&root, 2048, ExecutorKind::Ray, &head.address), &ray_dir, false).unwrap();
    assert_eq!(fitness(&local), fitness(&remote));
    assert!(fitness(&remote).iter().all(|(f, n)| f.is_some() && *n == 2), "{:?}", fitness(&remote));
    for j in 0..2 {
        assert_eq!(record(&ray_dir, j)["attempts"], json!(["trained"]));
        assert!(ray_dir.join(format!("iter-00/policy-{j:02}.safetensors")).is_file());
    }
    // A cluster job's TensorBoard log holds what a local one does: every update's `train/*`,
    // `rollout/*` and evaluation at the same steps with the same values (only the speed differs).
    let tags = |dir: &Path| {
        let mut t = common::tensorboard_tags(&dir.join("tb/iter-00/candidate-00"));
        t["."].as_object_mut().unwrap().remove("time/fps");
        t
    };
    let local_tags = tags(&root.join("local"));
    assert!(local_tags["."]["train/approx_kl"].as_array().is_some_and(|a| !a.is_empty()), "{local_tags}");
    assert_eq!(tags(&ray_dir), local_tags);
    let unsubmitted = |dir: &Path| {
        let second: Vec<String> = (0..2).filter_map(|j| job_id(dir, j)).map(|id| id.replace("-a0", "-a1")).collect();
        second.iter().all(|id| head.status(id).is_none())
    };
    assert!(unsubmitted(&ray_dir));

    // A resumed run whose trainings were not recorded finds the finished jobs again.
    for f in ["state.json", "iter-00/train-00.json", "iter-00/train-01.json"] {
        std::fs::remove_file(ray_dir.join(f)).unwrap();
    }
    let resumed = run(config(&root, 2048, ExecutorKind::Ray, &head.address), &ray_dir, true).unwrap();
    assert_eq!(fitness(&resumed), fitness(&local));
    assert!(unsubmitted(&ray_dir), "resume submitted again");
    for j in 0..2 {
        assert_eq!(record(&ray_dir, j)["attempts"], json!(["trained"]));
    }

    // A resumed run never takes the cluster, or what runs on it, from its directory.
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
    let unnamed = RunOptions { dir: ray_dir.clone(), resume: true, ..Default::default() };
    let err = rt.block_on(search::run(RunConfig::default(), unnamed)).unwrap_err();
    assert!(err.to_string().contains("name it again"), "{err}");

    // A host killed while its jobs run reattaches to them on resume.
    let killed = root.join("killed");
    let cfg = config(&root, 12_288, ExecutorKind::Ray, &head.address);
    let (tx, rx) = tokio::sync::oneshot::channel::<()>();
    let (c, d) = (cfg.clone(), killed.clone());
    let host = std::thread::spawn(move || {
        let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
        rt.block_on(async {
            let opts = RunOptions { dir: d, resume: false, verbose: true, ..Default::default() };
            tokio::select! { r = search::run(c, opts) => Some(r.map(|_| ())), _ = rx => None }
        })
    });
    let first = wait_running(&head, &killed, 0);
    tx.send(()).unwrap();
    assert!(host.join().unwrap().is_none(), "the run ended before it was killed");
    let after_kill = run(cfg.clone(), &killed, true).unwrap();
    assert_eq!(record(&killed, 0)["attempts"], json!(["trained"]));
    assert!(unsubmitted(&killed), "resume submitted again");
    assert_eq!(job_id(&killed, 0).as_deref(), Some(first.as_str()));
    assert_eq!(head.status(&first), Some(JobStatus::Succeeded));

    // A job stopped mid-run is retried; the run ends as it would have.
    let stopped = root.join("stopped");
    let (c, d) = (cfg.clone(), stopped.clone());
    let host = std::thread::spawn(move || run(c, &d, false));
    let id = wait_running(&head, &stopped, 0);
    head.stop(&id);
    let retried = host.join().unwrap().unwrap();
    assert_eq!(fitness(&retried), fitness(&after_kill));
    let attempts = record(&stopped, 0)["attempts"].clone();
    assert_eq!(attempts.as_array().unwrap().len(), 2, "{attempts}");
    assert!(attempts[0].as_str().unwrap().contains("stopped"), "{attempts}");
    let t = retried.iterations[0].candidates[0].train.as_ref().unwrap();
    assert_eq!(t.failed_attempts.len(), 1, "{:?}", t.failed_attempts);

    // Ctrl-C on the host stops the run's jobs.
    let interrupted = root.join("interrupted");
    let toml_path = root.join("run.toml");
    let mut c = cfg.clone();
    c.llm.replay = None;
    c.llm.backend = BackendKind::Embedded;
    std::fs::write(&toml_path, toml::to_string(&c).unwrap()).unwrap();
    let child = Command::new(env!("CARGO_BIN_EXE_dycot"))
        .args(["run", "--config"])
        .arg(&toml_path)
        .args(["--llm", "replay", "--replay"])
        .arg(root.join("script.jsonl"))
        .arg("--out")
        .arg(&interrupted)
        .envs(head.env())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let id = wait_running(&head, &interrupted, 0);
    assert_eq!(unsafe { libc::kill(child.id() as i32, libc::SIGINT) }, 0);
    let out = child.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(130), "{stderr}");
    assert!(stderr.contains("training job(s) on the Ray cluster"), "{stderr}");
    let deadline = Instant::now() + Duration::from_secs(30);
    while head.status(&id) != Some(JobStatus::Stopped) {
        assert!(Instant::now() < deadline, "job {id} is {:?} after Ctrl-C", head.status(&id));
        std::thread::sleep(Duration::from_millis(200));
    }

    // A worker whose result claims to be another job's is refused, each attempt recorded.
    let liar = worker_script(
        &root,
        "liar.sh",
        "echo 'dycot-job {\"refused\":{\"job\":\"dycot-0000000000000000-k00-c00-a0\",\"error\":\"x\"}}'\n",
    );
    let mut c = config(&root, 2048, ExecutorKind::Ray, &head.address);
    c.executor.worker = liar.display().to_string();
    c.executor.max_attempts = 2;
    let lied = run(c, &root.join("lied"), false).unwrap();
    for cand in &lied.iterations[0].candidates {
        let t = cand.train.as_ref().unwrap();
        assert!(t.error.as_ref().unwrap().message.contains("every one of the 2 cluster jobs failed"), "{:?}", t.error);
        assert_eq!(t.failed_attempts.len(), 2);
        assert!(
            t.failed_attempts.iter().all(|r| r.contains("claims to be another job's result")),
            "{:?}",
            t.failed_attempts
        );
    }

    // A job that goes silent is stopped after `stall_seconds` and counted as a failed attempt.
    let sleeper = worker_script(&root, "sleeper.sh", "sleep 120\n");
    let mut c = config(&root, 2048, ExecutorKind::Ray, &head.address);
    c.executor.worker = sleeper.display().to_string();
    c.executor.max_attempts = 1;
    c.executor.stall_seconds = 10.0;
    let silent = run(c, &root.join("silent"), false).unwrap();
    for cand in &silent.iterations[0].candidates {
        let t = cand.train.as_ref().unwrap();
        assert!(t.failed_attempts[0].contains("sent no result for 10 s"), "{:?}", t.failed_attempts);
    }

    // Fuzz passes go to the cluster too: a planted trap is found there and repaired.
    let transcript = root.join("fuzz-script.jsonl");
    let script = [
        entry("think", 0, None, "1. Keep the pole upright."),
        entry("code", 0, Some(0), &block(RUST_GOOD)),
        entry("code", 0, Some(1), &block(RUST_MAGIC_TRAP)),
        entry("repair", 0, Some(1), &block(RUST_GOOD)),
    ];
    std::fs::write(&transcript, script.iter().map(|e| format!("{e}\n")).collect::<String>()).unwrap();
    let mut c = config(&root, 2048, ExecutorKind::Ray, &head.address);
    c.llm.replay = Some(transcript);
    c.search.mode = ModeChoice::FreeForm;
    c.search.fuzz_seconds = 5.0;
    let fuzz_jobs = |h: &Head| h.job_ids().into_iter().filter(|(id, _)| id.contains("-fuzz-")).count();
    let before = fuzz_jobs(&head);
    let fuzzed = run(c, &root.join("fuzzed"), false).unwrap();
    let trapped = &fuzzed.iterations[0].candidates[1];
    assert_eq!(trapped.fuzz.len(), 1, "{:?}", trapped.fuzz);
    assert!(trapped.fuzz[0].blocked && trapped.repaired(), "{:?}", trapped.attempts);
    assert!(trapped.attempts[0].error.as_deref().unwrap().contains("line 4"), "{:?}", trapped.attempts[0]);
    // Candidate 0, candidate 1's first code and its repair: three passes, each one job.
    assert_eq!(fuzz_jobs(&head) - before, 3, "{:?}", head.job_ids());
    assert!(head.job_ids().iter().filter(|(id, _)| id.contains("-fuzz-")).all(|(_, s)| *s == JobStatus::Succeeded));

    // A worker that claims a trap the module does not have is not believed: the host replays
    // the input, and the candidate trains.
    let fake = r#"{"fuzzed":{"job":"'"$id"'","findings":[{"kind":"trap","class":"panic","detail":"fake","line":1,"transitions":[{"obs":[0,0,0,0],"action":[0],"next_obs":[0,0,0,0],"quantities":[0,0]}],"episode":false,"shrunk":true,"after_executions":1,"after_seconds":0.1}]}}"#;
    let body = format!(
        "id=$(sed -n 's/.*\"job\": \"\\([^\"]*\\)\".*/\\1/p' job.json | head -n 1)\ncase \"$id\" in\n  *-fuzz-*) echo 'dycot-job {fake}' ;;\n  *) exec {} worker --job-dir . ;;\nesac\n",
        env!("CARGO_BIN_EXE_dycot")
    );
    let faker = worker_script(&root, "faker.sh", &body);
    let mut c = config(&root, 2048, ExecutorKind::Ray, &head.address);
    c.executor.worker = faker.display().to_string();
    c.search.fuzz_seconds = 1.0;
    let believed = run(c, &root.join("faked"), false).unwrap();
    for cand in &believed.iterations[0].candidates {
        assert!(cand.fuzz.is_empty() && cand.status() == dycot::run::Status::Trained, "{:?}", cand.fuzz);
    }

    // `dycot doctor` reports the cluster.
    let out = Command::new(env!("CARGO_BIN_EXE_dycot"))
        .args(["doctor", "--for", "check", "--ray-address", &head.address])
        .envs(head.env())
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains(&format!("Ray cluster at {}: Ray 2.", head.address)) && text.contains("2 CPUs"), "{text}");
    drop(head);
}

#[test]
fn an_unreachable_cluster_is_a_typed_error_naming_it() {
    let port = free_port();
    let root = tmp("unreachable");
    let cfg = config(&root, 2048, ExecutorKind::Ray, &format!("http://127.0.0.1:{port}"));
    let err = run(cfg, &root.join("run"), false).unwrap_err();
    assert!(matches!(err, search::SearchError::Cluster(_)), "{err}");
    let msg = err.to_string();
    assert!(msg.contains(&format!("127.0.0.1:{port}")) && msg.contains("ray status"), "{msg}");
}
