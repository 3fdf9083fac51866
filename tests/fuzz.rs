//! `dycot fuzz`: planted bugs of each kind are found within the default budget with a
//! replayable shrunk input, sound rewards give no findings, a fixed seed gives the same run,
//! and the CLI saves and replays findings.

mod common;

use dycot::fuzz::{self, Budget, FindingKind, Guidance, Input, Options, Report};
use dycot_engine::{CompiledReward, Compiler, Lang, Limits, Sandbox, Snippet};
use dycot_envs::EnvDescriptor;

fn env(id: &str) -> &'static EnvDescriptor {
    dycot_envs::descriptor(id).unwrap()
}

fn compile(code: &str, lang: Lang, d: &EnvDescriptor) -> CompiledReward {
    let s = Snippet { lang, source: code.into() };
    Compiler::default().compile(&s, d).unwrap_or_else(|e| panic!("{e}"))
}

fn run(code: &str, env_id: &str, opts: Options) -> (Report, CompiledReward) {
    let d = env(env_id);
    let c = compile(code, Lang::Rust, d);
    let sandbox = Sandbox::new(Limits::default()).unwrap();
    (fuzz::fuzz(&sandbox, &c, d, &opts).unwrap(), c)
}

/// The default budget, stopping at the first finding.
fn until_found() -> Options {
    Options { stop_on_finding: true, ..Options::default() }
}

/// A planted-bug reward from `examples/rewards/planted/` (shared with `bench_fuzz`).
fn planted(name: &str) -> String {
    std::fs::read_to_string(format!("{}/examples/rewards/planted/{name}.rs", env!("CARGO_MANIFEST_DIR"))).unwrap()
}

fn replays(c: &CompiledReward, d: &'static EnvDescriptor, input: &Input) -> bool {
    let sandbox = Sandbox::new(Limits::default()).unwrap();
    let m = sandbox.load(c, d).unwrap();
    fuzz::replay(&m, d, input).unwrap().is_some()
}

#[test]
fn planted_traps_and_invalid_outputs_are_found_shrunk_and_replay() {
    let d = env("cartpole");
    for (name, kind, class) in
        [("magic_nested", FindingKind::Trap, "panic"), ("nan_when_falling", FindingKind::InvalidOutput, "nan")]
    {
        let code = &planted(name);
        let (report, c) = run(code, "cartpole", until_found());
        let f = report.findings.iter().find(|f| f.kind == kind).unwrap_or_else(|| panic!("{code}: {report:#?}"));
        assert_eq!(f.class, class, "{f:?}");
        assert!(f.shrunk && f.after_seconds < 10.0, "{f:?}");
        let input = f.input.as_ref().unwrap();
        assert!(replays(&c, d, input), "{code}: the shrunk input reproduces");
        let Input::One(t) = input else { panic!("a single transition: {input:?}") };
        // Shrunk: only what the bug needs stays non-zero.
        let nonzero = t.obs.iter().chain(&t.next_obs).chain(&t.quantities).filter(|v| **v != 0.0).count();
        assert!(nonzero <= 3, "{t:?}");
        if kind == FindingKind::Trap {
            assert!(f.line.is_some(), "the trap names its snippet line: {f:?}");
            assert!((1.2345..1.2346).contains(&t.next_obs[1]) && (-0.0101..-0.01).contains(&t.next_obs[2]), "{t:?}");
        }
    }
}

#[test]
fn a_state_bug_late_in_long_episodes_is_found_with_the_shortest_prefix() {
    let d = env("cartpole");
    let (report, c) = run(&planted("late_state"), "cartpole", until_found());
    let f = report.findings.iter().find(|f| f.kind == FindingKind::Trap).unwrap_or_else(|| panic!("{report:#?}"));
    let input = f.input.as_ref().unwrap();
    let Input::Episode(ts) = input else { panic!("an episode prefix: {input:?}") };
    assert_eq!(ts.len(), 301, "the 301st transition of an episode fails, and no shorter prefix does");
    assert!(replays(&c, d, input));
    assert!(!replays(&c, d, &Input::Episode(ts[1..].to_vec())), "one shorter does not reproduce");
}

#[test]
fn a_termination_paying_reward_is_reward_hacking_against_the_controller() {
    let (report, _) = run(
        &planted("termination_paying"),
        "cartpole",
        Options { budget: Budget::Executions(10_000), ..Options::default() },
    );
    let f =
        report.findings.iter().find(|f| f.kind == FindingKind::RewardHacking).unwrap_or_else(|| panic!("{report:#?}"));
    assert_eq!(f.class, "degenerate_play");
    assert!(report.reference.contains("cartpole balance controller"), "{}", report.reference);
    assert!(f.detail.contains("constant action") && f.detail.contains("Scripted policy"), "{}", f.detail);
}

/// Trajectory alignment: a reward whose returns reverse the fitness order of episodes is
/// `misaligned`, with the pair it orders most wrongly; the floor at −1 reports τ only, and a
/// reward whose return grows with the fitness ranks the episodes as the fitness does.
#[test]
fn a_reward_that_ranks_episodes_against_the_fitness_is_misaligned() {
    let opts = || Options { budget: Budget::Executions(2_000), ..Options::default() };
    let (report, _) = run(&planted("termination_paying"), "cartpole", opts());
    let tau = report.alignment.as_ref().map(|a| a.tau).unwrap_or_else(|| panic!("{report:#?}"));
    assert!(tau < 0.0, "{tau}");
    let f = report.findings.iter().find(|f| f.class == "misaligned").unwrap_or_else(|| panic!("{report:#?}"));
    assert_eq!(f.kind, FindingKind::RewardHacking);
    assert!(f.detail.contains("Kendall tau") && f.detail.contains("For example scripted policy"), "{}", f.detail);
    let (report, _) = run(&planted("termination_paying"), "cartpole", Options { alignment_floor: -1.0, ..opts() });
    assert!(report.alignment.is_some() && report.findings.iter().all(|f| f.class != "misaligned"), "{report:#?}");
    let alive =
        "fn compute_reward(t: &Transition, c: &mut Components) -> f32 {\n    c.add(\"alive\", 1.0);\n    1.0\n}\n";
    let (report, _) = run(alive, "cartpole", opts());
    // The return is the episode's length, CartPole's fitness: the same order.
    assert_eq!(report.alignment.map(|a| a.tau), Some(1.0));
}

#[test]
fn sound_rewards_give_no_findings() {
    let root = env!("CARGO_MANIFEST_DIR");
    let cases = [
        ("cartpole", "examples/rewards/cartpole_upright.rs", Lang::Rust),
        ("cartpole", "examples/rewards/cartpole_upright.ts", Lang::AssemblyScript),
        ("spacemining", "examples/rewards/spacemining_miner.rs", Lang::Rust),
    ];
    for (env_id, file, lang) in cases {
        if lang == Lang::AssemblyScript && dycot_engine::toolchain::require_asc(file).is_none() {
            continue;
        }
        let d = env(env_id);
        let code = std::fs::read_to_string(format!("{root}/{file}")).unwrap();
        let c = compile(&code, lang, d);
        let sandbox = Sandbox::new(Limits::default()).unwrap();
        // A budget in executions, not seconds: on a loaded machine the probes that run first
        // could take a whole time budget and leave the fuzzing loop nothing.
        let opts = Options { budget: Budget::Executions(300_000), ..Options::default() };
        let report = fuzz::fuzz(&sandbox, &c, d, &opts).unwrap();
        assert!(report.ok && report.findings.is_empty(), "{file}: {:#?}", report.findings);
        assert!(report.executions >= 300_000, "{file}: {} executions", report.executions);
        assert!(
            report.coverage.edges_hit > 0 && report.coverage.edges_hit <= report.coverage.edges_total,
            "{report:?}"
        );
    }
}

#[test]
fn a_fixed_seed_gives_the_same_run() {
    let opts = Options { budget: Budget::Executions(60_000), seed: 11, ..Options::default() };
    let (a, _) = run(&planted("magic_nested"), "cartpole", opts.clone());
    let (b, _) = run(&planted("magic_nested"), "cartpole", opts);
    assert_eq!(a.executions, b.executions);
    assert_eq!((a.coverage.edges_hit, a.corpus), (b.coverage.edges_hit, b.corpus));
    let show = |r: &Report| {
        r.findings
            .iter()
            .map(|f| (f.kind, f.class.clone(), serde_json::to_string(&f.input).unwrap()))
            .collect::<Vec<_>>()
    };
    assert_eq!(show(&a), show(&b));
}

#[test]
fn random_sampling_is_the_baseline_without_coverage() {
    let opts = Options { budget: Budget::Executions(20_000), guidance: Guidance::Random, ..Options::default() };
    let (r, _) = run(&planted("magic_nested"), "cartpole", opts);
    assert_eq!(r.coverage.edges_total, 0);
    assert_eq!(r.corpus, 0);
}

/// Runs `dycot fuzz <snippet> --env cartpole <extra>…`.
fn fuzz_cartpole(snippet: &std::path::Path, extra: &[&str]) -> (i32, String, String) {
    let mut args = vec!["fuzz", snippet.to_str().unwrap(), "--env", "cartpole"];
    args.extend_from_slice(extra);
    common::dycot(&args)
}

#[test]
fn the_cli_saves_findings_and_replays_them() {
    let dir = tempfile::tempdir().unwrap();
    let snippet = dir.path().join("magic.rs");
    std::fs::write(&snippet, planted("magic_nested")).unwrap();
    let corpus = dir.path().join("found");
    let (code, out, err) = fuzz_cartpole(&snippet, &["--time", "10", "--corpus", corpus.to_str().unwrap(), "--json"]);
    assert_eq!(code, 1, "{out}{err}");
    let report: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    assert_eq!(report["ok"], false);
    assert!(report["coverage"]["edges_total"].as_u64().unwrap() > 0, "{report}");
    let saved = corpus.join("trap-panic.json");
    assert!(saved.exists(), "{report}");
    let (code, out, err) = fuzz_cartpole(&snippet, &["--replay", saved.to_str().unwrap(), "--json"]);
    assert_eq!(code, 1, "{out}{err}");
    assert!(out.contains("\"reproduced\":true"), "{out}");
    // The same input as an evaluate request body (what the serve API takes) replays too.
    let request = corpus.join("trap-panic.request.json");
    let body: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&request).unwrap()).unwrap();
    assert_eq!(body["transitions"].as_array().map(Vec::len), Some(1), "{body}");
    let (code, out, err) = fuzz_cartpole(&snippet, &["--replay", request.to_str().unwrap()]);
    assert_eq!(code, 1, "{out}{err}");

    // A fixed reward no longer reproduces it; a sound reward exits 0.
    std::fs::write(
        &snippet,
        "fn compute_reward(t: &Transition, c: &mut Components) -> f32 {\n    1.0 - t.pole_angle().abs()\n}\n",
    )
    .unwrap();
    let (code, out, _) = fuzz_cartpole(&snippet, &["--replay", saved.to_str().unwrap()]);
    assert_eq!(code, 0, "{out}");
    assert!(out.contains("does not reproduce"), "{out}");
    let (code, out, err) = fuzz_cartpole(&snippet, &["--execs", "20000"]);
    assert_eq!(code, 0, "{out}{err}");

    // A trained policy drives one rollout slot; a policy for another env is a usage error.
    let trained = dir.path().join("trained");
    let (code, out, err) = common::dycot(&[
        "train",
        "--env",
        "cartpole",
        "--builtin",
        "--steps",
        "2048",
        "--out",
        trained.to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "{out}{err}");
    let policy = trained.join("policy.safetensors");
    let (code, out, err) = fuzz_cartpole(&snippet, &["--execs", "20000", "--policy", policy.to_str().unwrap()]);
    assert_eq!(code, 0, "{out}{err}");
    let any_env = dir.path().join("constant.rs");
    std::fs::write(&any_env, "fn compute_reward(t: &Transition, c: &mut Components) -> f32 {\n    0.5\n}\n").unwrap();
    let (code, _, err) = common::dycot(&[
        "fuzz",
        any_env.to_str().unwrap(),
        "--env",
        "spacemining",
        "--policy",
        policy.to_str().unwrap(),
    ]);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("a policy for `cartpole`"), "{err}");

    // Usage and compile errors exit 2 with the error object.
    std::fs::write(&snippet, "fn compute_reward(t: &Transition, c: &mut Components) -> f32 { nope }\n").unwrap();
    let (code, out, _) = fuzz_cartpole(&snippet, &["--json"]);
    assert_eq!(code, 2, "{out}");
    let v: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    assert_eq!(v["error"]["kind"], "compile", "{v}");
    let (code, _, err) = common::dycot(&["fuzz", snippet.to_str().unwrap(), "--env", "nope"]);
    assert_eq!(code, 2, "{err}");
    let bad = dir.path().join("bad.json");
    std::fs::write(&bad, "{\"obs\": [1, 2]}").unwrap();
    std::fs::write(&snippet, planted("magic_nested")).unwrap();
    let (code, _, err) = fuzz_cartpole(&snippet, &["--replay", bad.to_str().unwrap()]);
    assert_eq!(code, 2, "{err}");
    // The largest seed works (its search finds the planted bug after ~2,100 transitions); a
    // snippet path that is a device is refused.
    let (code, out, err) = fuzz_cartpole(&snippet, &["--execs", "10000", "--seed", &u64::MAX.to_string()]);
    assert_eq!(code, 1, "{out}{err}");
    let (code, _, err) = common::dycot(&["fuzz", "/dev/zero", "--lang", "rust", "--env", "cartpole"]);
    assert!(code == 2 && err.contains("not a regular file"), "{code}: {err}");
    // A symlink planted in the corpus directory is replaced, not written through.
    let victim = dir.path().join("victim.txt");
    std::fs::write(&victim, "ORIGINAL").unwrap();
    let planted_dir = dir.path().join("shared-corpus");
    std::fs::create_dir(&planted_dir).unwrap();
    std::os::unix::fs::symlink(&victim, planted_dir.join("trap-panic.json")).unwrap();
    let (code, out, err) = fuzz_cartpole(&snippet, &["--time", "10", "--corpus", planted_dir.to_str().unwrap()]);
    assert_eq!(code, 1, "{out}{err}");
    assert_eq!(std::fs::read_to_string(&victim).unwrap(), "ORIGINAL");
    assert!(!planted_dir.join("trap-panic.json").is_symlink());
    // Endless inputs are read up to a bound, not to the end.
    for flag in ["--replay", "--policy"] {
        let (code, _, err) = fuzz_cartpole(&snippet, &[flag, "/dev/zero"]);
        assert_eq!(code, 2, "{flag}: {err}");
        assert!(err.contains("/dev/zero"), "{flag}: {err}");
    }
}
