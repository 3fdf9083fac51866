//! A search whose trainings keep their best checkpoint (`ppo.keep_best`) and judge it on
//! held-out test episodes (`ppo.test_episodes`).

use super::*;

/// The candidate's fitness is the saved policy's mean over the held-out test episodes, not a
/// checkpoint's (the kept checkpoint won its place on the evaluation seeds), and the saved
/// policy played on the test seeds again reproduces it.
#[test]
fn a_kept_checkpoint_is_judged_on_held_out_episodes() {
    let dir = tmp("held-out");
    let script = [entry("think", "think", 0, None, PLAN), entry("code", "code", 0, Some(0), GOOD)];
    let mut cfg = replayed(&dir, &script, 1, 1);
    cfg.search.mode = ModeChoice::Structured;
    cfg.ppo.eval_freq = 2_048;
    cfg.ppo.keep_best = true;
    cfg.ppo.test_episodes = 4;
    let out = dir.join("run");
    let s = run(cfg.clone(), &out, false);
    let c = &s.iterations[0].candidates[0];
    assert_eq!(c.status(), Status::Trained);
    let train = c.train.as_ref().unwrap();
    let test = train.test.as_ref().expect("a held-out test");
    assert_eq!((test.episodes, train.fitness, train.success_rate), (4, test.fitness_mean, test.success_rate));
    let best = train.curve.iter().map(|p| p.fitness_mean).fold(f64::NEG_INFINITY, f64::max);
    let kept =
        train.policy_steps.map_or(train.curve.last().unwrap(), |s| train.curve.iter().find(|p| p.steps == s).unwrap());
    assert_eq!(kept.fitness_mean, best, "{:?} kept at {:?}", train.curve, train.policy_steps);

    let env = dycot_envs::descriptor("cartpole").unwrap();
    let saved = dycot_ppo::checkpoint::load(&out.join("iter-00/policy-00.safetensors")).unwrap();
    let again = dycot_ppo::evaluate(env, &saved.model, &saved.norm, 4, cfg.ppo.test_seed).unwrap();
    assert_eq!(again.iter().sum::<f64>() / 4.0, test.fitness_mean);
    // What the state says survives a reload.
    let reread: State = serde_json::from_str(&std::fs::read_to_string(out.join("state.json")).unwrap()).unwrap();
    assert_eq!(reread.iterations[0].candidates[0].train.as_ref().unwrap().test.as_ref(), Some(test));
    // A state.json whose record no test could give (it would win the ranking) stops a resume.
    let state = std::fs::read_to_string(out.join("state.json")).unwrap();
    for (field, forged) in [("episodes", "0"), ("fitness_std", "-1.0"), ("success_rate", "2.0")] {
        let mut v: serde_json::Value = serde_json::from_str(&state).unwrap();
        let train = &mut v["iterations"][0]["candidates"][0]["train"];
        train["test"][field] = serde_json::from_str(forged).unwrap();
        std::fs::write(out.join("state.json"), v.to_string()).unwrap();
        let err = try_run(cfg.clone(), &out, true, Some(2)).unwrap_err().to_string();
        assert!(err.contains("candidate 0") && err.contains("impossible values"), "{field}: {err}");
    }
    let mut v: serde_json::Value = serde_json::from_str(&state).unwrap();
    let steps = v["iterations"][0]["candidates"][0]["train"]["steps"].as_u64().unwrap();
    v["iterations"][0]["candidates"][0]["train"]["policy_steps"] = (steps + 1).into();
    std::fs::write(out.join("state.json"), v.to_string()).unwrap();
    let err = try_run(cfg.clone(), &out, true, Some(2)).unwrap_err().to_string();
    assert!(err.contains("impossible values"), "policy_steps: {err}");
}
