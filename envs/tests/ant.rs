//! Ant on rapier3d: random play stays healthy for a plausible time, an open-loop trot walks
//! forward, the model does not explode, episodes are deterministic.

use dycot_envs::ant::{q, Ant};
use dycot_envs::Env;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// (return, steps, final x, every observation) of one episode.
fn episode(seed: u64, mut policy: impl FnMut(u32, &[f32]) -> [f32; 8]) -> (f64, u32, f32, Vec<f32>) {
    let mut e = Ant::new();
    let (mut obs, mut qs) = (vec![0.0; 105], vec![0.0; 9]);
    e.reset(Some(seed), &mut obs);
    let mut all = obs.clone();
    for t in 0.. {
        let a = policy(t, &obs);
        let out = e.step(&a, &mut obs, &mut qs);
        assert!(obs.iter().all(|v| v.is_finite()));
        all.extend_from_slice(&obs);
        if out.terminated || out.truncated {
            break;
        }
    }
    (e.fitness(), e.elapsed_steps(), qs[q::X_POSITION], all)
}

/// The open-loop trot of [`dycot_envs::policies::ant_trot`].
fn trot(t: u32, obs: &[f32]) -> [f32; 8] {
    let mut torque = [0.0f32; 8];
    dycot_envs::policies::ant_trot(t, obs, &mut torque);
    torque
}

#[test]
fn random_play_stays_healthy_for_a_plausible_time() {
    // Reference (gymnasium Ant-v5, MuJoCo, this machine): 43-170 steps, returns -95 to -4.
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let mut lens = Vec::new();
    for seed in 0..10 {
        let (ret, steps, _, _) = episode(seed, |_, _| [0; 8].map(|_| rng.random_range(-1.0..=1.0)));
        eprintln!("random seed {seed}: return {ret:.1} after {steps} steps");
        assert!((-400.0..=50.0).contains(&ret), "{ret}");
        lens.push(steps);
    }
    let mean = lens.iter().sum::<u32>() as f64 / lens.len() as f64;
    assert!((20.0..=500.0).contains(&mean), "mean episode length {mean}: {lens:?}");
}

#[test]
fn an_open_loop_trot_walks_forward() {
    for seed in 0..3 {
        let (ret, steps, x, _) = episode(seed, trot);
        eprintln!("trot seed {seed}: return {ret:.0}, {steps} steps, x {x:.1} m");
        assert!(steps == 1000 && x > 10.0 && ret > 1000.0, "seed {seed}: {steps} steps, x {x}, return {ret}");
    }
}

#[test]
fn ten_thousand_random_steps_do_not_explode_and_episodes_repeat_exactly() {
    let mut e = Ant::new();
    let (mut obs, mut qs) = (vec![0.0; 105], vec![0.0; 9]);
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    e.reset(Some(0), &mut obs);
    for _ in 0..10_000 {
        let a: Vec<f32> = (0..8).map(|_| rng.random_range(-1.0..=1.0)).collect();
        let out = e.step(&a, &mut obs, &mut qs);
        assert!(obs.iter().all(|v| v.is_finite()), "{obs:?}");
        assert!(obs[13..27].iter().all(|v| v.abs() < 100.0), "bounded velocities: {:?}", &obs[13..27]);
        let quat: f32 = obs[1..5].iter().map(|v| v * v).sum();
        assert!((quat - 1.0).abs() < 1e-3);
        if out.terminated || out.truncated {
            e.reset(None, &mut obs);
        }
    }
    let (a, b) = (episode(3, trot), episode(3, trot));
    assert_eq!(a.3, b.3, "same seed, same actions: bit-identical observations");
    assert_ne!(episode(4, trot).3[..105], a.3[..105], "the reset noise follows the seed");
}
