//! Confirming a failure on the original module and shrinking it: one transition field by
//! field towards simple values, an episode to its shortest failing prefix.

use super::*;
use dycot_engine::InvalidKind;

/// The first failure of `inputs` evaluated one per call, in order, in a fresh instance.
pub(super) fn first_failure(module: &RewardModule, inputs: &[Transition]) -> Option<(usize, RewardError)> {
    let mut inst = module.instantiate().ok()?;
    let mut one = TransitionBatch::new(module.layout());
    for (i, t) in inputs.iter().enumerate() {
        one.clear();
        t.push(&mut one);
        if let Err(e) = inst.evaluate(&one) {
            return Some((i, e));
        }
    }
    None
}

/// Reward and components of `inputs` evaluated as one batch in a fresh instance.
pub(super) fn outputs(module: &RewardModule, inputs: &[Transition]) -> Result<Vec<Vec<f32>>, RewardError> {
    let mut b = TransitionBatch::new(module.layout());
    for t in inputs {
        t.push(&mut b);
    }
    let mut inst = module.instantiate()?;
    let o = inst.evaluate(&b)?;
    Ok((0..o.len()).map(|i| [&[o.reward(i)][..], o.components(i)].concat()).collect())
}

pub(super) fn class_of(e: &RewardError) -> (FindingKind, String, Option<u32>) {
    match e {
        RewardError::Trap { trap, line, .. } => (FindingKind::Trap, trap.as_str().to_string(), *line),
        RewardError::InvalidOutput { invalid, .. } => {
            let c = match invalid {
                InvalidKind::Magnitude => "huge",
                other => other.as_str(),
            };
            (FindingKind::InvalidOutput, c.to_string(), None)
        }
        other => (FindingKind::Trap, other.kind().to_string(), None),
    }
}

pub(super) fn fails_as(module: &RewardModule, inputs: &[Transition], class: &str) -> bool {
    first_failure(module, inputs).is_some_and(|(i, e)| i + 1 == inputs.len() && class_of(&e).1 == class)
}

/// Shrinks a failing transition: each value toward 0 (then to a rounded value), each flag off,
/// slot 0, keeping each change that still fails the same way.
pub(super) fn shrink_one(module: &RewardModule, t: &Transition, class: &str) -> Transition {
    let same = |c: &Transition| fails_as(module, std::slice::from_ref(c), class);
    let mut best = t.clone();
    let n = best.values().count();
    for k in 0..n {
        let v = *best.values().nth(k).expect("in range");
        for candidate in [0.0f32, v.round(), (v * 100.0).round() / 100.0] {
            if candidate == v {
                continue;
            }
            let mut c = best.clone();
            *c.values_mut().nth(k).expect("in range") = candidate;
            if same(&c) {
                best = c;
                break;
            }
        }
    }
    for flag in 0..3 {
        let mut c = best.clone();
        let f = [&mut c.episode_start, &mut c.terminated, &mut c.truncated];
        if !*f[flag] {
            continue;
        }
        *f[flag] = false;
        if same(&c) {
            best = c;
        }
    }
    let mut c = best.clone();
    c.env_index = 0;
    if same(&c) {
        best = c;
    }
    best
}

/// Shrinks a failing episode to its shortest failing suffix (a fresh instance starts with fresh
/// state, so the suffix is the shortest history that reproduces it).
pub(super) fn shrink_episode(module: &RewardModule, ts: &[Transition], class: &str) -> Vec<Transition> {
    let (mut keep_fail, mut lo) = (ts.len(), 1);
    // Binary search on the suffix length; `keep_fail` always reproduces.
    while lo < keep_fail {
        let mid = (lo + keep_fail) / 2;
        if fails_as(module, &ts[ts.len() - mid..], class) {
            keep_fail = mid;
        } else {
            lo = mid + 1;
        }
    }
    ts[ts.len() - keep_fail..].to_vec()
}
