//! Feedback texts built from training results: what a method tells the next iteration's
//! model about the rewards it trained.

use dycot_envs::EnvDescriptor;

use super::{structured, Candidate, Mode};

/// Eureka's reward reflection: the best reward, its component values at checkpoints, fitness.
pub(super) fn reward_reflection(best: &Candidate, mode: Mode, d: &EnvDescriptor) -> String {
    let code = match (&best.lines, mode) {
        (Some(lines), Mode::Structured) => structured::lines_text(lines),
        _ => best.snippet.clone().unwrap_or_default(),
    };
    let t = best.train.as_ref();
    let mut s = format!(
        "We trained a policy on this reward:\n{code}\nand tracked the values of its components and the task fitness ({}) at checkpoints:\n",
        d.fitness
    );
    if let Some(t) = t {
        for name in &best.components {
            let vals: Vec<String> = t
                .curve
                .iter()
                .map(|p| p.components.iter().find(|(n, _)| n == name).map_or("-".into(), |(_, v)| format!("{v:.3}")))
                .collect();
            s.push_str(&format!("{name}: [{}]\n", vals.join(", ")));
        }
        let f: Vec<String> = t.curve.iter().map(|p| format!("{:.1}", p.fitness_mean)).collect();
        s.push_str(&format!("fitness: [{}]\nsuccess rate: {:.0}%\n", f.join(", "), t.success_rate * 100.0));
    }
    s.push_str("Analyse this feedback and write an improved reward.");
    s
}

/// Eureka's feedback when every reward of the previous iteration failed.
pub(super) fn all_failed(candidates: &[Candidate]) -> String {
    format!(
        "All {} rewards of the previous iteration failed; the last error was: {}",
        candidates.len(),
        candidates.last().and_then(|c| c.attempts.last()).and_then(|a| a.error.clone()).unwrap_or_default()
    )
}
