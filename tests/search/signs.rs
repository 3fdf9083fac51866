//! The host's sign search (`search.sign_search`) on a structured candidate whose plan got a
//! component's direction wrong.

use super::*;

/// `upright` (1 at an upright pole, the per-step reward for staying alive) planned as a
/// penalty: every step costs, so the longest episodes earn least. The sign search reverses
/// it before fuzzing and training, records what it did, and the snippet trained is the
/// reversed one; with the search off the model's signs are kept.
#[test]
fn a_component_planned_with_the_wrong_sign_is_reversed_before_training() {
    let wrong = PLAN.replacen(r#""intent":"encourage""#, r#""intent":"discourage""#, 1);
    for on in [true, false] {
        let dir = tmp(if on { "signs-on" } else { "signs-off" });
        let script = [entry("think", "think", 0, None, &wrong), entry("code", "code", 0, Some(0), GOOD)];
        let mut cfg = replayed(&dir, &script, 1, 1);
        cfg.search.mode = ModeChoice::Structured;
        cfg.search.sign_search = on;
        let out = dir.join("run");
        let s = run(cfg, &out, false);
        let c = &s.iterations[0].candidates[0];
        assert_eq!(c.status(), Status::Trained);
        let snippet = c.snippet.as_deref().unwrap();
        let written = std::fs::read_to_string(out.join("iter-00/cand-00.rs")).unwrap();
        assert_eq!(written, snippet);
        if !on {
            assert!(c.signs.is_none());
            assert!(snippet.contains("-W_UPRIGHT * r_upright"), "{snippet}");
            continue;
        }
        let flip = c.signs.as_ref().expect("the sign search reversed a component");
        assert!(flip.flipped.contains(&"upright".to_string()), "{flip:?}");
        assert!(flip.tau_before < 0.0 && flip.tau_after >= flip.tau_before + search::SIGN_MARGIN, "{flip:?}");
        assert!(snippet.contains("    W_UPRIGHT * r_upright"), "{snippet}");
        // The model's own answer stays on record, unchanged.
        assert!(c.attempts.last().unwrap().source.contains("-W_UPRIGHT * r_upright"));
        let events = std::fs::read_to_string(out.join("events.jsonl")).unwrap();
        assert!(events.contains("\"sign_search\""), "{events}");
    }
}
