//! PPO: gradients against finite differences, a real CartPole training, save/load, determinism.

use dycot_ppo::nn::{flatten, unflatten};
use dycot_ppo::policy::{ActionHead, ActorCritic, LossCoefs, MiniBatch};
use dycot_ppo::{checkpoint, evaluate, train, PpoConfig, RewardSource};
use nalgebra::DMatrix;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// A random offset whose magnitude is either below 0.1 or in [far, far + 0.2]: finite
/// differences must not straddle the clip kinks (log-ratio ±0.18/0.22, value ±0.2).
fn offset(rng: &mut ChaCha8Rng, far: f32) -> f32 {
    let sign = if rng.random::<bool>() { 1.0 } else { -1.0 };
    if far > 0.0 && rng.random::<bool>() {
        sign * rng.random_range(far..far + 0.2)
    } else {
        sign * rng.random_range(0.0..0.1)
    }
}

fn batch(model: &ActorCritic, b: usize, rng: &mut ChaCha8Rng, far: f32) -> MiniBatch {
    let od = model.pi.input();
    let obs = DMatrix::from_fn(od, b, |_, _| rng.random_range(-1.5..1.5));
    let acted = model.act(&obs, false, rng);
    MiniBatch {
        old_log_prob: acted.log_prob.iter().map(|l| l + offset(rng, far)).collect(),
        old_values: acted.values.iter().map(|v| v + offset(rng, far)).collect(),
        advantages: (0..b).map(|_| rng.random_range(-2.0..2.0)).collect(),
        returns: (0..b).map(|_| rng.random_range(-1.0..1.0)).collect(),
        actions: acted.actions,
        obs,
    }
}

/// Central differences of the loss against the analytic gradient, for every parameter.
fn check_gradients(head: ActionHead, coefs: LossCoefs, far: f32) {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let mut model = ActorCritic::new(3, head, &[5, 4], &mut rng);
    // Larger weights than the init so every term (entropy, log_std, value) matters.
    let mut p = flatten(&model);
    p.iter_mut().for_each(|v| *v += rng.random_range(-0.5..0.5));
    unflatten(&mut model, &p);
    let mb = batch(&model, 16, &mut rng, far);
    let (_, grad) = model.loss_and_grad(&mb, &coefs);
    let analytic = flatten(&grad);
    assert_eq!(analytic.len(), p.len());
    let loss_at = |q: &[f32]| {
        let mut m = model.clone();
        unflatten(&mut m, q);
        f64::from(m.loss_and_grad(&mb, &coefs).0.loss)
    };
    let eps = 1e-2f32;
    let mut worst = 0f64;
    for i in 0..p.len() {
        let (mut hi, mut lo) = (p.clone(), p.clone());
        hi[i] += eps;
        lo[i] -= eps;
        let numeric = (loss_at(&hi) - loss_at(&lo)) / (2.0 * f64::from(eps));
        let err = (numeric - f64::from(analytic[i])).abs();
        let tol = 2e-3 + 3e-2 * numeric.abs();
        assert!(err <= tol, "parameter {i}: numeric {numeric}, analytic {}", analytic[i]);
        worst = worst.max(err);
    }
    eprintln!("worst gradient error {worst:.2e} over {} parameters", p.len());
}

const COEFS: LossCoefs =
    LossCoefs { clip_range: 0.2, clip_range_vf: None, ent_coef: 0.05, vf_coef: 0.5, normalize_advantage: true };

#[test]
fn categorical_gradients_match_finite_differences() {
    check_gradients(ActionHead::Categorical { n: 3 }, COEFS, 0.0);
}

#[test]
fn gaussian_gradients_match_finite_differences() {
    check_gradients(ActionHead::Gaussian { low: vec![-1.0, -2.0], high: vec![1.0, 2.0] }, COEFS, 0.0);
}

#[test]
fn gradients_with_clipped_ratios_and_clipped_values_match_too() {
    // Ratios far from 1 exercise the clipped branch (zero gradient), away from the kinks.
    let coefs = LossCoefs { clip_range_vf: Some(0.2), normalize_advantage: false, ..COEFS };
    check_gradients(ActionHead::Categorical { n: 2 }, coefs, 0.4);
    check_gradients(ActionHead::Gaussian { low: vec![-1.0], high: vec![1.0] }, coefs, 0.4);
}

fn quick_config(seed: u64) -> PpoConfig {
    PpoConfig { total_timesteps: 30_000, n_steps: 1024, eval_freq: 10_000, seed, ..PpoConfig::default() }
}

#[test]
fn short_cartpole_training_learns_and_is_deterministic() {
    let env = dycot_envs::descriptor("cartpole").unwrap();
    let mut seen = Vec::new();
    let (report, policy) =
        train(env, &RewardSource::Builtin, &quick_config(1), &mut |p, _| seen.push(p.fitness_mean)).unwrap();
    eprintln!("curve {:?}, {:.0} steps/s", seen, report.steps_per_second);
    // Training stops at the budget, mid-rollout if need be.
    assert_eq!(report.steps, 30_000);
    assert_eq!(report.curve.len(), 3);
    let untrained = report.curve[0].fitness_mean.min(60.0);
    let best = seen.iter().copied().fold(0.0, f64::max);
    assert!(best >= 200.0, "no clear learning: {seen:?}");
    assert!(best > 3.0 * untrained);

    // Same seed, same curve.
    let (again, _) = train(env, &RewardSource::Builtin, &quick_config(1), &mut |_, _| {}).unwrap();
    let fit = |r: &dycot_ppo::TrainReport| r.curve.iter().map(|p| p.fitness_mean).collect::<Vec<_>>();
    assert_eq!(fit(&report), fit(&again));

    // Save / load round trip gives identical actions.
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("policy.safetensors");
    checkpoint::save(&policy, &path).unwrap();
    let loaded = checkpoint::load(&path).unwrap();
    assert_eq!(loaded.model, policy.model);
    assert_eq!(loaded.config, policy.config);
    let a = evaluate(env, &policy.model, &policy.norm, 3, 77);
    let b = evaluate(env, &loaded.model, &loaded.norm, 3, 77);
    assert_eq!(a, b);
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let obs = DMatrix::from_fn(4, 32, |_, _| rng.random_range(-0.2..0.2));
    assert_eq!(policy.model.act(&obs, true, &mut rng).actions, loaded.model.act(&obs, true, &mut rng).actions);

    // A corrupt checkpoint is a typed error, not a crash.
    let mut bytes = std::fs::read(&path).unwrap();
    bytes.truncate(bytes.len() / 2);
    assert!(checkpoint::from_bytes(&bytes).is_err());
    assert!(matches!(
        checkpoint::from_bytes(b"\x10\0\0\0\0\0\0\0{\"a\":1}        "),
        Err(checkpoint::CheckpointError::Format(_))
    ));
}

#[test]
fn concurrent_trainings_match_sequential_ones() {
    use dycot_ppo::{train_many, TrainJob};
    let env = dycot_envs::descriptor("cartpole").unwrap();
    let cfg = |seed| PpoConfig {
        total_timesteps: 3_000,
        n_steps: 512,
        eval_freq: 1_000,
        eval_episodes: 2,
        seed,
        ..PpoConfig::default()
    };
    let jobs: Vec<TrainJob> = (0..3).map(|s| TrainJob { env, reward: RewardSource::Builtin, config: cfg(s) }).collect();
    let parallel = train_many(jobs, Some(2));
    for (seed, r) in parallel.into_iter().enumerate() {
        let (report, _) = r.unwrap();
        let (alone, _) = train(env, &RewardSource::Builtin, &cfg(seed as u64), &mut |_, _| {}).unwrap();
        let fit = |r: &dycot_ppo::TrainReport| r.curve.iter().map(|p| p.fitness_mean).collect::<Vec<_>>();
        assert_eq!(fit(&report), fit(&alone), "seed {seed}");
    }
}

#[test]
fn running_statistics_match_a_direct_computation() {
    use dycot_ppo::RunningMeanStd;
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let rows: Vec<f32> = (0..3000)
        .map(|i| if i % 2 == 0 { rng.random_range(-1.0..3.0) } else { rng.random_range(10.0..20.0) })
        .collect();
    let mut s = RunningMeanStd::new(2);
    for chunk in rows.chunks(2 * 37) {
        s.update(chunk);
    }
    for d in 0..2 {
        let col: Vec<f64> = rows.iter().skip(d).step_by(2).map(|v| f64::from(*v)).collect();
        let mean = col.iter().sum::<f64>() / col.len() as f64;
        let var = col.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / col.len() as f64;
        assert!(
            (s.mean[d] - mean).abs() < 1e-3 && (s.var[d] - var).abs() / var < 1e-3,
            "dim {d}: {} {} vs {mean} {var}",
            s.mean[d],
            s.var[d]
        );
    }
}

#[test]
fn normalised_training_saves_its_statistics_with_the_policy() {
    let env = dycot_envs::descriptor("cartpole").unwrap();
    let cfg = PpoConfig {
        total_timesteps: 4_096,
        n_steps: 512,
        eval_freq: 4_096,
        eval_episodes: 2,
        normalize_obs: true,
        normalize_reward: true,
        ..PpoConfig::default()
    };
    let (_, policy) = train(env, &RewardSource::Builtin, &cfg, &mut |_, _| {}).unwrap();
    let obs = policy.norm.obs.as_ref().expect("observation statistics");
    assert!(obs.count > 4_000.0 && obs.var.iter().all(|v| *v > 0.0 && *v != 1.0));
    assert!(policy.norm.ret.as_ref().unwrap().count > 4_000.0);
    let bytes = checkpoint::to_bytes(&policy).unwrap();
    let loaded = checkpoint::from_bytes(&bytes).unwrap();
    assert_eq!(loaded.norm, policy.norm);
    assert_eq!(evaluate(env, &policy.model, &policy.norm, 2, 5), evaluate(env, &loaded.model, &loaded.norm, 2, 5));
}

#[test]
fn the_reported_final_fitness_is_the_saved_policys() {
    // 4096 steps end mid-rollout: the final checkpoint must still evaluate the updated policy.
    let env = dycot_envs::descriptor("cartpole").unwrap();
    let cfg = PpoConfig { total_timesteps: 4_096, seed: 1, ..PpoConfig::default() };
    let (report, policy) = train(env, &RewardSource::Builtin, &cfg, &mut |_, _| {}).unwrap();
    let bytes = checkpoint::to_bytes(&policy).unwrap();
    let saved = checkpoint::from_bytes(&bytes).unwrap();
    let again = evaluate(env, &saved.model, &saved.norm, cfg.eval_episodes, cfg.eval_seed).unwrap();
    let mean = again.iter().sum::<f64>() / again.len() as f64;
    assert_eq!(
        Some(mean),
        report.final_fitness(),
        "curve {:?}",
        report.curve.iter().map(|p| (p.steps, p.fitness_mean)).collect::<Vec<_>>()
    );
    assert_eq!(report.curve.last().unwrap().steps, report.steps);
}

#[test]
fn keep_best_returns_the_best_checkpoints_policy() {
    let env = dycot_envs::descriptor("cartpole").unwrap();
    let cfg = PpoConfig {
        total_timesteps: 12_000,
        n_steps: 512,
        eval_freq: 2_000,
        eval_episodes: 3,
        normalize_obs: true,
        keep_best: true,
        test_episodes: 4,
        seed: 3,
        ..PpoConfig::default()
    };
    let (report, policy) = train(env, &RewardSource::Builtin, &cfg, &mut |_, _| {}).unwrap();
    // The held-out test plays the kept policy on its own seeds, none of the checkpoints'.
    let test = report.test.clone().expect("a held-out test");
    let fresh = evaluate(env, &policy.model, &policy.norm, 4, cfg.test_seed).unwrap();
    assert_eq!((test.episodes, test.fitness_mean), (4, fresh.iter().sum::<f64>() / 4.0));
    assert!(cfg.test_seeds().all(|s| !cfg.eval_seed_list().contains(&s)));
    let best = report.curve.iter().fold(&report.curve[0], |b, p| if p.fitness_mean > b.fitness_mean { p } else { b });
    eprintln!(
        "curve {:?}, kept {}",
        report.curve.iter().map(|p| (p.steps, p.fitness_mean)).collect::<Vec<_>>(),
        report.policy_steps
    );
    assert_eq!(report.policy_steps, best.steps);
    // The kept networks *and* the observation statistics of that moment reproduce its evaluation.
    let again = evaluate(env, &policy.model, &policy.norm, cfg.eval_episodes, cfg.eval_seed).unwrap();
    assert!(
        (again.iter().sum::<f64>() / again.len() as f64 - best.fitness_mean).abs() < 1e-9,
        "{again:?} vs {}",
        best.fitness_mean
    );

    let (last, _) =
        train(env, &RewardSource::Builtin, &PpoConfig { keep_best: false, test_episodes: 0, ..cfg }, &mut |_, _| {})
            .unwrap();
    assert_eq!((last.policy_steps, last.test), (last.steps, None));
}

#[test]
fn hyperparameters_that_would_panic_are_refused_with_the_key() {
    let env = dycot_envs::descriptor("cartpole").unwrap();
    let tiny = PpoConfig {
        total_timesteps: 256,
        n_steps: 128,
        batch_size: 64,
        n_epochs: 1,
        eval_freq: 256,
        eval_episodes: 1,
        ..PpoConfig::default()
    };
    for (cfg, key) in [
        (PpoConfig { clip_range_vf: Some(-0.2), ..tiny.clone() }, "clip_range_vf"),
        (PpoConfig { clip_range_vf: Some(f32::NAN), ..tiny.clone() }, "clip_range_vf"),
        (PpoConfig { ent_coef: f32::NAN, ..tiny.clone() }, "ent_coef"),
        (PpoConfig { vf_coef: f32::INFINITY, ..tiny.clone() }, "vf_coef"),
        (PpoConfig { learning_rate: f32::INFINITY, ..tiny.clone() }, "learning_rate"),
        (PpoConfig { n_envs: usize::MAX / 2, ..tiny.clone() }, "n_envs × n_steps"),
        (PpoConfig { test_episodes: 2, test_seed: tiny.eval_seed, ..tiny.clone() }, "include evaluation seed"),
        (PpoConfig { test_episodes: usize::MAX, ..tiny.clone() }, "test_episodes"),
        (PpoConfig { test_episodes: 3, test_seed: u64::MAX, ..tiny.clone() }, "test_seed"),
    ] {
        let r = std::panic::catch_unwind(|| train(env, &RewardSource::Builtin, &cfg, &mut |_, _| {}).map(|_| ()));
        match r {
            Ok(Err(e)) => assert!(e.to_string().contains(key), "{key}: {e}"),
            Ok(Ok(())) => panic!("{key}: trained with a bad value"),
            Err(_) => panic!("{key}: training panicked instead of refusing the config"),
        }
    }
    // Sizes that would abort on allocation are refused before anything is allocated.
    assert!(PpoConfig { hidden: vec![64, 1 << 40], ..tiny.clone() }
        .validate()
        .unwrap_err()
        .to_string()
        .contains("hidden"));
    // The evaluation seeds wrap instead of overflowing.
    let (report, _) = train(
        env,
        &RewardSource::Builtin,
        &PpoConfig { eval_seed: u64::MAX, eval_episodes: 2, ..tiny },
        &mut |_, _| {},
    )
    .unwrap();
    assert_eq!(report.curve.len(), 1);
}
