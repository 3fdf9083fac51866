//! Training results are pinned: for a fixed seed, the final parameters and every checkpoint of
//! short trainings (built-in and sandboxed rewards, discrete and continuous actions, with and
//! without normalisation) hash to values recorded before PPO was restructured into a rollout
//! buffer, a reward source and a checkpoint hook. A change that alters a single bit of any
//! result fails here.
//!
//! The values were recorded on x86_64 with AVX2 and FMA, where matrixmultiply picks its FMA
//! kernels; other CPUs round differently, so there the test checks that two runs agree.

use dycot_engine::{Compiler, Limits, Sandbox, Snippet};
use dycot_ppo::nn::flatten;
use dycot_ppo::{train, PpoConfig, RewardSource, TrainReport, TrainedPolicy};
use sha2::{Digest, Sha256};

fn fingerprint(report: &TrainReport, policy: &TrainedPolicy) -> String {
    let mut h = Sha256::new();
    for p in flatten(&policy.model) {
        h.update(p.to_bits().to_le_bytes());
    }
    for c in &report.curve {
        h.update(c.steps.to_le_bytes());
        h.update(c.fitness_mean.to_bits().to_le_bytes());
        h.update(c.shaped_return.unwrap_or(f64::NAN).to_bits().to_le_bytes());
        for (name, v) in &c.components {
            h.update(name.as_bytes());
            h.update(v.to_bits().to_le_bytes());
        }
    }
    if let Some(s) = &policy.norm.obs {
        for v in s.mean.iter().chain(&s.var) {
            h.update(v.to_bits().to_le_bytes());
        }
    }
    h.update(report.steps.to_le_bytes());
    hex::encode(&h.finalize()[..12])
}

fn config(seed: u64, steps: u64, normalize: bool) -> PpoConfig {
    PpoConfig {
        total_timesteps: steps,
        n_envs: 2,
        n_steps: 256,
        batch_size: 64,
        n_epochs: 2,
        eval_freq: 1024,
        eval_episodes: 2,
        normalize_obs: normalize,
        normalize_reward: normalize,
        seed,
        ..PpoConfig::default()
    }
}

const SHAPED: &str = r#"fn compute_reward(t: &Transition, c: &mut Components) -> f32 {
    let upright = 1.0 - (t.pole_angle() / 0.21).abs();
    let centred = -0.1 * t.cart_position().abs();
    c.add("upright", upright);
    c.add("centred", centred);
    upright + centred
}
"#;

fn runs() -> Vec<(&'static str, String)> {
    let cartpole = dycot_envs::descriptor("cartpole").unwrap();
    let walker = dycot_envs::descriptor("bipedal_walker").unwrap();
    let compiled = Compiler::default().compile(&Snippet::rust(SHAPED), cartpole).expect("the pinned reward compiles");
    let module = Sandbox::new(Limits::default()).unwrap().load(&compiled, cartpole).unwrap();
    let mut out = Vec::new();
    // The last run ends mid-rollout (3000 is not a multiple of 2 × 256).
    for (name, env, reward, cfg) in [
        ("cartpole_builtin", cartpole, RewardSource::Builtin, config(3, 4096, false)),
        ("cartpole_module_normalised", cartpole, RewardSource::Module(module), config(5, 4096, true)),
        ("walker_builtin_normalised", walker, RewardSource::Builtin, config(7, 3000, true)),
        (
            "cartpole_keep_best",
            cartpole,
            RewardSource::Builtin,
            PpoConfig { keep_best: true, eval_freq: 512, ..config(9, 4096, false) },
        ),
    ] {
        let (report, policy) = train(env, &reward, &cfg, &mut |_, _| {}).unwrap();
        assert!(report.error.is_none(), "{name}: {:?}", report.error);
        out.push((name, fingerprint(&report, &policy)));
    }
    out
}

const PINNED: &[(&str, &str)] = &[
    ("cartpole_builtin", "6104806f6fcccb9c5a303d16"),
    ("cartpole_module_normalised", "5e4fdc233adcb3a947a2c087"),
    ("walker_builtin_normalised", "7df6b5b0a25426f904f05c41"),
    ("cartpole_keep_best", "3277f8113dbec01d72189124"),
];

fn pinned_cpu() -> bool {
    #[cfg(target_arch = "x86_64")]
    return std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma");
    #[cfg(not(target_arch = "x86_64"))]
    return false;
}

#[test]
fn short_trainings_reproduce_their_pinned_results_bit_for_bit() {
    let got = runs();
    if !pinned_cpu() {
        assert_eq!(got, runs(), "two runs with the same seeds differ");
        return;
    }
    assert_eq!(got.len(), PINNED.len());
    for ((name, fp), (pname, pinned)) in got.iter().zip(PINNED) {
        assert_eq!(name, pname);
        assert_eq!(fp, pinned, "{name}: training result changed (got {fp})");
    }
}
