//! Whole searches, end to end: real wasm compiles, real PPO trainings (small), LLM answers
//! scripted through the replay backend and through a fake Ollama server on loopback.

use std::sync::{Arc, Mutex};

use axum::extract::State as AxState;
use axum::routing::post;
use axum::{Json, Router};
use dycot::run::{FailureKind, Method, ModeChoice, Origin, RunConfig, RunOptions, State, Status};
use dycot::search;
use dycot_llm::config::BackendKind;
use dycot_llm::Stage;
use serde_json::{json, Value};

mod common;
#[path = "search/fixtures.rs"]
mod fixtures;
use fixtures::*;
#[path = "search/harness.rs"]
mod harness;
use harness::*;
#[path = "search/held_out.rs"]
mod held_out;

#[path = "search/signs.rs"]
mod signs;

#[test]
fn a_scripted_structured_search_repairs_records_and_resumes() {
    let dir = tmp("replay");
    let transcript = dir.join("script.jsonl");
    let analysis = r#"{"reasoning":"upright works; centering matters less","components":[
      {"name":"upright","why":"keep","observables":["pole_angle"],"intent":"encourage","normalization":"none","weight":2.0},
      {"name":"centered","why":"keep, smaller","observables":["cart_position"],"intent":"discourage","normalization":"tanh","weight":0.1}]}"#;
    let script = [
        entry("think", "think", 0, None, PLAN),
        entry("code", "code", 0, Some(0), GOOD),
        // 0/0 is NaN: the sandbox check refuses it, Repair fixes it.
        entry(
            "code",
            "code",
            0,
            Some(1),
            "upright = (t.pole_angle() - t.pole_angle()) / (t.pole_angle() - t.pole_angle())\ncentered = t.cart_position().abs()\n",
        ),
        entry("repair", "repair", 0, Some(1), "upright = 1.0 - t.pole_angle().abs() * 2.0\ncentered = t.cart_position().abs() * 0.5\n"),
        // Outside the grammar, and the repairs stay outside it: never usable.
        entry("code", "code", 0, Some(2), "upright = t.pole_angle().ln()\ncentered = 1.0\n"),
        entry("repair", "repair", 0, Some(2), "upright = import os\ncentered = 1.0\n"),
        entry("repair", "repair", 0, Some(2), "upright = std::process::exit(1)\ncentered = 1.0\n"),
        entry("analysis", "analysis", 0, None, analysis),
        entry("code", "code", 1, Some(1), "upright = 1.0 - t.pole_angle().abs() * 10.0\ncentered = t.cart_position().abs()\n"),
        entry("code", "code", 1, Some(2), GOOD),
    ];
    let text: String = script.iter().map(|e| format!("{e}\n")).collect();
    std::fs::write(&transcript, text).unwrap();
    let mut cfg = small(2, 3);
    cfg.llm.backend = BackendKind::Replay;
    cfg.llm.replay = Some(transcript.clone());
    cfg.search.mode = ModeChoice::Structured;
    let out = dir.join("run");
    let s = run(cfg.clone(), &out, false);

    assert!(s.finished);
    let it0 = &s.iterations[0];
    let status: Vec<String> = it0.candidates.iter().map(|c| c.status().to_string()).collect();
    assert_eq!(status, ["trained", "trained", "failed:grammar"], "{status:?}");
    assert!(!it0.candidates[0].repaired() && it0.candidates[1].repaired());
    assert_eq!(
        it0.candidates[1].attempts[0].error_kind,
        Some(FailureKind::Sandbox(dycot_engine::ErrorKind::InvalidOutput)),
        "{:?}",
        it0.candidates[1].attempts[0]
    );
    assert_eq!(it0.candidates[2].attempts.len(), 3, "one code attempt and two repairs");
    assert_eq!(it0.candidates[0].components, ["upright", "centered"]);
    // The Analysis stage's improved reward is candidate 0 of the next iteration, with its weights.
    let seed = &s.iterations[1].candidates[0];
    assert_eq!(seed.origin.as_str(), "analysis");
    assert!(seed.snippet.as_deref().unwrap().contains("const W_UPRIGHT: f32 = 2.0;"), "{:?}", seed.snippet);
    assert_eq!(s.iterations[1].candidates.iter().filter(|c| c.status() == Status::Trained).count(), 3);
    // Algorithm 1 over the Table 1 pools: each code model is tried once before scores decide.
    let code_models: Vec<&str> = s.iterations.iter().map(|it| it.models[&Stage::Code].as_str()).collect();
    assert_eq!(code_models, ["qwen2.5-coder:7b", "codegemma:7b"]);
    assert_eq!(it0.models.get(&Stage::Repair).map(String::as_str), Some("deepseek-coder:6.7b"));
    // Algorithm 2: one update per iteration; the second iteration ran at the first update's T.
    assert_eq!(s.temperature.trace().len(), 2);
    assert_eq!(s.iterations[0].temperature, 0.7);
    assert_eq!(s.iterations[1].temperature, s.temperature.trace()[0].temperature);
    // The trained fitness is the env's true fitness: an upright reward learns to balance.
    let best = s.best().unwrap();
    assert!(best.fitness().unwrap() > 50.0, "{:?}", best.fitness());
    // Everything is on record.
    let events = std::fs::read_to_string(out.join("events.jsonl")).unwrap();
    for e in
        ["run_start", "think", "candidate", "repair", "trained", "analysis", "temperature", "iteration_end", "run_end"]
    {
        assert!(events.contains(&format!("\"event\":\"{e}\"")), "no {e} event");
    }
    assert!(std::fs::read_to_string(out.join("best/reward.rs")).unwrap().contains("fn compute_reward"));
    dycot::report::write(&out, &out.join("report.html")).unwrap();
    let html = std::fs::read_to_string(out.join("report.html")).unwrap();
    assert!(html.contains("<svg") && html.contains("Best reward") && html.contains("failed:grammar"));
    // Each iteration shows its plan, every trained candidate's curve and the Analysis reasoning.
    assert!(
        html.contains("<h2>Iteration 0</h2>") && html.contains("keep the pole up") && html.contains("pole_angle"),
        "plan"
    );
    assert!(
        html.contains("Iteration 1: every trained candidate&#39;s fitness")
            || html.contains("Iteration 1: every trained candidate's fitness")
    );
    assert!(html.contains("upright works; centering matters less"), "analysis reasoning");
    // The best candidate's policy is kept, and one of its episodes is embedded in the report.
    let best: Value = serde_json::from_str(&std::fs::read_to_string(out.join("best/summary.json")).unwrap()).unwrap();
    let trained = format!(
        "iter-{:02}/policy-{:02}.safetensors",
        best["iteration"].as_u64().unwrap(),
        best["candidate"].as_u64().unwrap()
    );
    assert!(out.join(&trained).is_file(), "{trained}");
    dycot_ppo::checkpoint::load(&out.join("best/policy.safetensors")).expect("the best policy loads");
    let gif = std::fs::read(out.join("best/episode.gif")).unwrap();
    assert!(gif.starts_with(b"GIF89a"));
    assert!(html.contains("data:image/gif;base64,R0lGODlh"), "the episode GIF is embedded");
    let transcript_lines = std::fs::read_to_string(out.join("transcript.jsonl")).unwrap().lines().count();
    assert_eq!(transcript_lines, script.len());

    // A finished run resumes to itself.
    let again = run(cfg.clone(), &out, true);
    assert_eq!(again.iterations.len(), 2);

    // A replay of the run's own transcript with default settings takes the mode (structured)
    // and the pools from the transcript, and reproduces the run.
    let mut re = small(2, 3);
    re.llm.backend = BackendKind::Replay;
    re.llm.replay = Some(out.join("transcript.jsonl"));
    let replayed = run(re, &dir.join("re"), false);
    assert_eq!(outcome(&replayed), outcome(&s));
    assert_eq!(
        replayed.iterations.iter().map(|it| it.models.clone()).collect::<Vec<_>>(),
        s.iterations.iter().map(|it| it.models.clone()).collect::<Vec<_>>()
    );

    // --resume with more iterations continues a finished run: the last iteration gets its
    // Analysis, then the loop goes on; fewer iterations than done are refused.
    let ext = dir.join("ext");
    copy_dir(&out, &ext);
    let err = try_run(cfg.clone(), &ext, true, Some(1)).unwrap_err();
    assert!(err.to_string().contains("already has 2 finished iterations"), "{err}");
    let extended = try_run(cfg.clone(), &ext, true, Some(3)).unwrap();
    assert!(extended.finished && extended.iterations.len() == 3);
    assert!(extended.iterations[1].analysis.is_some(), "the extended run analysed its old last iteration");
    assert_eq!(outcome(&extended)[..2], outcome(&s)[..]);
    assert_eq!(extended.iterations[2].candidates[0].origin.as_str(), "analysis");
    assert!(std::fs::read_to_string(ext.join("config.toml")).unwrap().contains("iterations = 3"));

    // Kill simulation: the run stopped after generating iteration 1's candidates and before
    // their training and the state update. Resuming reuses every finished stage: no Code or
    // Repair call is made again, and the trainings reproduce the same fitness.
    let cut = dir.join("cut");
    copy_dir(&out, &cut);
    let mut st: Value = serde_json::from_str(&std::fs::read_to_string(cut.join("state.json")).unwrap()).unwrap();
    st["iterations"].as_array_mut().unwrap().truncate(1);
    st["finished"] = json!(false);
    std::fs::write(cut.join("state.json"), st.to_string()).unwrap();
    for f in std::fs::read_dir(cut.join("iter-01")).unwrap() {
        let p = f.unwrap().path();
        if p.file_name().unwrap().to_string_lossy().starts_with("train-") {
            std::fs::remove_file(p).unwrap();
        }
    }
    let resumed = run(cfg.clone(), &cut, true);
    assert!(resumed.finished);
    let f = |s: &State| s.iterations[1].candidates.iter().map(|c| c.fitness()).collect::<Vec<_>>();
    assert_eq!(f(&resumed), f(&s), "same seeds, same trainings");
    let new_calls = std::fs::read_to_string(cut.join("transcript.jsonl")).unwrap().lines().count() - transcript_lines;
    assert_eq!(new_calls, 0, "nothing finished was asked again");
    // A directory that holds a run is not overwritten.
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
    let err = rt
        .block_on(search::run(
            cfg,
            RunOptions { dir: out.clone(), resume: false, verbose: false, iterations: None, ..Default::default() },
        ))
        .unwrap_err();
    assert!(err.to_string().contains("--resume"), "{err}");
    // compare reads both runs.
    let rows = [dycot::report::compare_row(&out).unwrap(), dycot::report::compare_row(&cut).unwrap()];
    assert_eq!(rows[0].n, 5);
    assert_eq!(rows[0].final_fitness, rows[1].final_fitness);
    assert!(dycot::report::compare_table(&rows).contains("dycot"));
}

#[test]
fn an_assemblyscript_search_repairs_a_compile_error_and_a_trap_in_training() {
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
    let (url, calls) = fake_ollama_answering(&rt, scripted_as);
    let dir = tmp("as-search");
    let mut cfg = small(1, 3);
    cfg.llm.backend = BackendKind::Ollama;
    cfg.llm.url = Some(url);
    cfg.search.lang = dycot_engine::Lang::AssemblyScript;
    let out = dir.join("run");
    let s = rt
        .block_on(search::run(
            cfg.clone(),
            RunOptions { dir: out.clone(), resume: false, verbose: true, iterations: None, ..Default::default() },
        ))
        .unwrap();
    let c = &s.iterations[0].candidates;
    assert!(c.iter().all(|c| c.lang == dycot_engine::Lang::AssemblyScript));
    assert_eq!(c[0].status().to_string(), "trained", "{:?}", c[0].attempts);
    // The AssemblyScript compiler's error names the snippet line; Repair fixes it.
    assert_eq!(
        c[1].attempts[0].error_kind,
        Some(FailureKind::Sandbox(dycot_engine::ErrorKind::Compile)),
        "{:?}",
        c[1].attempts
    );
    assert!(c[1].attempts[0].error.as_deref().unwrap().contains("line 2"), "{:?}", c[1].attempts[0].error);
    assert!(c[1].repaired() && c[1].status().to_string() == "trained", "{:?}", c[1].attempts);
    // The late trap stops its training; Repair gets the trap with its training step, and the
    // repaired reward is trained again.
    let trap = &c[2].attempts[0];
    assert_eq!(trap.error_kind, Some(FailureKind::Sandbox(dycot_engine::ErrorKind::Trap)), "{:?}", c[2].attempts);
    let said = trap.error.as_deref().unwrap();
    assert!(said.contains("during PPO training, at environment step") && said.contains("stayed up"), "{said}");
    assert!(c[2].repaired() && c[2].status().to_string() == "trained", "{:?} {:?}", c[2].attempts, c[2].train);
    assert!(c[2].snippet.as_deref().unwrap().contains("Mathf.min"), "the repaired code is the one trained");
    let events = std::fs::read_to_string(out.join("events.jsonl")).unwrap();
    assert!(events.contains("\"event\":\"training_failure_to_repair\""), "{events}");
    let iter = out.join("iter-00");
    assert!(std::fs::read_to_string(iter.join("cand-00.ts")).unwrap().contains("function compute_reward"));
    assert!(!iter.join("cand-00.rs").exists());
    assert!(std::fs::read_to_string(out.join("best/reward.ts")).unwrap().contains("Mathf"));
    let transcript = std::fs::read_to_string(out.join("transcript.jsonl")).unwrap();
    assert!(
        transcript.contains("in AssemblyScript") && transcript.contains("```ts"),
        "the prompts ask for AssemblyScript"
    );
    // Killed after the repair's checkpoint, before the retraining finished: the resumed run
    // trains the repaired reward again, to the same fitness, asking the model nothing.
    let cut = dir.join("cut");
    copy_dir(&out, &cut);
    let mut st: Value = serde_json::from_str(&std::fs::read_to_string(cut.join("state.json")).unwrap()).unwrap();
    st["iterations"].as_array_mut().unwrap().clear();
    st["finished"] = json!(false);
    std::fs::write(cut.join("state.json"), st.to_string()).unwrap();
    std::fs::remove_file(cut.join("iter-00/train-02.json")).unwrap();
    let asked = *calls.lock().unwrap();
    let resumed = rt
        .block_on(search::run(
            cfg,
            RunOptions { dir: cut.clone(), resume: true, verbose: false, iterations: None, ..Default::default() },
        ))
        .unwrap();
    assert_eq!(*calls.lock().unwrap(), asked, "nothing was asked again");
    let fitness = |s: &State| s.iterations[0].candidates.iter().map(|c| c.fitness()).collect::<Vec<_>>();
    assert_eq!(fitness(&resumed), fitness(&s));
}

#[test]
fn compile_and_train_shares_per_language_and_mode_are_counted_and_compared() {
    use dycot_engine::Lang;
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
    let dir = tmp("shares");
    let cases: [(Lang, ModeChoice, Answer); 4] = [
        (Lang::Rust, ModeChoice::FreeForm, share_rust),
        (Lang::AssemblyScript, ModeChoice::FreeForm, share_as),
        (Lang::Rust, ModeChoice::Structured, share_structured),
        (Lang::AssemblyScript, ModeChoice::Structured, share_structured),
    ];
    let mut rows = Vec::new();
    for (lang, mode, answer) in cases {
        let (url, _) = fake_ollama_answering(&rt, answer);
        let mut cfg = small(1, 4);
        cfg.llm.backend = BackendKind::Ollama;
        cfg.llm.url = Some(url);
        cfg.search.lang = lang;
        cfg.search.mode = mode;
        cfg.search.fallback_structured = false;
        // The late trap's failed training is counted as such (Repair after training has its
        // own tests).
        cfg.search.repair_after_training = false;
        let out = dir.join(format!("{}-{mode:?}", lang.as_str()));
        let s = rt
            .block_on(search::run(
                cfg,
                RunOptions { dir: out.clone(), resume: false, verbose: false, iterations: None, ..Default::default() },
            ))
            .unwrap();
        let c = &s.iterations[0].candidates;
        let status: Vec<String> = c.iter().map(|c| c.status().to_string()).collect();
        assert!(c.iter().all(|c| c.lang == lang), "{lang:?} {mode:?}");
        assert_eq!(status[0], "trained", "{lang:?} {mode:?}: {status:?}");
        assert!(c[1].repaired() && status[1] == "trained", "{lang:?} {mode:?}: {status:?} {:?}", c[1].attempts);
        assert!(status[2].starts_with("failed"), "{lang:?} {mode:?}: {status:?}");
        let late = c[3].train.as_ref().and_then(|t| t.error.clone());
        assert!(late.is_some_and(|e| e.step > 0), "{lang:?} {mode:?}: {status:?}");
        if mode == ModeChoice::Structured {
            let ext = if lang == Lang::Rust { "rs" } else { "ts" };
            let code = std::fs::read_to_string(out.join(format!("iter-00/cand-00.{ext}"))).unwrap();
            assert!(code.contains("Assembled by the host"), "{code}");
        }
        let row = dycot::report::compare_row(&out).unwrap();
        assert_eq!(
            (row.outcomes.generated, row.outcomes.usable, row.outcomes.repaired, row.outcomes.trained),
            (4, 3, 1, 2),
            "{lang:?} {mode:?}"
        );
        assert_eq!(row.lang, lang.as_str());
        assert_eq!(row.mode, if mode == ModeChoice::Structured { "structured" } else { "free_form" });
        rows.push(row);
    }
    let table = dycot::report::compare_table(&rows);
    assert!(table.contains("structured") && table.contains("free_form") && table.contains("dycot/as"), "{table}");
    assert_eq!(table.matches(" 3/4 ").count(), 4, "{table}");
    assert_eq!(table.matches(" 2/4 ").count(), 4, "{table}");
}

#[test]
fn a_free_form_search_against_a_fake_ollama_server() {
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
    let seen: Arc<Mutex<Vec<Value>>> = Arc::default();
    let url = rt.block_on(async {
        let app = Router::new()
            .route(
                "/api/chat",
                post(|AxState(seen): AxState<Arc<Mutex<Vec<Value>>>>, Json(body): Json<Value>| async move {
                    seen.lock().unwrap().push(body.clone());
                    let prompt = body["messages"][0]["content"].as_str().unwrap_or("").to_string();
                    let seed = body["options"]["seed"].as_u64().unwrap_or(0);
                    let model = body["model"].clone();
                    Json(json!({"model": model, "message": {"role": "assistant", "content": scripted(&prompt, seed)}, "done": true, "prompt_eval_count": 10, "eval_count": 10}))
                }),
            )
            .with_state(seen.clone());
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap();
        tokio::spawn(async move { axum::serve(listener, app).await.unwrap() });
        format!("http://{addr}")
    });
    let dir = tmp("ollama");
    let mut cfg = small(2, 4);
    cfg.llm.backend = BackendKind::Ollama;
    cfg.llm.url = Some(url);
    cfg.search.method = Method::Dycot;
    let out = dir.join("run");
    let s = rt
        .block_on(search::run(
            cfg,
            RunOptions { dir: out.clone(), resume: false, verbose: true, iterations: None, ..Default::default() },
        ))
        .unwrap();

    let it0 = &s.iterations[0];
    assert_eq!(it0.mode, dycot::run::Mode::FreeForm, "auto mode is free-form on Ollama");
    let c = &it0.candidates;
    // Good code trains.
    assert_eq!(c[0].status().to_string(), "trained");
    assert!(!c[0].repaired());
    // Broken code: the compile error names the snippet line, Repair fixes it.
    assert!(c[1].repaired() && c[1].usable(), "{:?}", c[1].attempts);
    assert_eq!(c[1].attempts[0].error_kind, Some(FailureKind::Sandbox(dycot_engine::ErrorKind::Compile)));
    assert!(c[1].attempts[0].error.as_deref().unwrap().contains("line 2"), "{:?}", c[1].attempts[0].error);
    // Code that traps once the policy learns: training stops with the step and the trap goes
    // to Repair; both repairs fail to compile, and the structured fallback's reward trains.
    let kinds: Vec<Option<&str>> = c[2].attempts.iter().map(|a| a.error_kind.as_ref().map(|k| k.as_str())).collect();
    assert_eq!(kinds, [Some("trap"), Some("compile"), Some("compile"), None], "{:?}", c[2].attempts);
    assert!(c[2].attempts[0].error.as_deref().unwrap().contains("stayed up"), "{:?}", c[2].attempts[0]);
    assert_eq!((c[2].origin.as_str(), c[2].status().to_string().as_str()), ("fallback", "trained"));
    // Code that never compiles: two repairs fail, then the structured fallback gives a reward.
    let kinds: Vec<Option<&str>> = c[3].attempts.iter().map(|a| a.error_kind.as_ref().map(|k| k.as_str())).collect();
    assert_eq!(kinds, [Some("compile"), Some("compile"), Some("compile"), None], "{:?}", c[3].attempts);
    assert_eq!((c[3].origin.as_str(), c[3].mode), ("fallback", dycot::run::Mode::Structured));
    assert_eq!(c[3].status().to_string(), "trained");
    // The free-form Analysis answer's code block is the next iteration's first candidate.
    assert_eq!(s.iterations[1].candidates[0].origin.as_str(), "analysis");
    assert_eq!(s.iterations[1].candidates[0].status().to_string(), "trained");
    // Requests carried the stage's model from the Table 1 pools and the controller's temperature.
    let bodies = seen.lock().unwrap();
    let think = bodies
        .iter()
        .find(|b| b["messages"][0]["content"].as_str().unwrap().contains("DO NOT WRITE ANY CODE"))
        .unwrap();
    assert_eq!(think["model"], "deepseek-r1:8b");
    let t1 = s.iterations[1].temperature;
    assert!(bodies.iter().any(|b| (b["options"]["temperature"].as_f64().unwrap() - t1).abs() < 1e-6
        && seed_slot(b["options"]["seed"].as_u64().unwrap()).is_some_and(|(_, k, _, _)| k == 1)));
}

#[test]
fn a_replay_that_runs_dry_or_a_model_it_lacks_is_an_error_not_a_finished_run() {
    let dir = tmp("dry");
    let script = [entry("think", "think", 0, None, PLAN), entry("code", "code", 0, Some(0), GOOD)];
    let cfg = replayed(&dir, &script, 1, 2);
    let err = try_run(cfg.clone(), &dir.join("run"), false, None).unwrap_err();
    let msg = format!("{err:#}");
    assert!(msg.contains("no recorded answer left") && msg.contains("Code stage"), "{msg}");
    assert!(!dir.join("run/iter-00/candidates.json").exists());
    let mut fixed = cfg;
    fixed.search.fixed_model = Some("nosuchmodel".into());
    let err = try_run(fixed, &dir.join("fixed"), false, None).unwrap_err();
    let msg = format!("{err:#}");
    assert!(msg.contains("nosuchmodel") && msg.contains("qwen2.5-coder:7b"), "{msg}");
}

#[test]
fn the_human_baseline_trains_the_builtin_reward_without_an_llm() {
    let dir = tmp("human");
    let mut cfg = small(3, 2);
    cfg.search.method = Method::Human;
    // No model is needed: a missing GGUF must not matter.
    cfg.llm.model_path = Some(dir.join("missing.gguf"));
    let s = run(cfg, &dir.join("run"), false);
    assert_eq!(s.iterations.len(), 1);
    assert!(s.iterations[0].candidates.iter().all(|c| c.origin == Origin::Builtin && c.status() == Status::Trained));
    let curve = |j: usize| {
        s.iterations[0].candidates[j].train.as_ref().unwrap().curve.iter().map(|p| p.fitness_mean).collect::<Vec<_>>()
    };
    assert_ne!(curve(0), curve(1), "the seeds differ per candidate");
}

#[test]
fn eureka_reflects_on_the_best_reward_and_zero_shot_stops_after_one_iteration() {
    let dir = tmp("baselines");
    let transcript = dir.join("script.jsonl");
    let script = [
        entry("code", "code", 0, Some(0), "alive = 1.0 - t.pole_angle().abs()\n"),
        entry("code", "code", 0, Some(1), "lean = t.pole_angle()\n"),
        entry("code", "code", 1, Some(0), "alive = 1.0 - t.pole_angle().abs() * 2.0\n"),
        entry("code", "code", 1, Some(1), "alive = 0.5\n"),
    ];
    std::fs::write(&transcript, script.iter().map(|e| format!("{e}\n")).collect::<String>()).unwrap();
    let mut cfg = small(2, 2);
    cfg.llm.backend = BackendKind::Replay;
    cfg.llm.replay = Some(transcript.clone());
    cfg.search.mode = ModeChoice::Structured;
    cfg.search.method = Method::Eureka;
    let out = dir.join("eureka");
    let s = run(cfg.clone(), &out, false);
    assert_eq!(s.iterations.len(), 2);
    assert!(
        s.iterations.iter().all(|it| it.temperature == 1.0 && !it.models.contains_key(&Stage::Think)),
        "fixed temperature, no Think"
    );
    assert!(s.temperature.trace().is_empty(), "no temperature controller");
    let calls: Vec<Value> = std::fs::read_to_string(out.join("transcript.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let second = calls.iter().find(|c| c["iteration"] == 1).unwrap();
    let prompt = second["messages"][0]["content"].as_str().unwrap();
    assert!(prompt.contains("We trained a policy on this reward") && prompt.contains("fitness: ["), "{prompt}");
    assert!(calls.iter().all(|c| c["model"] == "qwen2.5-coder:7b"), "one model");

    let mut zs = cfg;
    zs.search.method = Method::ZeroShot;
    zs.search.iterations = 5;
    zs.search.fixed_temperature = Some(0.3);
    let s = run(zs, &dir.join("zero-shot"), false);
    assert_eq!(s.iterations.len(), 1, "zero-shot does not iterate");
    assert_eq!(s.iterations[0].temperature, 0.3);
    assert!(s.iterations[0].analysis.is_none());
}

#[test]
fn hand_edited_run_files_are_errors_naming_the_file_not_panics() {
    use dycot::run::{Candidate, Mode};
    let dir = tmp("edited");
    let out = dir.join("run");
    std::fs::create_dir_all(out.join("iter-00")).unwrap();
    let mut cfg = small(1, 2);
    cfg.search.method = Method::Human;
    cfg.search.train_steps = 512;
    cfg.ppo.n_steps = 256;
    cfg.ppo.eval_freq = 512;
    cfg.ppo.eval_episodes = 1;
    std::fs::write(out.join("config.toml"), toml::to_string(&cfg).unwrap()).unwrap();
    std::fs::write(out.join("events.jsonl"), "").unwrap();
    let resume = || {
        let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
        rt.block_on(search::run(
            RunConfig::default(),
            RunOptions { dir: out.clone(), resume: true, verbose: false, iterations: None, ..Default::default() },
        ))
    };
    let write_candidates = |indices: &[u32]| {
        let cands: Vec<Candidate> =
            indices.iter().map(|&j| Candidate::new(0, j, Origin::Builtin, Mode::Structured, "builtin", 0.0)).collect();
        let saved = (std::collections::BTreeMap::<String, String>::new(), None::<()>, None::<String>, cands);
        std::fs::write(out.join("iter-00/candidates.json"), serde_json::to_string(&saved).unwrap()).unwrap();
    };
    // The stage checkpoint says candidate 5 where there are two.
    write_candidates(&[0, 5]);
    let err = format!("{:#}", resume().unwrap_err());
    assert!(err.contains("candidates.json") && err.contains("candidate 5"), "{err}");
    write_candidates(&[0, 1]);
    let s = resume().unwrap();
    assert!(s.finished && s.iterations[0].candidates.len() == 2);

    // state.json with a best candidate that does not exist, or unusable temperature bounds.
    let original = std::fs::read_to_string(out.join("state.json")).unwrap();
    let edit = |f: &dyn Fn(&mut Value)| {
        let mut st: Value = serde_json::from_str(&original).unwrap();
        f(&mut st);
        std::fs::write(out.join("state.json"), st.to_string()).unwrap();
    };
    edit(&|st| st["iterations"][0]["best"] = json!(9));
    let err = format!("{:#}", resume().unwrap_err());
    assert!(err.contains("state.json") && err.contains("best candidate 9"), "{err}");
    edit(&|st| st["iterations"][0]["candidates"][1]["index"] = json!(1000));
    let err = format!("{:#}", resume().unwrap_err());
    assert!(err.contains("state.json") && err.contains("candidate 1000"), "{err}");
    edit(&|st| {
        st["temperature"]["cfg"]["min"] = json!(2.0);
        st["temperature"]["cfg"]["max"] = json!(0.5);
    });
    let err = format!("{:#}", resume().unwrap_err());
    assert!(err.contains("state.json") && err.contains("min <= max"), "{err}");
    std::fs::write(out.join("state.json"), original).unwrap();
    assert!(resume().unwrap().finished);
}

#[test]
fn run_configs_with_panicking_values_are_refused_with_an_explanation() {
    for (text, want) in [
        ("[search.temperature]\nmin = 1.0\nmax = 0.1\n", "min <= max"),
        ("[search.temperature]\nmomentum = nan\n", "momentum"),
        ("[search.temperature]\nmax = inf\n", "max"),
        ("[search.selector]\nepsilon_start = nan\n", "epsilon_start"),
        ("[search]\neureka_temperature = nan\n", "eureka_temperature"),
        ("[ppo]\nclip_range_vf = -0.2\n", "clip_range_vf"),
        ("[ppo]\nclip_range_vf = nan\n", "clip_range_vf"),
        ("[ppo]\nent_coef = inf\n", "ent_coef"),
    ] {
        let err = format!("{:#}", RunConfig::from_toml(text).unwrap_err());
        assert!(err.contains(want), "{text}: {err}");
    }
}

#[test]
fn a_run_whose_backend_is_down_stops_resumably() {
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
    // A port nothing listens on: bind, note it, close.
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let dir = tmp("down");
    let out = dir.join("run");
    let mut cfg = small(1, 2);
    cfg.llm.backend = BackendKind::Ollama;
    cfg.llm.url = Some(format!("http://127.0.0.1:{port}"));
    cfg.llm.attempts = 1;
    let err = rt
        .block_on(search::run(
            cfg.clone(),
            RunOptions { dir: out.clone(), resume: false, verbose: false, iterations: None, ..Default::default() },
        ))
        .unwrap_err();
    let msg = format!("{err:#}");
    assert!(msg.contains("ollama") && msg.contains(&format!("127.0.0.1:{port}")) && msg.contains("--resume"), "{msg}");
    assert!(!out.join("iter-00/candidates.json").exists(), "failed candidates were checkpointed");
    // Resuming while it is still down stops the same way (the run is not "finished").
    let err = rt
        .block_on(search::run(
            cfg,
            RunOptions { dir: out.clone(), resume: true, verbose: false, iterations: None, ..Default::default() },
        ))
        .unwrap_err();
    assert!(format!("{err:#}").contains("cannot connect"), "{err:#}");
}

#[test]
fn a_run_killed_after_any_llm_call_resumes_without_asking_again_and_ends_the_same() {
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
    let (url, calls) = fake_ollama(&rt);
    let dir = tmp("killed");
    let mut cfg = small(2, 3);
    cfg.llm.backend = BackendKind::Ollama;
    cfg.llm.url = Some(url);
    cfg.search.method = Method::Dycot;
    let whole = dir.join("whole");
    let straight = rt
        .block_on(search::run(
            cfg.clone(),
            RunOptions { dir: whole.clone(), resume: false, verbose: false, iterations: None, ..Default::default() },
        ))
        .unwrap();
    let total = *calls.lock().unwrap();
    let transcript = std::fs::read_to_string(whole.join("transcript.jsonl")).unwrap();
    let lines: Vec<&str> = transcript.lines().collect();
    assert_eq!(lines.len() as u32, total);
    // Killed after Think, mid-Code, after the repairs, after the first Analysis, and with the
    // last line cut in half by the kill.
    for kept in [1, 2, lines.len() / 2, lines.len() - 1] {
        for cut in [false, true] {
            let run = dir.join(format!("kill-{kept}-{cut}"));
            std::fs::create_dir_all(&run).unwrap();
            std::fs::copy(whole.join("config.toml"), run.join("config.toml")).unwrap();
            std::fs::write(run.join("events.jsonl"), "").unwrap();
            let mut text: String = lines[..kept].iter().map(|l| format!("{l}\n")).collect();
            if cut {
                text.push_str(&lines[kept][..lines[kept].len() / 2]);
            }
            std::fs::write(run.join("transcript.jsonl"), text).unwrap();
            let before = *calls.lock().unwrap();
            // Where requests go is named again on resume, as `--llm ollama --url URL` does.
            let resumed = rt
                .block_on(search::run(
                    cfg.clone(),
                    RunOptions {
                        dir: run.clone(),
                        resume: true,
                        verbose: false,
                        iterations: None,
                        ..Default::default()
                    },
                ))
                .unwrap();
            let asked = *calls.lock().unwrap() - before;
            assert_eq!(
                asked as usize,
                lines.len() - kept,
                "kept {kept} (cut {cut}): the resumed run asked {asked} calls"
            );
            assert_eq!(outcome(&resumed), outcome(&straight), "kept {kept} (cut {cut})");
        }
    }
}

#[test]
fn fuzzer_findings_reach_repair_before_training_and_are_counted() {
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
    let (url, _) = fake_ollama_answering(&rt, scripted_fuzz);
    let dir = tmp("fuzz-search");
    let mut cfg = small(1, 2);
    cfg.llm.backend = BackendKind::Ollama;
    cfg.llm.url = Some(url);
    cfg.search.fuzz_seconds = 10.0;
    let out = dir.join("run");
    let s = rt
        .block_on(search::run(
            cfg.clone(),
            RunOptions { dir: out.clone(), resume: false, verbose: true, iterations: None, ..Default::default() },
        ))
        .unwrap();
    let c = &s.iterations[0].candidates;
    // Both passed the smoke check; the fuzzer sent them to Repair, which fixed them.
    for (cand, kind) in
        [(&c[0], FailureKind::RewardHacking), (&c[1], FailureKind::Sandbox(dycot_engine::ErrorKind::Trap))]
    {
        assert_eq!(cand.attempts[0].error_kind, Some(kind.clone()), "{:?}", cand.attempts);
        assert_eq!(cand.fuzz.len(), 1, "{:?}", cand.fuzz);
        assert!(
            cand.fuzz[0].blocked && cand.fuzz[0].attempt == 0 && cand.fuzz[0].kind == kind.as_str(),
            "{:?}",
            cand.fuzz
        );
        assert!(cand.repaired() && cand.status() == Status::Trained, "{:?}", cand.attempts);
        assert_eq!(cand.train.as_ref().unwrap().steps, cfg.search.train_steps);
    }
    assert!(c[1].attempts[0].error.as_deref().unwrap().contains("line 4: panic!"), "{:?}", c[1].attempts[0].error);
    let row = dycot::report::compare_row(&out).unwrap();
    assert_eq!((row.outcomes.fuzz_findings, row.outcomes.fuzz_blocked), (2, 2));
    assert_eq!(row.fuzz_steps_saved, 2 * cfg.search.train_steps);
    assert!(dycot::report::compare_table(&[row]).contains("2/2"));
    dycot::report::write(&out, &out.join("report.html")).unwrap();
    let html = std::fs::read_to_string(out.join("report.html")).unwrap();
    assert!(html.contains("reward_hacking [degenerate_play] → repair"), "the report lists the finding");

    // With `fuzz_hacking = "train"` the hacking reward trains; the finding is feedback.
    cfg.search.candidates = 1;
    cfg.search.fuzz_hacking = dycot::run::HackingPolicy::Train;
    let out = dir.join("train-anyway");
    let s = rt
        .block_on(search::run(
            cfg,
            RunOptions { dir: out, resume: false, verbose: false, iterations: None, ..Default::default() },
        ))
        .unwrap();
    let c = &s.iterations[0].candidates[0];
    assert!(
        !c.fuzz[0].blocked && c.attempts.len() == 1 && c.status() == Status::Trained,
        "{:?} {:?}",
        c.fuzz,
        c.attempts
    );
}

/// With `search.think_every_iteration` the Think stage runs on every iteration, and the Code
/// prompt of a later iteration carries the fresh decomposition and the previous Analysis.
#[test]
fn think_every_iteration_thinks_again_with_the_analysis_after_it() {
    let dir = tmp("think-every");
    let transcript = dir.join("script.jsonl");
    let analysis = r#"{"reasoning":"ANALYSIS-MARK centering matters less","components":[
      {"name":"upright","why":"keep","observables":["pole_angle"],"intent":"encourage","normalization":"none","weight":2.0},
      {"name":"centered","why":"smaller","observables":["cart_position"],"intent":"discourage","normalization":"tanh","weight":0.1}]}"#;
    let script = [
        entry("think", "think", 0, None, PLAN),
        entry("code", "code", 0, Some(0), GOOD),
        entry("analysis", "analysis", 0, None, analysis),
        entry("think", "think", 1, None, PLAN),
        entry("code", "code", 1, Some(1), GOOD),
    ];
    std::fs::write(&transcript, script.iter().map(|e| format!("{e}\n")).collect::<String>()).unwrap();
    let mut cfg = small(2, 2);
    cfg.search.candidates = 1;
    cfg.llm.backend = BackendKind::Replay;
    cfg.llm.replay = Some(transcript);
    cfg.search.mode = ModeChoice::Structured;
    cfg.search.think_every_iteration = true;
    cfg.search.train_seed_per_iteration = true;
    let out = dir.join("run");
    let s = run(cfg, &out, false);
    assert!(s.finished);
    // Each iteration trains with a seed of its own, recorded with the training.
    let seeds: Vec<Option<u64>> =
        s.iterations.iter().map(|it| it.candidates[0].train.as_ref().and_then(|t| t.seed)).collect();
    assert!(seeds.iter().all(Option::is_some) && seeds[0] != seeds[1], "{seeds:?}");
    let thinks = think_iterations(&out);
    assert_eq!(thinks, [0, 1], "one Think per iteration");
    assert!(s.iterations[1].models.contains_key(&Stage::Think));
    let content = s.iterations[1].analysis_content.as_deref().unwrap();
    let (think_at, analysis_at) = (content.find("keep the pole up"), content.find("ANALYSIS-MARK"));
    assert!(think_at.is_some() && analysis_at.is_some() && think_at < analysis_at, "{content}");
}

/// A plan none of whose rewards trained is thought again on the next iteration (at that
/// iteration's seed), and its fresh plan is the one followed; with
/// `search.rethink_unproductive_plan` off the next iteration keeps the failed plan.
#[test]
fn a_plan_that_trained_nothing_is_thought_again() {
    let fresh = r#"{"objective":"balance","components":[
      {"name":"level","why":"the pole must stay vertical","observables":["pole_angle"],"intent":"encourage","normalization":"none","weight":1.0}]}"#;
    for rethink in [true, false] {
        let dir = tmp(if rethink { "rethink" } else { "no-rethink" });
        let transcript = dir.join("script.jsonl");
        let mut script = vec![
            entry("think", "think", 0, None, PLAN),
            // Outside the grammar, and no repairs: iteration 0 trains nothing.
            entry("code", "code", 0, Some(0), "upright = t.pole_angle().ln()\ncentered = 1.0\n"),
        ];
        script.push(match rethink {
            true => entry("think", "think", 1, None, fresh),
            false => entry("code", "code", 1, Some(0), GOOD),
        });
        if rethink {
            script.push(entry("code", "code", 1, Some(0), "level = 1.0 - t.pole_angle().abs() * 4.0\n"));
        }
        std::fs::write(&transcript, script.iter().map(|e| format!("{e}\n")).collect::<String>()).unwrap();
        let mut cfg = small(2, 1);
        cfg.llm.backend = BackendKind::Replay;
        cfg.llm.replay = Some(transcript);
        cfg.search.mode = ModeChoice::Structured;
        cfg.search.repair_attempts = 0;
        cfg.search.rethink_unproductive_plan = rethink;
        let out = dir.join("run");
        let s = run(cfg, &out, false);
        assert!(s.finished && s.iterations[0].best_candidate().is_none());
        let thinks = think_iterations(&out);
        let plan: Vec<&str> =
            s.iterations[1].plan.iter().flat_map(|p| &p.components).map(|c| c.name.as_str()).collect();
        let trained = s.iterations[1].candidates[0].status() == Status::Trained;
        match rethink {
            true => assert!(thinks == [0, 1] && plan == ["level"] && trained, "{thinks:?} {plan:?}"),
            false => assert!(thinks == [0] && plan == ["upright", "centered"] && trained, "{thinks:?} {plan:?}"),
        }
    }
}
