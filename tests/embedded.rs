//! The embedded backend on the real default model (SmolLM2-135M-Instruct, fetched by
//! `scripts/bootstrap.sh`): it generates, honours seeds, and follows a grammar.

use dycot_llm::embedded::{default_model_path, Embedded};
use dycot_llm::{Backend, Client, Message, Request, RetryPolicy, Stage};

fn client() -> Client {
    let path = default_model_path();
    assert!(path.is_file(), "{} is missing: run `bash scripts/bootstrap.sh`", path.display());
    Client::new(
        Backend::Embedded(Embedded::load(&path, 1).unwrap()),
        1,
        RetryPolicy { attempts: 1, ..RetryPolicy::default() },
        None,
    )
}

fn req(text: &str, temperature: f32, seed: u64, max_tokens: u32) -> Request {
    let mut r = Request::new(
        Stage::Code,
        "SmolLM2-135M-Instruct.Q4_1",
        vec![Message::system("You are a helpful assistant."), Message::user(text)],
    );
    r.temperature = temperature;
    r.seed = Some(seed);
    r.max_tokens = max_tokens;
    r
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn generates_deterministically_per_seed_and_follows_grammars() {
    let c = client();
    let a = c.complete(&req("Name one colour.", 0.8, 7, 12)).await.unwrap();
    assert!(!a.text.trim().is_empty());
    assert!(a.completion_tokens > 0 && a.completion_tokens <= 12 && a.prompt_tokens > 5, "{a:?}");
    assert_eq!(a.backend, "embedded");
    let b = c.complete(&req("Name one colour.", 0.8, 7, 12)).await.unwrap();
    assert_eq!(a.text, b.text, "same seed, same text");
    let texts: std::collections::HashSet<String> = (0..4).map(|s| s + 100).map(|s| futures_text(&c, s)).collect();
    assert!(texts.len() > 1, "different seeds should differ at temperature 1.2: {texts:?}");

    // A grammar of reward expressions over named observables: every sample is in the language.
    // At most two terms, so every sentence fits the token budget (forced text costs ~1 token
    // per character or two).
    let mut g = req("Write a reward expression for keeping a pole upright.", 1.0, 3, 120);
    g.grammar = Some(
        r#"root ::= term (" + " term)?
term ::= num " * " obs
obs ::= "t.pole_angle().abs()" | "t.cart_position().abs()" | "t.cart_velocity()"
num ::= "-"? [0-9] "." [0-9]"#
            .to_string(),
    );
    for seed in 0..3 {
        g.seed = Some(seed);
        let out = c.complete(&g).await.unwrap();
        assert!(out.completion_tokens < 120, "the grammar's sentence must end on its own: {:?}", out.text);
        for term in out.text.split(" + ") {
            let (num, obs) = term.split_once(" * ").unwrap_or_else(|| panic!("not in the grammar: {:?}", out.text));
            num.parse::<f32>().unwrap();
            assert!(
                ["t.pole_angle().abs()", "t.cart_position().abs()", "t.cart_velocity()"].contains(&obs),
                "{:?}",
                out.text
            );
        }
    }
    // A JSON schema constrains the output to JSON.
    let mut j = req("Give a reward component.", 0.7, 1, 60);
    j.json_schema = Some(
        serde_json::json!({"type": "object", "properties": {"name": {"type": "string", "maxLength": 12}, "weight": {"type": "number"}}, "required": ["name", "weight"]}),
    );
    let out = c.complete(&j).await.unwrap();
    let v: serde_json::Value = serde_json::from_str(&out.text).unwrap();
    assert!(v["name"].is_string() && v["weight"].is_number(), "{v}");
}

fn futures_text(c: &Client, seed: u64) -> String {
    let rt = tokio::runtime::Handle::current();
    tokio::task::block_in_place(|| rt.block_on(c.complete(&req("Name one colour.", 1.2, seed, 8)))).unwrap().text
}

#[test]
fn a_missing_model_file_says_how_to_get_it() {
    let e = Embedded::load(std::path::Path::new("/nonexistent/model.gguf"), 1).unwrap_err();
    assert!(e.to_string().contains("bootstrap"), "{e}");
}

#[test]
fn with_the_embedded_backend_every_pool_holds_the_loaded_model() {
    use dycot_llm::config::LlmConfig;
    use dycot_llm::Stage;
    let cfg = LlmConfig::default();
    let client = cfg.client(None).expect("the default config loads the bootstrapped model");
    let pools = cfg.pools_for(client.backend());
    for role in [Stage::Think, Stage::Code, Stage::Repair, Stage::Analysis] {
        assert_eq!(pools.of(role), ["SmolLM2-135M-Instruct.Q4_1"]);
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn concurrent_generations_on_one_model_both_succeed() {
    let path = default_model_path();
    let c = Client::new(
        Backend::Embedded(Embedded::load(&path, 1).unwrap()),
        2,
        RetryPolicy { attempts: 1, ..RetryPolicy::default() },
        None,
    );
    let (r1, r2) = (req("Name one colour.", 0.0, 1, 6), req("Name one colour.", 0.0, 1, 6));
    let (a, b) = tokio::join!(c.complete(&r1), c.complete(&r2));
    let (a, b) = (a.unwrap(), b.unwrap());
    // Greedy sampling: the same prompt gives the same text, whatever runs alongside.
    assert_eq!(a.text, b.text);
    assert!(!a.text.trim().is_empty());
}

/// The structured Code stage on the real model: the grammar generated from the CartPole
/// descriptor yields lines the host parses, and the assembled reward compiles in the sandbox.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn structured_code_answers_parse_and_compile() {
    use dycot::search::structured::{assemble, code_grammar, parse_lines, parse_plan};
    let d = dycot_envs::descriptor("cartpole").unwrap();
    let plan = parse_plan(
        r#"{"objective":"balance","components":[
        {"name":"upright","why":"","observables":["pole_angle"],"intent":"encourage","normalization":"none","weight":1.0},
        {"name":"centered","why":"","observables":["cart_position"],"intent":"discourage","normalization":"tanh","weight":0.3}]}"#,
        d,
    )
    .unwrap();
    let names: Vec<String> = plan.components.iter().map(|c| c.name.clone()).collect();
    let c = client();
    let compiler = dycot_engine::Compiler::default();
    let mut complete = 0;
    for seed in 0..3 {
        let mut r = req(
            "Write one reward formula per line for: upright (pole_angle), centered (cart_position).",
            0.8,
            seed,
            160,
        );
        r.grammar = Some(code_grammar(d, Some(&plan)));
        let out = c.complete(&r).await.unwrap();
        if out.completion_tokens >= 160 {
            continue; // cut by the token budget; the search sends such answers to Repair
        }
        complete += 1;
        let lines = parse_lines(&out.text, d, Some(&names)).unwrap_or_else(|e| panic!("{e}: {:?}", out.text));
        for lang in [dycot_engine::Lang::Rust, dycot_engine::Lang::AssemblyScript] {
            let source = assemble(&lines, Some(&plan), lang, d).unwrap();
            compiler
                .compile(&dycot_engine::Snippet { lang, source: source.clone() }, d)
                .unwrap_or_else(|e| panic!("{e}\n{source}"));
        }
    }
    assert!(complete >= 1, "no answer finished within the budget");
}

/// The default Think prompt of the largest env (Ant: 105 observation values) fits the real
/// model's context and yields a plan the host reads.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_think_stage_on_ant_fits_and_plans() {
    use dycot::run::{Mode, SearchConfig};
    use dycot::search::prompt::StagePrompts;
    use dycot::search::structured::parse_plan;
    let d = dycot_envs::descriptor("ant").unwrap();
    let search = SearchConfig::default();
    let dir = dycot::prompts::default_dir();
    let sp = StagePrompts { dir: &dir, env: d, search: &search };
    let req = sp.think(0, "SmolLM2-135M-Instruct.Q4_1", 0.7, Mode::Structured).unwrap();
    let c = client();
    assert!(c.budget(&req).unwrap().fits());
    let out = c.complete(&req).await.unwrap();
    let plan = parse_plan(&out.text, d).unwrap_or_else(|e| panic!("{e}: {}", out.text));
    assert!(!plan.components.is_empty());
}

/// A request's answer does not depend on what it is generated with: alone, in a batch with
/// others, in another order, with another thread count, beside jobs with the same prompt (whose
/// prompt is decoded once and shared), each job gets the same text (sampled at a temperature
/// with its own seed, one of them under a grammar). This is what lets the backend batch
/// whatever arrives together and a resumed run still end as an uninterrupted one.
#[test]
fn a_batched_job_gets_the_text_it_gets_alone() {
    use dycot_embedded::{EmbeddedModel, Job, Sampling};
    let m = EmbeddedModel::load(&default_model_path()).unwrap();
    let prompt = |t: &str| m.render(&[("user".to_string(), t.to_string())]).unwrap();
    let poem = prompt("Write a short poem about the sea.");
    let s = |seed, max_tokens, grammar: Option<&str>| Sampling {
        temperature: 0.9,
        seed,
        max_tokens,
        grammar: grammar.map(str::to_string),
        ..Sampling::default()
    };
    // Jobs 1 and 3 share a prompt, with their own seeds.
    let jobs = [
        (prompt("Name one colour."), s(1, 24, None)),
        (poem.clone(), s(2, 40, None)),
        (prompt("Count to five."), s(3, 16, Some("root ::= [0-9] (\", \" [0-9])*"))),
        (poem, s(4, 40, None)),
    ];
    let alone: Vec<String> = jobs.iter().map(|(p, s)| m.generate(p, s).unwrap().text).collect();
    assert!(alone.iter().all(|t| !t.is_empty()), "{alone:?}");
    assert_ne!(alone[1], alone[3], "two seeds on one prompt give two texts");
    let batch = |order: &[usize], threads: i32| -> Vec<String> {
        let batched: Vec<Job<'_>> = order.iter().map(|&i| Job { prompt: &jobs[i].0, sampling: &jobs[i].1 }).collect();
        let texts: Vec<String> =
            m.generate_batch(&batched, threads, &mut |_, _| {}).into_iter().map(|r| r.unwrap().text).collect();
        let mut back: Vec<(usize, String)> = order.iter().copied().zip(texts).collect();
        back.sort();
        back.into_iter().map(|(_, t)| t).collect()
    };
    assert_eq!(batch(&[0, 1, 2, 3], 1), alone, "batched, one thread");
    assert_eq!(batch(&[3, 2, 0, 1], 2), alone, "another order, two threads");
    assert_eq!(batch(&[1, 2], 2), alone[1..3].to_vec(), "a subset");
    assert_eq!(batch(&[3, 1], 1), vec![alone[1].clone(), alone[3].clone()], "only the shared prompt");
}
