//! BipedalWalker on rapier2d: gymnasium's scripted walker walks, random play falls with the
//! reference's returns, the model stays sane, episodes are deterministic.

use dycot_envs::bipedal::{BipedalWalker, Heuristic};
use dycot_envs::Env;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// (return, steps, final hull x, every observation) of one episode driven by `policy`.
fn episode(seed: u64, mut policy: impl FnMut(&[f32]) -> [f32; 4]) -> (f64, u32, f32, Vec<f32>) {
    let mut e = BipedalWalker::new();
    let (mut obs, mut q) = (vec![0.0; 24], vec![0.0; 7]);
    e.reset(Some(seed), &mut obs);
    let mut all = obs.clone();
    loop {
        let a = policy(&obs);
        let out = e.step(&a, &mut obs, &mut q);
        assert!(obs.iter().chain(&q).all(|v| v.is_finite()), "finite observations and quantities");
        assert!(obs[14..].iter().all(|l| (0.0..=1.0).contains(l)), "lidar fractions");
        all.extend_from_slice(&obs);
        if out.terminated || out.truncated {
            return (e.fitness(), e.elapsed_steps(), q[0], all);
        }
    }
}

#[test]
fn the_scripted_heuristic_walks_forward() {
    // Reference (gymnasium 1.2 + Box2D, this machine, seeds 0-9): 305, -71, 160, -32, 34, -29,
    // 315, -19, -31, 295 (mean 93; 3 of 10 at or above 250).
    let mut returns = Vec::new();
    for seed in 0..10 {
        let mut h = Heuristic::default();
        let (ret, steps, x, _) = episode(seed, |s| h.act(s));
        eprintln!("heuristic seed {seed}: return {ret:.1}, {steps} steps, reached x = {x:.1} m");
        returns.push(ret);
    }
    let mean = returns.iter().sum::<f64>() / returns.len() as f64;
    let good = returns.iter().filter(|r| **r >= 250.0).count();
    assert!(mean >= 100.0 && good >= 1, "mean {mean:.1}, {good} seeds >= 250: {returns:?}");
}

#[test]
fn random_play_falls_within_hundreds_of_steps_with_the_reference_returns() {
    // Reference (gymnasium 1.2 + Box2D, this machine, seeds 0-19): returns -127 to -75; 13 of
    // 20 episodes fall within 63-147 steps, the other 7 sit out the 1600 steps.
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let mut fell = 0;
    for seed in 0..12 {
        let (ret, steps, x, _) = episode(seed, |_| [0; 4].map(|_| rng.random_range(-1.0..=1.0)));
        eprintln!("random seed {seed}: return {ret:.1} after {steps} steps at x = {x:.1} m");
        assert!((-160.0..=-50.0).contains(&ret), "{ret}");
        fell += usize::from(steps < 1600);
    }
    assert!(fell >= 6, "{fell} of 12 random episodes fell");
}

#[test]
fn episodes_are_deterministic_and_terrains_follow_the_seed() {
    let run = |seed| {
        let mut h = Heuristic::default();
        episode(seed, |s| h.act(s))
    };
    let (a, b) = (run(4), run(4));
    assert_eq!(a.3, b.3, "same seed, same actions: bit-identical observations");
    assert_eq!(a.0, b.0);
    let terrain = |seed| {
        let mut e = BipedalWalker::new();
        e.reset(Some(seed), &mut [0.0; 24]);
        e.terrain().collect::<Vec<_>>()
    };
    let (t1, t2) = (terrain(1), terrain(2));
    assert_eq!(t1.len(), 200);
    assert_ne!(t1, t2);
    // The start pad is flat, then grass rolls gently.
    assert!(t1[..20].iter().all(|p| (p.1 - t1[0].1).abs() < 1e-6));
    assert!(t1.windows(2).all(|w| (w[1].1 - w[0].1).abs() < 0.5));
}

#[test]
fn ten_thousand_random_steps_stay_bounded() {
    let mut e = BipedalWalker::new();
    let (mut obs, mut q) = (vec![0.0; 24], vec![0.0; 7]);
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    e.reset(Some(0), &mut obs);
    for _ in 0..10_000 {
        let a: Vec<f32> = (0..4).map(|_| rng.random_range(-1.0..=1.0)).collect();
        let out = e.step(&a, &mut obs, &mut q);
        assert!(obs.iter().all(|v| v.is_finite() && v.abs() < 50.0), "{obs:?}");
        if out.terminated || out.truncated {
            e.reset(None, &mut obs);
        }
    }
    // NaN actions are treated as zero torque, not propagated.
    e.reset(Some(1), &mut obs);
    e.step(&[f32::NAN, 1.0, f32::INFINITY, -1.0], &mut obs, &mut q);
    assert!(obs.iter().all(|v| v.is_finite()));
}
