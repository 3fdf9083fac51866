//! What a compile error tells the Repair stage: a misspelt accessor names the right one, in
//! both languages (rustc's own suggestion, carried from its child notes; for asc, the host's),
//! in the message the JSON output and the Repair prompt carry.

use dycot_engine::*;
use dycot_envs::cartpole;

fn compile_error(snippet: Snippet) -> String {
    match Compiler::new(None, CompileLimits::default()).compile(&snippet, &cartpole::DESCRIPTOR) {
        Err(RewardError::Compile { diagnostics }) => {
            let d = diagnostics.iter().find(|d| d.level == dycot_engine::Level::Error).expect("an error");
            assert_eq!(d.line, Some(2), "{diagnostics:?}");
            serde_json::to_string(&d).unwrap()
        }
        other => panic!("expected a compile error, got {other:?}"),
    }
}

#[test]
fn a_misspelt_accessor_names_the_right_one_in_rust() {
    let e = compile_error(Snippet::rust(
        "fn compute_reward(t: &Transition, c: &mut Components) -> f32 {\n    t.pole_angel()\n}\n",
    ));
    assert!(e.contains("`pole_angle`"), "{e}");
}

#[test]
fn a_misspelt_accessor_names_the_right_one_in_assemblyscript() {
    let e = compile_error(Snippet {
        lang: Lang::AssemblyScript,
        source: "function compute_reward(t: Transition, c: Components): f32 {\n  return t.pole_angel();\n}\n".into(),
    });
    assert!(e.contains("did you mean `pole_angle`?"), "{e}");
    // A name far from every accessor gets no guess.
    let e = compile_error(Snippet {
        lang: Lang::AssemblyScript,
        source: "function compute_reward(t: Transition, c: Components): f32 {\n  return t.zzzzzzzz();\n}\n".into(),
    });
    assert!(!e.contains("did you mean"), "{e}");
}
