//! The statistics of the report's tables, over finished runs.

use crate::controllers::kde_entropy;
use crate::run::{Candidate, State, Status};

/// Tables 2 and 3: fitness statistics over a set of trained candidates.
#[derive(Debug, Clone, PartialEq)]
pub struct Spread {
    /// Candidates (N).
    pub n: usize,
    /// Average.
    pub avg: f64,
    /// Maximum.
    pub max: f64,
    /// Minimum.
    pub min: f64,
    /// Population standard deviation.
    pub std: f64,
    /// The paper's efficiency ratio, avg / std (`None` when std is 0).
    pub efficiency: Option<f64>,
}

/// The spread of `fits` (`None` when empty).
pub fn spread(fits: &[f64]) -> Option<Spread> {
    let (avg, std) = dycot_ppo::stats::mean_std(fits)?;
    Some(Spread {
        n: fits.len(),
        avg,
        max: fits.iter().copied().fold(f64::NEG_INFINITY, f64::max),
        min: fits.iter().copied().fold(f64::INFINITY, f64::min),
        std,
        efficiency: (std > 0.0).then(|| avg / std),
    })
}

/// Every trained candidate of a run (a reward failure in training does not count).
pub fn trained(state: &State) -> impl Iterator<Item = &Candidate> {
    state.iterations.iter().flat_map(|it| &it.candidates).filter(|c| c.status() == Status::Trained)
}

/// The finite fitness of every trained candidate of `states`.
pub fn fitnesses<'a>(states: impl IntoIterator<Item = &'a State>) -> Vec<f64> {
    states.into_iter().flat_map(trained).filter_map(Candidate::fitness).filter(|f| f.is_finite()).collect()
}

/// Appendix D of a set of runs on one env.
#[derive(Debug, Clone, PartialEq)]
pub struct SignalSeparation {
    /// H_noise: the normalised KDE entropy of the candidates' normalised fitness within one
    /// iteration (the search's H_k), mean and std over every iteration of every run.
    pub h_noise: (f64, f64),
    /// H_total: the same entropy over all of a run's candidates, mean and std over runs.
    pub h_total: (f64, f64),
    /// R = σ²_inter / σ²_intra per run (variance of the iteration means over the mean
    /// within-iteration variance), mean over the runs where it is defined.
    pub ratio: Option<f64>,
    /// Runs.
    pub runs: usize,
}

/// Appendix D over `states` (`None` without any trained candidate).
pub fn signal_separation(states: &[&State]) -> Option<SignalSeparation> {
    let scores = |it: &crate::run::Iteration| -> Vec<f64> {
        it.candidates
            .iter()
            .filter(|c| c.status() == Status::Trained)
            .filter_map(|c| c.train.as_ref().map(|t| t.score))
            .filter(|s| s.is_finite())
            .collect()
    };
    let mut within = Vec::new();
    let mut total = Vec::new();
    let mut ratios = Vec::new();
    for s in states {
        let per_iteration: Vec<Vec<f64>> = s.iterations.iter().map(scores).filter(|v| !v.is_empty()).collect();
        if per_iteration.is_empty() {
            continue;
        }
        within.extend(per_iteration.iter().filter(|v| v.len() >= 2).map(|v| kde_entropy(v)));
        let all: Vec<f64> = per_iteration.iter().flatten().copied().collect();
        total.push(kde_entropy(&all));
        let means: Vec<f64> = per_iteration.iter().map(|v| v.iter().sum::<f64>() / v.len() as f64).collect();
        let inter = dycot_ppo::stats::mean_std(&means).map(|(_, sd)| sd * sd);
        let intra: Vec<f64> =
            per_iteration.iter().filter_map(|v| dycot_ppo::stats::mean_std(v)).map(|(_, sd)| sd * sd).collect();
        let intra = dycot_ppo::stats::mean_std(&intra).map(|(m, _)| m);
        if let (Some(inter), Some(intra)) = (inter, intra) {
            if intra > 0.0 && per_iteration.len() >= 2 {
                ratios.push(inter / intra);
            }
        }
    }
    if total.is_empty() {
        return None;
    }
    let ms = |v: &[f64]| dycot_ppo::stats::mean_std(v).unwrap_or((f64::NAN, f64::NAN));
    Some(SignalSeparation {
        h_noise: ms(&within),
        h_total: ms(&total),
        ratio: dycot_ppo::stats::mean_std(&ratios).map(|(m, _)| m),
        runs: total.len(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spreads_follow_the_papers_efficiency_ratio() {
        let s = spread(&[1.0, 3.0]).unwrap();
        assert_eq!((s.n, s.avg, s.max, s.min, s.std), (2, 2.0, 3.0, 1.0, 1.0));
        assert_eq!(s.efficiency, Some(2.0));
        assert_eq!(spread(&[5.0]).unwrap().efficiency, None);
        assert_eq!(spread(&[]), None);
    }
}
