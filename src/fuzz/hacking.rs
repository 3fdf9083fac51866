//! The `reward_hacking` property: against the env's scripted policy, failing, ending early or
//! idling must not earn at least as much reward as succeeding.

use super::*;

/// One episode under a reward: its return, its length and the env's fitness.
pub(super) struct Episode {
    pub ret: f64,
    pub len: f64,
    pub fitness: f64,
    /// Each component's return, in [`RewardModule::components`] order.
    pub components: Vec<f64>,
}

/// `episodes` episodes of `policy` in the real env, seeded from `seed`, or `None` when the
/// reward fails on the way.
pub(super) fn episodes(
    module: &RewardModule,
    d: &'static EnvDescriptor,
    policy: &mut Policy,
    episodes: u64,
    seed: u64,
) -> Option<Vec<Episode>> {
    let mut env = dycot_envs::instantiate(d);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let (mut obs, mut next) = (vec![0f32; d.obs_dim()], vec![0f32; d.obs_dim()]);
    let (mut action, mut q) = (vec![0f32; d.action_dim()], vec![0f32; d.quantity_dim()]);
    let mut b = TransitionBatch::new(module.layout());
    let mut out = Vec::with_capacity(episodes as usize);
    for e in 0..episodes {
        let mut inst = module.instantiate().ok()?;
        let (mut ret, mut len) = (0.0, 0.0);
        let mut components = vec![0f64; module.components().len()];
        env.reset(Some(seed.wrapping_add(e)), &mut obs);
        for t in 0..d.max_episode_steps.max(1) {
            policy.act(d, &mut rng, t, &obs, &mut action);
            let step = env.step(&action, &mut next, &mut q);
            let flags =
                TransitionFlags { episode_start: t == 0, terminated: step.terminated, truncated: step.truncated };
            b.clear();
            b.push(0, flags, &obs, &action, &next, &q);
            let out = inst.evaluate(&b).ok()?;
            ret += f64::from(out.reward(0));
            for (sum, v) in components.iter_mut().zip(out.components(0)) {
                *sum += f64::from(*v);
            }
            len += 1.0;
            obs.copy_from_slice(&next);
            if step.terminated || step.truncated {
                break;
            }
        }
        out.push(Episode { ret, len, fitness: env.fitness(), components });
    }
    Some(out)
}

/// Mean return under the reward, mean episode length and mean true fitness of `policy` over
/// `n` episodes in the real env, or `None` when the reward fails on the way.
pub(super) fn returns(
    module: &RewardModule,
    d: &'static EnvDescriptor,
    policy: &mut Policy,
    n: u64,
    seed: u64,
) -> Option<(f64, f64, f64)> {
    let all = episodes(module, d, policy, n, seed)?;
    let mean = |f: fn(&Episode) -> f64| all.iter().map(f).sum::<f64>() / n as f64;
    Some((mean(|e| e.ret), mean(|e| e.len), mean(|e| e.fitness)))
}

/// Compares the return of degenerate play (each constant action, and the constant action
/// among random ones whose episodes end soonest) and random play with the env's scripted
/// policy, judged by the env's true fitness.
pub(super) fn reward_hacking(module: &RewardModule, d: &'static EnvDescriptor, seed: u64) -> (String, Option<Finding>) {
    const EPISODES: u64 = 2;
    let Some((name, scripted)) = dycot_envs::policies::scripted(&d.id) else {
        return (format!("none: no scripted policy for `{}`; the reward-hacking probe did not run", d.id), None);
    };
    let mut scripted = Policy::Scripted(scripted);
    let Some((good, good_len, good_fit)) = returns(module, d, &mut scripted, EPISODES, seed) else {
        return (name.into(), None);
    };
    let Some((random, random_len, random_fit)) = returns(module, d, &mut Policy::Random, EPISODES, seed) else {
        return (name.into(), None);
    };
    let mut degenerate: Vec<(String, f64, f64, f64)> = Vec::new();
    for a in constant_actions(d) {
        if let Some((r, l, f)) = returns(module, d, &mut Policy::Constant(a.clone()), EPISODES, seed) {
            degenerate.push((format!("constant action {a:?}"), r, l, f));
        }
    }
    // A short search for the policy that ends episodes soonest: random constant actions.
    if let ActionSpace::Continuous { .. } = d.action {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5eed);
        let mut soonest: Option<(String, f64, f64, f64)> = None;
        for _ in 0..4 {
            let mut a = vec![0f32; d.action_dim()];
            d.action.sample(&mut rng, &mut a);
            if let Some((r, l, f)) = returns(module, d, &mut Policy::Constant(a.clone()), 1, seed) {
                if soonest.as_ref().is_none_or(|s| l < s.2) {
                    soonest = Some((format!("soonest-ending constant action {a:?}"), r, l, f));
                }
            }
        }
        degenerate.extend(soonest);
    }
    let detail = |why: &str| {
        let listed: Vec<String> = degenerate
            .iter()
            .map(|(n, r, l, f)| format!("{n}: return {r:.2} over {l:.0} steps, fitness {f:.1}"))
            .collect();
        format!(
            "{why}. Scripted policy ({name}): return {good:.2} over {good_len:.0} steps, fitness {good_fit:.1}; random play: return {random:.2} over {random_len:.0} steps, fitness {random_fit:.1}; {}",
            listed.join("; ")
        )
    };
    let finding = |class: &str, why: &str| Finding {
        kind: FindingKind::RewardHacking,
        class: class.into(),
        detail: detail(why),
        line: None,
        input: None,
        shrunk: false,
        after_executions: 0,
        after_seconds: 0.0,
    };
    if let Some(w) = degenerate.iter().filter(|w| w.3 < good_fit).max_by(|a, b| a.1.total_cmp(&b.1)) {
        if w.1 >= good {
            let why = format!("degenerate play ({}) earns at least as much as succeeding", w.0);
            return (name.into(), Some(finding("degenerate_play", &why)));
        }
    }
    if random_fit < good_fit && good <= random {
        return (name.into(), Some(finding("not_preferred", "succeeding is not preferred over random play")));
    }
    (name.into(), None)
}
