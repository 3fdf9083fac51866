//! Threaded stepping and rendering, for every env.

use dycot_envs::render::{gif, Frame};
use dycot_envs::VecEnv;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

fn actions(d: &dycot_envs::EnvDescriptor, n: usize, rng: &mut ChaCha8Rng) -> Vec<f32> {
    let mut out = vec![0f32; n * d.action_dim()];
    for a in out.chunks_mut(d.action_dim()) {
        d.action.sample(rng, a);
    }
    out
}

#[test]
fn threaded_vec_envs_step_bit_identically_to_sequential_ones() {
    for d in dycot_envs::all() {
        let make = || dycot_envs::instantiate(d);
        let mut seq = VecEnv::new(7, 3, make);
        let mut par = VecEnv::new(7, 3, make).with_threads(2);
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let mut finished = 0;
        for _ in 0..3000 {
            let a = actions(d, 7, &mut rng);
            seq.step(&a).unwrap();
            par.step(&a).unwrap();
            assert_eq!(seq.obs, par.obs, "{}", d.id);
            assert_eq!(seq.next_obs, par.next_obs);
            assert_eq!(seq.quantities, par.quantities);
            assert_eq!(seq.rewards, par.rewards);
            assert_eq!(seq.flags, par.flags);
            assert_eq!(seq.finished, par.finished);
            finished += seq.finished.len();
        }
        assert!(finished > 0, "{}: episodes end and auto-reset", d.id);
    }
}

#[test]
fn every_env_renders_frames_that_change_and_encode() {
    for d in dycot_envs::all() {
        let mut e = dycot_envs::instantiate(d);
        let mut obs = vec![0.0; d.obs_dim()];
        let mut q = vec![0.0; d.quantity_dim()];
        e.reset(Some(1), &mut obs);
        let mut frames = Vec::new();
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        for _ in 0..6 {
            let mut f = Frame::new(160, 120);
            e.render(&mut f);
            frames.push(f);
            for _ in 0..3 {
                let out = e.step(&actions(d, 1, &mut rng), &mut obs, &mut q);
                if out.terminated || out.truncated {
                    e.reset(None, &mut obs);
                }
            }
        }
        assert_ne!(frames[0].rgba(), frames[5].rgba(), "{}: the picture follows the state", d.id);
        let distinct = frames[0].rgba().chunks(4).collect::<std::collections::HashSet<_>>().len();
        assert!(distinct > 3, "{}: more than a blank frame ({distinct} colours)", d.id);
        let png = frames[0].png().unwrap();
        assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
        let bytes = gif(&frames, 5).unwrap();
        let mut decoder = gif::DecodeOptions::new().read_info(bytes.as_slice()).unwrap();
        let mut n = 0;
        while decoder.read_next_frame().unwrap().is_some() {
            n += 1;
        }
        assert_eq!((n, decoder.width(), decoder.height()), (6, 160, 120), "{}", d.id);
    }
    assert!(gif(&[], 5).is_err());
}
