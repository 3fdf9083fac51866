//! The engine holds on its own against a bad descriptor: it refuses to compile for one, and
//! the prelude it prints keeps descriptor text inside comments even when unvalidated.

use dycot_engine::{snippet, Compiler, Lang, RewardError, Snippet};
use dycot_envs::{cartpole, EnvDescriptor, Field};

fn with_meaning(meaning: &str) -> EnvDescriptor {
    let mut d = cartpole::DESCRIPTOR.clone();
    d.id = "hostile".into();
    d.observation[1] = Field::unbounded("cart_velocity", meaning, "m/s");
    d
}

#[test]
fn compiling_for_an_invalid_descriptor_is_a_descriptor_error() {
    let mut bad = with_meaning("fine");
    bad.observation[0].name = "x(&self) -> f32 { 0.0 } pub fn y".into();
    let snippet = Snippet::rust("fn compute_reward(t: &Transition, c: &mut Components) -> f32 { 0.0 }");
    match Compiler::default().compile(&snippet, &bad) {
        Err(e @ RewardError::Descriptor { .. }) => assert!(e.to_string().contains("must match"), "{e}"),
        other => panic!("expected a descriptor error, got {other:?}"),
    }
}

#[test]
fn descriptor_text_cannot_leave_its_comment_in_either_prelude() {
    let evil = "a */ evil1(); /* \n evil2(); \u{2028} evil3(); \r evil4();";
    let d = with_meaning(evil);
    for lang in [Lang::Rust, Lang::AssemblyScript] {
        let p = snippet::prelude(&d, lang, &[]);
        for line in p.lines().filter(|l| l.contains("evil")) {
            let t = line.trim_start();
            assert!(
                t.starts_with("///") || (t.starts_with("/**") && t.ends_with("*/") && t.matches("*/").count() == 1),
                "{lang:?}: {line}"
            );
            assert!(!line.contains('\u{2028}') && !line.contains('\r'), "{lang:?}: {line:?}");
        }
        assert_eq!(p.matches("evil1").count(), p.matches("evil4").count(), "{lang:?}: all parts on one line each time");
    }
}
