use super::wire::{
    self, read_logs, Expected, JobSpec, Line, RewardSpec, Task, TrainSummary, FORMAT, JOB_FILE, MODULE_FILE,
};
use super::*;
use dycot_ppo::{EvalPoint, PpoConfig};

fn want(job: &str, steps: u64) -> Expected<'_> {
    Expected { job, env: dycot_envs::descriptor("cartpole").unwrap(), steps, lines: 10 }
}

fn point(steps: u64) -> EvalPoint {
    EvalPoint {
        steps,
        fitness_mean: 20.0,
        fitness_std: 1.0,
        success_rate: 0.0,
        shaped_return: Some(3.0),
        components: vec![("upright".into(), 0.5)],
        wall_seconds: 0.1,
    }
}

fn done(job: &str, steps: u64) -> Line {
    let summary = TrainSummary {
        curve: vec![point(steps)],
        steps,
        wall_seconds: 1.0,
        steps_to_threshold: None,
        error: None,
        updates: Vec::new(),
        policy_steps: steps,
        test: None,
    };
    Line::Done { job: job.into(), summary, policy: Some(wire::encode_policy(b"bytes")) }
}

fn update(n_updates: u64, steps: u64) -> dycot_ppo::UpdateLog {
    dycot_ppo::UpdateLog {
        steps,
        n_updates,
        ep_rew_mean: Some(20.0),
        ep_len_mean: None,
        approx_kl: 0.01,
        clip_fraction: 0.1,
        entropy_loss: -0.69,
        policy_gradient_loss: -0.01,
        value_loss: f64::NAN,
        loss: 1.0,
        explained_variance: f64::NAN,
        learning_rate: 3e-4,
        clip_range: 0.2,
        fps: 1000.0,
    }
}

#[test]
fn a_jobs_update_records_arrive_with_its_result_and_are_checked() {
    let with = |updates: Vec<dycot_ppo::UpdateLog>| {
        let Line::Done { job, mut summary, policy } = done("j", 2048) else { unreachable!() };
        summary.updates = updates;
        read_logs(&format!("{}\n", Line::Done { job, summary, policy }.to_log()), want("j", 2048), true)
    };
    // NaN (a loss JSON writes as null) reads back as NaN.
    let r = with(vec![update(1, 1024), update(2, 2048)]).unwrap();
    let updates = r.done.unwrap().0.updates;
    assert_eq!(updates.len(), 2);
    assert!(updates[1].explained_variance.is_nan() && updates[1].approx_kl == 0.01);
    for bad in [
        vec![update(1, 2048), update(2, 1024)],
        vec![update(1, 1024), update(3, 2048)],
        vec![update(1, 4096)],
        vec![dycot_ppo::UpdateLog { approx_kl: 1e300, ..update(1, 1024) }],
    ] {
        assert!(with(bad).is_err());
    }
}

#[test]
fn a_workers_own_lines_are_read_and_everything_else_ignored() {
    let logs = format!(
        "Runtime env is setting up.\n{}\nsome stderr\n{}\n",
        Line::Eval { job: "j".into(), point: point(1024) }.to_log(),
        done("j", 2048).to_log()
    );
    let update = Line::Update { job: "j".into(), steps: 1536 }.to_log();
    assert_eq!(read_logs(&format!("{update}\n"), want("j", 2048), false).unwrap().steps, 1536);
    assert!(read_logs(&update.replace("1536", "9999"), want("j", 2048), true).is_err(), "past the budget");
    let r = read_logs(&logs, want("j", 2048), true).unwrap();
    assert_eq!(r.steps, 2048);
    let (summary, policy) = r.done.unwrap();
    assert_eq!(summary.curve.len(), 1);
    assert_eq!(policy.as_deref(), Some(&b"bytes"[..]));
}

#[test]
fn a_last_line_still_being_written_waits_for_its_newline() {
    let done = done("j", 2048).to_log();
    let (half, _) = done.split_at(done.len() / 2);
    let r = read_logs(
        &format!("{}\n{half}", Line::Eval { job: "j".into(), point: point(1024) }.to_log()),
        want("j", 2048),
        false,
    );
    let r = r.unwrap();
    assert!(r.done.is_none() && r.steps == 1024);
    assert!(read_logs(half, want("j", 2048), true).is_err(), "once the job ended, a cut line is refused");
    assert!(read_logs(&format!("{done}\n"), want("j", 2048), false).unwrap().done.is_some());
}

#[test]
fn hostile_result_lines_are_refused() {
    let ok = done("j", 2048).to_log();
    let cases = [
        (done("other", 2048).to_log(), "another job"),
        (format!("{}{{\"done\":{{\"job\":\"j\"", wire::LINE_PREFIX), "EOF while parsing"),
        (format!("{}{{\"eval\":{{\"job\":\"j\",\"point\":{{}}}}}}", wire::LINE_PREFIX), "missing field"),
        (
            format!("{}{{\"eval\":{{\"job\":\"j\",\"x\":[{}0]}}}}", wire::LINE_PREFIX, "0,".repeat(40_000)),
            "over 65536 bytes",
        ),
        (ok.replace("\"success_rate\":0.0", "\"success_rate\":2.0"), "impossible values"),
        (ok.replace("\"fitness_mean\":20.0", "\"fitness_mean\":1e400"), "not a result line"),
        (ok.replace("\"steps\":2048,\"wall", "\"steps\":999999,\"wall"), "impossible totals"),
        (ok.replace("\"upright\"", "\"up right\""), "impossible values"),
        (ok.replace("Ynl0ZXM=", "!!!"), "not base64"),
        (format!("{ok}\n{ok}"), "after the job's final one"),
        (ok.replace("{\"done\":{", "{\"done\":{\"extra\":1,"), "unknown field `extra`"),
        (ok.replace("\"policy_steps\":2048", "\"policy_steps\":4096"), "returned policy's step"),
        (ok.replace("\"policy_steps\":2048", &held_out("2.0")), "held-out test"),
        (ok.replace("\"policy_steps\":2048", &held_out("0.5").replace("10,", "0,")), "held-out test"),
        (ok.replace("\"policy_steps\":2048", &held_out("0.5").replace("10,", "99999,")), "held-out test"),
    ];
    assert!(read_logs(&ok.replace("\"policy_steps\":2048", &held_out("0.5")), want("j", 2048), true).is_ok());
    for (logs, why) in cases {
        let err = read_logs(&logs, want("j", 2048), true).unwrap_err();
        assert!(err.contains(why), "{why}: {err}");
    }
    let refused =
        format!("{}{}", wire::LINE_PREFIX, serde_json::json!({"refused": {"job": "j", "error": "bad\u{1b}[2J"}}));
    assert_eq!(read_logs(&refused, want("j", 2048), true).unwrap().refused.as_deref(), Some("bad\\x1b[2J"));
}

/// The `policy_steps` field of a result line followed by a held-out test with this success rate.
fn held_out(success_rate: &str) -> String {
    format!(
        "\"policy_steps\":2048,\"test\":{{\"episodes\":10,\"fitness_mean\":1.0,\"fitness_std\":0.0,\"success_rate\":{success_rate}}}"
    )
}

/// A job directory holding `spec` (and `module`), removed when dropped.
fn job_dir(name: &str, spec: &JobSpec, module: Option<&[u8]>) -> tempfile::TempDir {
    let d = tempfile::Builder::new().prefix(&format!("dycot-worker-{name}-")).tempdir().unwrap();
    std::fs::write(d.path().join(JOB_FILE), serde_json::to_string(spec).unwrap()).unwrap();
    if let Some(m) = module {
        std::fs::write(d.path().join(MODULE_FILE), m).unwrap();
    }
    d
}

fn spec(reward: RewardSpec) -> JobSpec {
    let ppo = PpoConfig {
        total_timesteps: 512,
        n_steps: 128,
        batch_size: 64,
        eval_freq: 256,
        eval_episodes: 1,
        ..PpoConfig::default()
    };
    JobSpec {
        format: FORMAT,
        job: "dycot-00-k00-c00-a0".into(),
        env: "cartpole".into(),
        reward,
        task: Task::Train { ppo },
    }
}

#[test]
fn the_worker_trains_a_builtin_job_and_its_lines_read_back() {
    let s = spec(RewardSpec::Builtin);
    let dir = job_dir("builtin", &s, None);
    let mut out = Vec::new();
    worker::run(dir.path(), &mut out).unwrap();
    let r = read_logs(std::str::from_utf8(&out).unwrap(), want(&s.job, 512), true).unwrap();
    let (summary, policy) = r.done.unwrap();
    assert_eq!(summary.steps, 512);
    assert_eq!(summary.curve.len(), 2);
    let policy = dycot_ppo::checkpoint::from_bytes(&policy.unwrap()).unwrap();
    assert_eq!(policy.env, "cartpole");
}

#[test]
fn the_worker_refuses_modules_that_do_not_validate_without_running_them() {
    // A module importing a function: valid wasm, not a reward module.
    let importing: &[u8] = &[0, b'a', b's', b'm', 1, 0, 0, 0, 1, 4, 1, 0x60, 0, 0, 2, 7, 1, 1, b'm', 1, b'f', 0, 0];
    let sha = |b: &[u8]| hex::encode(<sha2::Sha256 as sha2::Digest>::digest(b));
    let cases: [(&str, JobSpec, Option<&[u8]>, &str); 4] = [
        (
            "imports",
            spec(RewardSpec::Module { sha256: sha(importing), components: vec![] }),
            Some(importing),
            "reward module",
        ),
        (
            "tampered",
            spec(RewardSpec::Module { sha256: sha(b"other"), components: vec![] }),
            Some(importing),
            "SHA-256",
        ),
        ("missing", spec(RewardSpec::Module { sha256: sha(importing), components: vec![] }), None, MODULE_FILE),
        ("format", JobSpec { format: FORMAT + 1, ..spec(RewardSpec::Builtin) }, None, "format"),
    ];
    for (name, s, module, why) in cases {
        let dir = job_dir(name, &s, module);
        let mut out = Vec::new();
        let err = worker::run(dir.path(), &mut out).unwrap_err();
        assert!(err.to_string().contains(why), "{name}: {err}");
        let r = read_logs(std::str::from_utf8(&out).unwrap(), want(&s.job, 512), true).unwrap();
        assert!(r.refused.is_some() && r.done.is_none() && r.steps == 0, "{name}: {r:?}");
    }
}

#[test]
fn executor_settings_are_checked() {
    assert!(ExecutorConfig::default().validate().is_ok());
    for bad in [
        ExecutorConfig { max_attempts: 0, ..Default::default() },
        ExecutorConfig { worker: "dycot; rm -rf /".into(), ..Default::default() },
        ExecutorConfig { cpus_per_training: f64::NAN, ..Default::default() },
        ExecutorConfig { poll_seconds: 0.0, ..Default::default() },
        ExecutorConfig { address: Some("ray://head:10001".into()), ..Default::default() },
    ] {
        assert!(bad.validate().is_err(), "{bad:?}");
    }
    let c = ExecutorConfig { address: Some("head:8265".into()), ..Default::default() };
    assert_eq!(c.address().unwrap().as_str(), "http://head:8265");
}

#[test]
fn the_worker_fuzzes_a_module_and_its_findings_read_back_checked() {
    let env = dycot_envs::descriptor("cartpole").unwrap();
    let source = "fn compute_reward(t: &Transition, c: &mut Components) -> f32 {\n    let v = t.cart_velocity();\n    if v > 1.2345 && v < 1.2346 {\n        panic!(\"planted\");\n    }\n    c.add(\"upright\", 1.0 - t.pole_angle().abs());\n    c.get(\"upright\")\n}\n";
    let compiled = dycot_engine::Compiler::default().compile(&dycot_engine::Snippet::rust(source), env).unwrap();
    let task = wire::FuzzTask {
        seconds: 20.0,
        seed: 0,
        lang: compiled.lang,
        first_line: compiled.line_map.first_line,
        lines: compiled.line_map.lines,
        has_state: compiled.has_state,
        alignment_floor: crate::fuzz::ALIGNMENT_FLOOR,
    };
    let sha256 = hex::encode(<sha2::Sha256 as sha2::Digest>::digest(compiled.wasm.as_slice()));
    let reward = RewardSpec::Module { sha256, components: compiled.components.clone() };
    let s = JobSpec { task: Task::Fuzz(task), ..spec(reward) };
    let dir = job_dir("fuzz", &s, Some(&compiled.wasm));
    let mut out = Vec::new();
    worker::run(dir.path(), &mut out).unwrap();
    let logs = String::from_utf8(out).unwrap();
    let lines = compiled.line_map.lines;
    let r = read_logs(&logs, Expected { job: &s.job, env, steps: 0, lines }, true).unwrap();
    let findings = r.fuzzed.unwrap();
    assert_eq!(findings.len(), 1, "{findings:?}");
    assert_eq!((findings[0].kind, findings[0].line), (crate::fuzz::FindingKind::Trap, Some(4)));
    // A finding whose input does not fit the env, or whose line is past the snippet, is refused.
    let mut wrong = Expected { job: &s.job, env: dycot_envs::descriptor("ant").unwrap(), steps: 0, lines };
    assert!(read_logs(&logs, wrong, true).unwrap_err().contains("input"));
    wrong = Expected { env, lines: 2, ..wrong };
    assert!(read_logs(&logs, wrong, true).unwrap_err().contains("line"));
}
