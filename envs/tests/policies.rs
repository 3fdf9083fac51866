//! The scripted reference policies succeed at their envs (what the fuzzer's reward-hacking
//! probe compares degenerate play against), and beat random play by the task's fitness.

use dycot_envs::{descriptor, instantiate, policies};
use rand::SeedableRng;

/// (fitness, steps) of one episode, scripted or (without a policy) random.
fn episode(id: &str, seed: u64, scripted: bool) -> (f64, u32) {
    let d = descriptor(id).unwrap();
    let mut p = policies::scripted(id).unwrap().1;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut e = instantiate(d);
    let (mut obs, mut q, mut a) = (vec![0.0; d.obs_dim()], vec![0.0; d.quantity_dim()], vec![0.0; d.action_dim()]);
    e.reset(Some(seed), &mut obs);
    for t in 0.. {
        if scripted {
            p(t, &obs, &mut a);
        } else {
            d.action.sample(&mut rng, &mut a);
        }
        let out = e.step(&a, &mut obs, &mut q);
        if out.terminated || out.truncated {
            break;
        }
    }
    (e.fitness(), e.elapsed_steps())
}

#[test]
fn every_scripted_policy_beats_random_play() {
    for (id, seeds) in [("cartpole", 5), ("spacemining", 5), ("bipedal_walker", 2), ("ant", 1)] {
        let mean = |scripted| (0..seeds).map(|s| episode(id, s, scripted).0).sum::<f64>() / seeds as f64;
        let (good, random) = (mean(true), mean(false));
        let each: Vec<(f64, u32)> = (0..seeds).map(|s| episode(id, s, true)).collect();
        eprintln!("{id}: scripted {good:.1} {each:?}, random {random:.1}");
        assert!(good > random, "{id}: scripted {good:.1} vs random {random:.1}");
    }
}

#[test]
fn the_cartpole_controller_balances_and_the_miner_reaches_the_success_threshold() {
    for seed in 0..5 {
        assert_eq!(episode("cartpole", seed, true).1, 500, "seed {seed}");
    }
    let fits: Vec<f64> = (0..5).map(|s| episode("spacemining", s, true).0).collect();
    let success = descriptor("spacemining").unwrap().success.fitness_threshold;
    assert!(fits.iter().filter(|f| **f >= success).count() >= 4, "{fits:?}");
}
