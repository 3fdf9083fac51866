//! Trajectory alignment: does the reward order episodes the way the task's fitness does?
//!
//! Episodes of the env's scripted policy, of random play and of each constant action are
//! scored twice, by the reward's return and by the env's fitness. Kendall's τ-b between the
//! two scores (the trajectory alignment coefficient of Muslimani et al., 2025) is 1 when the
//! reward orders every pair of episodes as the fitness does, −1 when it reverses every pair,
//! and near 0 when it ignores what the task measures. It needs a dozen episodes and no
//! training, so it can rank candidates before RL.

use super::*;

/// Episodes of each stochastic policy (the scripted one, random play).
const EPISODES: u64 = 3;

/// How well a reward's returns rank episodes by the task's fitness.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Alignment {
    /// Kendall's τ-b between the episodes' returns and fitnesses, in [−1, 1].
    pub tau: f64,
    /// Episodes ranked.
    pub episodes: usize,
}

/// Kendall's τ-b of the pairs `(x, y)`: (concordant − discordant) / √((n₀ − tₓ)(n₀ − t_y)),
/// where tₓ and t_y count the pairs tied in x and in y. `None` when either side has no two
/// different values (the order carries no information).
pub fn kendall_tau_b(pairs: &[(f64, f64)]) -> Option<f64> {
    let (mut score, mut tied_x, mut tied_y, mut n0) = (0i64, 0i64, 0i64, 0i64);
    for (i, a) in pairs.iter().enumerate() {
        for b in &pairs[i + 1..] {
            n0 += 1;
            let (dx, dy) = (a.0.total_cmp(&b.0) as i64, a.1.total_cmp(&b.1) as i64);
            tied_x += i64::from(dx == 0);
            tied_y += i64::from(dy == 0);
            score += dx * dy;
        }
    }
    let denominator = ((n0 - tied_x) as f64 * (n0 - tied_y) as f64).sqrt();
    (denominator > 0.0).then(|| score as f64 / denominator)
}

/// Below this τ-b a reward's ranking of episodes is a `reward_hacking` finding of class
/// `misaligned` (when the env has a scripted policy to rank against). Over 65 trained
/// CartPole candidates of the default run, none below τ-b 0.6 reached a fitness of 85; the
/// floor sits lower because episode fitness is noisier elsewhere (a sound SpaceMining reward
/// ranks its episodes at 0.39).
pub const ALIGNMENT_FLOOR: f64 = 0.3;

/// An episode named by the policy that played it.
type Named = (String, Episode);

/// The episodes the alignment ranks, each named by its policy.
fn ranked(module: &RewardModule, d: &'static EnvDescriptor, seed: u64) -> Option<Vec<Named>> {
    let mut policies: Vec<(String, Policy, u64)> = Vec::new();
    if let Some((name, scripted)) = dycot_envs::policies::scripted(&d.id) {
        policies.push((format!("scripted policy ({name})"), Policy::Scripted(scripted), EPISODES));
    }
    policies.push(("random play".into(), Policy::Random, EPISODES));
    policies
        .extend(constant_actions(d).into_iter().map(|a| (format!("constant action {a:?}"), Policy::Constant(a), 1)));
    let mut out = Vec::new();
    for (name, mut policy, n) in policies {
        for (e, ep) in episodes(module, d, &mut policy, n, seed)?.into_iter().enumerate() {
            let label = if n > 1 { format!("{name}, episode {}", e + 1) } else { name.clone() };
            out.push((label, ep));
        }
    }
    Some(out)
}

/// The alignment of `module`'s reward on `d`, from episodes seeded from `seed`; `None` for an
/// env that is not built in, when the reward fails in an episode, or when the episodes give no
/// order (every fitness or every return equal).
pub fn alignment(module: &RewardModule, d: &'static EnvDescriptor, seed: u64) -> Option<Alignment> {
    judge(module, d, seed, -1.0).0
}

/// What each of a reward's components earns in the alignment's episodes.
#[derive(Debug, Clone, PartialEq)]
pub struct ComponentReturns {
    /// The components, in [`RewardModule::components`] order.
    pub components: Vec<String>,
    /// Per episode: each component's return (in that order) and the env's fitness.
    pub episodes: Vec<(Vec<f64>, f64)>,
}

/// The component returns of `module`'s reward in the episodes [`alignment`] ranks, seeded
/// from `seed`; `None` where [`alignment`] has none (an env that is not built in, a reward
/// that fails in an episode) or the module declares no component.
pub fn component_returns(module: &RewardModule, d: &'static EnvDescriptor, seed: u64) -> Option<ComponentReturns> {
    if !dycot_envs::is_built_in(d) || module.components().is_empty() {
        return None;
    }
    let episodes = ranked(module, d, seed)?.into_iter().map(|(_, e)| (e.components, e.fitness)).collect();
    Some(ComponentReturns { components: module.components().to_vec(), episodes })
}

/// The alignment, and a `misaligned` finding when τ-b is below `floor` and the env has a
/// scripted policy (without one, every episode may fail alike and the order is noise). The
/// finding names the pair of episodes the reward orders most wrongly.
pub(super) fn judge(
    module: &RewardModule,
    d: &'static EnvDescriptor,
    seed: u64,
    floor: f64,
) -> (Option<Alignment>, Option<Finding>) {
    // An env stepped in Python has no rollouts here.
    if !dycot_envs::is_built_in(d) {
        return (None, None);
    }
    let Some(eps) = ranked(module, d, seed) else { return (None, None) };
    let pairs: Vec<(f64, f64)> = eps.iter().map(|(_, e)| (e.ret, e.fitness)).collect();
    let Some(tau) = kendall_tau_b(&pairs) else { return (None, None) };
    let a = Alignment { tau, episodes: eps.len() };
    if tau >= floor || dycot_envs::policies::scripted(&d.id).is_none() {
        return (Some(a), None);
    }
    // The discordant pair with the widest fitness gap: the better episode earns less.
    let mut worst: Option<(&Named, &Named)> = None;
    for (i, x) in eps.iter().enumerate() {
        for y in &eps[i + 1..] {
            let (better, worse) = if x.1.fitness >= y.1.fitness { (x, y) } else { (y, x) };
            let gap = better.1.fitness - worse.1.fitness;
            if gap > 0.0 && better.1.ret < worse.1.ret && worst.is_none_or(|w| gap > w.0 .1.fitness - w.1 .1.fitness) {
                worst = Some((better, worse));
            }
        }
    }
    let listed: Vec<String> = eps
        .iter()
        .map(|(n, e)| format!("{n}: return {:.2} over {:.0} steps, fitness {:.1}", e.ret, e.len, e.fitness))
        .collect();
    let example = worst.map_or(String::new(), |(b, w)| {
        format!(
            " For example {} (fitness {:.1}) earns {:.2}, less than {} (fitness {:.1}), which earns {:.2}.",
            b.0, b.1.fitness, b.1.ret, w.0, w.1.fitness, w.1.ret
        )
    });
    let detail = format!(
        "the reward does not rank episodes the way the task's fitness does: Kendall tau {tau:.2} over {} episodes (at least {floor:.2} needed; 1 means the same order).{example} Episodes: {}",
        eps.len(),
        listed.join("; ")
    );
    let finding = Finding {
        kind: FindingKind::RewardHacking,
        class: "misaligned".into(),
        detail,
        line: None,
        input: None,
        shrunk: false,
        after_executions: 0,
        after_seconds: 0.0,
    };
    (Some(a), Some(finding))
}

#[cfg(test)]
mod tests {
    use super::kendall_tau_b;

    #[test]
    fn tau_b_counts_concordant_discordant_and_tied_pairs() {
        let up = [(1.0, 10.0), (2.0, 20.0), (3.0, 30.0)];
        assert_eq!(kendall_tau_b(&up), Some(1.0));
        let down = [(3.0, 10.0), (2.0, 20.0), (1.0, 30.0)];
        assert_eq!(kendall_tau_b(&down), Some(-1.0));
        // x: 1 1 2 3, y: 1 2 2 3 -> C = 4, D = 0, tx = 1, ty = 1, n0 = 6: 4 / 5.
        let tied = [(1.0, 1.0), (1.0, 2.0), (2.0, 2.0), (3.0, 3.0)];
        assert!((kendall_tau_b(&tied).unwrap() - 0.8).abs() < 1e-12);
        assert_eq!(kendall_tau_b(&[(1.0, 1.0), (1.0, 2.0)]), None, "no order in x");
        assert_eq!(kendall_tau_b(&[(1.0, 5.0)]), None, "no pair");
    }
}
