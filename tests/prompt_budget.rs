//! Every stage's prompt fits the default embedded model's context with the default answer
//! budgets, on every built-in env, measured in the model's own tokens. The inputs are the
//! largest each stage allows: plans of the most components with the most observables and the
//! longest texts the schema permits, answers as long as their budgets, diagnostics beyond
//! their cut, and training curves longer than Analysis lists.

use dycot::run::{Candidate, Iteration, Method, Mode, Origin, SearchConfig, TrainOutcome};
use dycot::run::{ComponentPlan, Intent, Line, Normalization, Plan};
use dycot::search::prompt::{CodeJob, RepairInput, StagePrompts, MAX_DIAGNOSTIC_CHARS};
use dycot::search::structured::MAX_COMPONENTS;
use dycot_envs::EnvDescriptor;
use dycot_llm::embedded::{default_model_path, Embedded};
use dycot_llm::{Backend, Client, Request, RetryPolicy};
use dycot_ppo::EvalPoint;

fn client() -> Client {
    let path = default_model_path();
    assert!(path.is_file(), "{} is missing: run `bash scripts/bootstrap.sh`", path.display());
    Client::new(Backend::Embedded(Embedded::load(&path, 1).unwrap()), 1, RetryPolicy::default(), None)
}

/// Text of about `tokens` tokens of English.
fn prose(tokens: u32) -> String {
    "the agent should keep its balance while moving forward steadily ".repeat(tokens as usize / 10 + 1)
}

/// The largest plan Think may return: every component with three observables and the longest
/// texts the schema allows, over the env's longest names.
fn worst_plan(d: &EnvDescriptor) -> Plan {
    let mut names = d.accessor_names();
    names.sort_by_key(|n| std::cmp::Reverse(n.len()));
    Plan {
        objective: "o".repeat(240),
        components: (0..MAX_COMPONENTS)
            .map(|i| ComponentPlan {
                name: format!("component_number_{i:07}"),
                observables: names.iter().cycle().skip(3 * i).take(3).map(|s| s.to_string()).collect(),
                intent: Intent::Encourage,
                normalization: Normalization::Tanh,
                weight: 0.5,
                why: "w".repeat(160),
            })
            .collect(),
    }
}

fn worst_lines(plan: &Plan) -> Vec<Line> {
    plan.components
        .iter()
        .map(|c| {
            let expr = format!("(t.{0}() - t.obs.{0}()).abs().min(1.0) * 2.0 + t.{0}().tanh()", c.observables[0]);
            Line { name: c.name.clone(), expr: expr.clone(), rust: expr }
        })
        .collect()
}

fn trained(d: &EnvDescriptor, k: u32, j: u32, plan: &Plan) -> Candidate {
    let mut c = Candidate::new(k, j, Origin::Code, Mode::Structured, "SmolLM2-135M-Instruct.Q4_1", 0.7);
    c.lines = Some(worst_lines(plan));
    c.snippet =
        Some(format!("// {}\nfn compute_reward(t: &Transition, c: &mut Components) -> f32 {{ 0.0 }}\n", prose(256)));
    c.components = plan.components.iter().map(|p| p.name.clone()).collect();
    let point = |i: u64| EvalPoint {
        steps: 2048 * i,
        fitness_mean: 123.456,
        fitness_std: 12.345,
        success_rate: 0.5,
        shaped_return: Some(-1234.56),
        components: c.components.iter().map(|n| (n.clone(), -0.123)).collect(),
        wall_seconds: 1.0,
    };
    c.train = Some(TrainOutcome {
        fitness: 123.4,
        fitness_std: 1.0,
        success_rate: 0.5,
        best_fitness: 150.0,
        steps_to_threshold: None,
        steps: 40_960,
        wall_seconds: 10.0,
        curve: (1..=20).map(point).collect(),
        error: None,
        score: 0.3,
        failed_attempts: Vec::new(),
        policy_steps: None,
        test: None,
        seed: Some(0),
    });
    let _ = d;
    c
}

#[test]
fn every_stage_prompt_fits_the_default_context_on_every_env() {
    let client = client();
    let search = SearchConfig::default();
    let dir = dycot::prompts::default_dir();
    let mut report = Vec::new();
    for &d in dycot_envs::all() {
        let sp = StagePrompts { dir: &dir, env: d, search: &search };
        let plan = worst_plan(d);
        let job = |method: Method, mode: Mode, plan: Option<Plan>| CodeJob {
            k: 1,
            j: 3,
            model: "m".into(),
            temperature: 0.7,
            mode,
            method,
            plan,
            analysis_content: prose(search.think_tokens),
            previous: Some(worst_lines(&worst_plan(d))),
            reflection: prose(300),
        };
        let faulty = prose(search.code_tokens * 2);
        let error = format!(
            "compile error: {}\n{}",
            "e".repeat(MAX_DIAGNOSTIC_CHARS * 2),
            "c".repeat(MAX_DIAGNOSTIC_CHARS * 2)
        );
        let repair = RepairInput { error_kind: "compile", error: &error, faulty: &faulty, n: 1 };
        let it = Iteration {
            k: 1,
            mode: Mode::Structured,
            temperature: 0.7,
            models: Default::default(),
            plan: Some(plan.clone()),
            analysis_content: None,
            candidates: (0..search.candidates).map(|j| trained(d, 1, j, &plan)).collect(),
            entropy: 0.5,
            confidence: 1.0,
            best_score: Some(0.3),
            best: Some(0),
            analysis: None,
            // The longest note a person may give (`--human-feedback`).
            feedback: Some(prose(1000).chars().take(dycot::human::MAX_NOTE_CHARS).collect()),
            seconds: 1.0,
        };
        let best = &it.candidates[0];
        let mut stages: Vec<(String, Request)> = Vec::new();
        for mode in [Mode::Structured, Mode::FreeForm] {
            stages.push((format!("think {mode:?}"), sp.think(1, "m", 0.7, mode).unwrap()));
            for method in [Method::Dycot, Method::Eureka, Method::ZeroShot] {
                let with_plan = job(method, mode, Some(plan.clone()));
                stages.push((format!("code {method:?} {mode:?}"), sp.code(&with_plan, mode).unwrap()));
                stages.push((
                    format!("repair {method:?} {mode:?}"),
                    sp.repair(&with_plan, 3, mode, "m", &repair).unwrap(),
                ));
            }
            // The free-form fallback: structured, no plan.
            stages.push((
                format!("code fallback {mode:?}"),
                sp.code(&job(Method::ZeroShot, mode, None), Mode::Structured).unwrap(),
            ));
            stages.push((format!("analysis {mode:?}"), sp.analysis(&it, best, "m", mode, 20.0).unwrap()));
        }
        // Free-form AssemblyScript prompts.
        let as_search = SearchConfig { lang: dycot_engine::Lang::AssemblyScript, ..search.clone() };
        let sp_as = StagePrompts { dir: &dir, env: d, search: &as_search };
        for method in [Method::Dycot, Method::Eureka, Method::ZeroShot] {
            let with_plan = job(method, Mode::FreeForm, Some(plan.clone()));
            let code = sp_as.code(&with_plan, Mode::FreeForm).unwrap();
            assert!(code.messages[0].content.contains("AssemblyScript"), "{method:?}");
            stages.push((format!("code {method:?} as"), code));
            stages.push((
                format!("repair {method:?} as"),
                sp_as.repair(&with_plan, 3, Mode::FreeForm, "m", &repair).unwrap(),
            ));
        }
        stages.push(("analysis as".into(), sp_as.analysis(&it, best, "m", Mode::FreeForm, 20.0).unwrap()));
        for (stage, req) in &stages {
            let b = client.budget(req).unwrap();
            assert!(b.exact, "counted by the tokenizer");
            assert!(
                b.fits(),
                "{}: {stage}: {} prompt + {} answer tokens > {} context",
                d.id,
                b.prompt_tokens,
                b.answer_tokens,
                b.context
            );
            report.push(format!("{} {stage}: {} + {} of {}", d.id, b.prompt_tokens, b.answer_tokens, b.context));
        }
    }
    eprintln!("{}", report.join("\n"));
}

#[test]
fn a_prompt_that_cannot_fit_is_a_typed_error_naming_stage_counts_and_settings_and_is_not_sent() {
    let client = client().with_context_tokens(512);
    let search = SearchConfig::default();
    let dir = dycot::prompts::default_dir();
    let d = dycot_envs::descriptor("ant").unwrap();
    let sp = StagePrompts { dir: &dir, env: d, search: &search };
    let req = sp.think(0, "SmolLM2-135M-Instruct.Q4_1", 0.7, Mode::Structured).unwrap();
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
    let err = rt.block_on(client.complete(&req)).unwrap_err();
    let msg = err.to_string();
    assert_eq!(err.kind(), "prompt_too_long", "{msg}");
    assert!(
        msg.contains("think prompt is") && msg.contains("512-token context") && msg.contains("llm.context_tokens"),
        "{msg}"
    );
    assert!(msg.contains("search.think_tokens") && msg.contains("tokenizer"), "{msg}");
}
