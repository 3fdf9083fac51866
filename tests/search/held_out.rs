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
    let _ = std::fs::remove_dir_all(&dir);
}
