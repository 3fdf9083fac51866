//! The host's sign search over a structured candidate's components.
//!
//! A small model often gets a component's direction wrong: it rewards the pole angle it meant
//! to penalise. A structured reward is R = Σ sᵢ·wᵢ·rᵢ with each rᵢ recorded per transition,
//! so one batch of alignment episodes (the env's scripted policy, random play, each constant
//! action) gives every component's return Gᵢ per episode, and the return of any sign choice is
//! Σ sᵢ·wᵢ·Gᵢ without running the reward again. All 2^K choices are ranked by Kendall τ-b
//! against the env's fitness ([`crate::fuzz::kendall_tau_b`], the trajectory alignment
//! coefficient); the intents of the best are adopted when it beats the model's own by
//! [`SIGN_MARGIN`]. Nothing here knows an env: the episodes and the fitness come from the
//! descriptor's env and its scripted policy.

use dycot_engine::{Compiler, Lang, Sandbox, Snippet};
use dycot_envs::EnvDescriptor;

use super::structured;
use crate::fuzz::{self, ComponentReturns};
use crate::run::{Intent, Line, Plan, SignFlip};

/// How much higher τ-b a sign choice must rank the episodes than the model's own to be
/// adopted: one pair of the eight CartPole episodes moves τ-b by about 0.07.
pub const SIGN_MARGIN: f64 = 0.1;

/// The best sign choice for `weights` (each component's signed weight, in the order of
/// `r.components`): which components to reverse, τ-b as written and τ-b reversed. Among
/// choices that rank equally, the one reversing fewest components wins. `None` when the
/// weights do not match the components or the episodes give no order.
pub fn best_flips(r: &ComponentReturns, weights: &[f64]) -> Option<(Vec<bool>, f64, f64)> {
    let k = weights.len();
    if k != r.components.len() || k == 0 || k > 16 {
        return None;
    }
    let tau = |mask: u32| {
        let pairs: Vec<(f64, f64)> = r
            .episodes
            .iter()
            .map(|(g, fitness)| {
                let ret = g
                    .iter()
                    .zip(weights)
                    .enumerate()
                    .map(|(i, (g, w))| if mask >> i & 1 == 1 { -w * g } else { w * g })
                    .sum();
                (ret, *fitness)
            })
            .collect();
        fuzz::kendall_tau_b(&pairs)
    };
    let before = tau(0)?;
    let (mut best, mut best_tau) = (0u32, before);
    for mask in 1..1u32 << k {
        let Some(t) = tau(mask) else { continue };
        if t > best_tau + 1e-12 || (t >= best_tau - 1e-12 && mask.count_ones() < best.count_ones()) {
            (best, best_tau) = (mask, t);
        }
    }
    Some(((0..k).map(|i| best >> i & 1 == 1).collect(), before, best_tau))
}

/// A structured candidate: its `lines`, the `plan` they were assembled with (`None`: the
/// free-names defaults) and the snippet `source` that came out.
pub(super) struct Structured<'a> {
    pub lang: Lang,
    pub lines: &'a [Line],
    pub plan: Option<&'a Plan>,
    pub source: &'a str,
}

/// The sign search on a structured candidate: the snippet with the best signs and what
/// changed, or `None` when the model's signs stand (no scripted policy for the env, no gain of
/// [`SIGN_MARGIN`], a reward that fails in an episode, a snippet that is not what the lines
/// and the plan assemble to).
pub(super) fn search(
    compiler: &Compiler,
    sandbox: &Sandbox,
    d: &'static EnvDescriptor,
    c: Structured<'_>,
    seed: u64,
) -> Option<(String, SignFlip)> {
    let Structured { lang, lines, plan, source } = c;
    // Without a scripted policy every episode may fail alike: their order is noise.
    let _scripted = dycot_envs::policies::scripted(&d.id)?;
    if structured::assemble(lines, plan, lang, d).ok()? != source {
        return None;
    }
    let components = structured::effective_plan(lines, plan);
    let source = source.to_string();
    let compiled = compiler.compile(&Snippet { lang, source }, d).ok()?;
    let module = sandbox.load(&compiled, d).ok()?;
    let returns = fuzz::component_returns(&module, d, seed)?;
    let weights: Vec<f64> = components.iter().map(|c| c.signed_weight()).collect();
    let (flips, tau_before, tau_after) = best_flips(&returns, &weights)?;
    if tau_after < tau_before + SIGN_MARGIN {
        return None;
    }
    let mut reversed = Plan { objective: plan.map(|p| p.objective.clone()).unwrap_or_default(), components };
    let mut flipped = Vec::new();
    for (c, flip) in reversed.components.iter_mut().zip(&flips) {
        if *flip {
            c.intent = match c.intent {
                Intent::Encourage => Intent::Discourage,
                Intent::Discourage => Intent::Encourage,
            };
            flipped.push(c.name.clone());
        }
    }
    let source = structured::assemble(lines, Some(&reversed), lang, d).ok()?;
    Some((source, SignFlip { flipped, tau_before, tau_after }))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn returns(episodes: Vec<(Vec<f64>, f64)>) -> ComponentReturns {
        ComponentReturns { components: vec!["a".into(), "b".into()], episodes }
    }

    #[test]
    fn the_sign_choice_that_orders_episodes_by_fitness_wins() {
        // Component a grows with fitness, b against it; the model penalised a and rewarded b.
        let r = returns(vec![(vec![1.0, 3.0], 10.0), (vec![2.0, 2.0], 20.0), (vec![3.0, 1.0], 30.0)]);
        let (flips, before, after) = best_flips(&r, &[-1.0, 0.5]).unwrap();
        assert_eq!(before, -1.0);
        assert_eq!(after, 1.0);
        // Reversing a alone already orders them (-(-1)*a + 0.5*b grows with fitness).
        assert_eq!(flips, vec![true, false]);
    }

    #[test]
    fn signs_that_already_rank_best_are_kept() {
        let r = returns(vec![(vec![1.0, 0.0], 10.0), (vec![2.0, 0.0], 20.0), (vec![3.0, 0.0], 30.0)]);
        // b is always 0: reversing it changes nothing, and fewer reversals win a tie.
        assert_eq!(best_flips(&r, &[1.0, 2.0]), Some((vec![false, false], 1.0, 1.0)));
        assert_eq!(best_flips(&r, &[1.0]), None, "weights must match the components");
        let flat = returns(vec![(vec![1.0, 1.0], 10.0), (vec![2.0, 2.0], 10.0)]);
        assert_eq!(best_flips(&flat, &[1.0, 1.0]), None, "equal fitnesses give no order");
    }
}
