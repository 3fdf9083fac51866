//! The two dynamic controllers of DyCoT-RE (appendix B): the sampling temperature follows the
//! entropy, confidence and performance of each iteration's candidates (Algorithm 2), and each
//! stage's model is chosen from its pool by performance with exploration (Algorithm 1).
//!
//! Both are pure state machines over the numbers the search feeds them, so they can be checked
//! against hand-computed traces. Values passed in should be normalised per environment
//! (returns differ by orders of magnitude across envs). Where the appendix leaves a detail
//! open, the choice is stated on the item.

use std::collections::BTreeMap;

use dycot_llm::Stage;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// Points of the grid on which the KDE is evaluated for the entropy.
const KDE_GRID: usize = 64;

/// Normalised entropy in [0, 1] of `values` by Gaussian kernel density estimation.
///
/// Values are expected normalised to [0, 1]. Bandwidth by Scott's rule (σ·n^(-1/5)); the
/// density is evaluated on 64 points spanning [0, 1] (extended to cover any value outside it)
/// and the discrete entropy of those weights is divided by ln 64, so rewards concentrated in a
/// narrow band score low and rewards spread over the range score high. Fewer than two values,
/// or no spread, give 0 (a fully concentrated distribution).
pub fn kde_entropy(values: &[f64]) -> f64 {
    let n = values.len();
    if n < 2 {
        return 0.0;
    }
    let mean = values.iter().sum::<f64>() / n as f64;
    let std = (values.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / (n as f64 - 1.0)).sqrt();
    if !(std > 1e-12) {
        return 0.0;
    }
    let h = std * (n as f64).powf(-0.2);
    let lo = values.iter().copied().fold(0.0, f64::min);
    let hi = values.iter().copied().fold(1.0, f64::max);
    let density: Vec<f64> = (0..KDE_GRID)
        .map(|i| {
            let x = lo + (hi - lo) * i as f64 / (KDE_GRID - 1) as f64;
            values.iter().map(|v| (-0.5 * ((x - v) / h).powi(2)).exp()).sum::<f64>()
        })
        .collect();
    let total: f64 = density.iter().sum();
    let entropy: f64 = density.iter().map(|d| d / total).filter(|p| *p > 0.0).map(|p| -p * p.ln()).sum();
    // `+ 0.0` turns a -0.0 (all mass in one bin) into 0.0, which prints without a sign.
    (entropy / (KDE_GRID as f64).ln()).clamp(0.0, 1.0) + 0.0
}

/// Confidence = 1 / coefficient of variation = |mean| / std (population std). No spread gives
/// infinity; a zero mean gives 0.
pub fn confidence(values: &[f64]) -> f64 {
    let Some((mean, std)) = dycot_ppo::stats::mean_std(values) else { return 0.0 };
    if std == 0.0 {
        f64::INFINITY
    } else {
        mean.abs() / std
    }
}

/// JSON has no infinity: serde_json writes an infinite C_k (scores without spread) as `null`,
/// and this reads it back as infinity.
pub fn null_is_infinite<'de, D: serde::Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::INFINITY))
}

/// Run files written before C_k was kept unbounded hold this for "no spread".
const OLD_CONFIDENCE_CAP: f64 = 1e6;

/// Confidence as printed: scores without spread have infinite confidence, shown as `∞`.
pub fn show_confidence(c: f64) -> String {
    if c.is_infinite() || c >= OLD_CONFIDENCE_CAP {
        "∞ (no spread)".into()
    } else {
        format!("{c:.2}")
    }
}

/// Thresholds, factors and bounds of Algorithm 2 (the appendix's values by default).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TemperatureConfig {
    /// Entropy below this raises the temperature by `entropy_up`.
    pub entropy_low: f64,
    /// Entropy above this lowers it by `entropy_down`.
    pub entropy_high: f64,
    /// Factor for low entropy.
    pub entropy_up: f64,
    /// Factor for high entropy.
    pub entropy_down: f64,
    /// Confidence above this lowers the temperature by `confidence_down`.
    pub confidence_high: f64,
    /// Confidence below this raises it by `confidence_up`.
    pub confidence_low: f64,
    /// Factor for high confidence.
    pub confidence_down: f64,
    /// Factor for low confidence.
    pub confidence_up: f64,
    /// The current best below `drop_ratio` × the historical best (for a negative best: as far
    /// below it as that) is a performance drop.
    pub drop_ratio: f64,
    /// Factor on a performance drop.
    pub drop_factor: f64,
    /// Factor when the current best reaches the historical best.
    pub improve_factor: f64,
    /// Share of the previous temperature kept (momentum).
    pub momentum: f64,
    /// Lower bound.
    pub min: f64,
    /// Upper bound.
    pub max: f64,
    /// Temperature of the first iteration.
    pub initial: f64,
}

impl Default for TemperatureConfig {
    fn default() -> Self {
        TemperatureConfig {
            entropy_low: 0.3,
            entropy_high: 0.5,
            entropy_up: 1.1,
            entropy_down: 0.9,
            confidence_high: 0.8,
            confidence_low: 0.4,
            confidence_down: 0.95,
            confidence_up: 1.05,
            drop_ratio: 0.8,
            drop_factor: 2.0,
            improve_factor: 0.5,
            momentum: 0.9,
            min: 0.1,
            max: 1.0,
            initial: 0.7,
        }
    }
}

impl TemperatureConfig {
    /// Checks the settings can drive Algorithm 2: every value finite, the factors positive,
    /// `momentum` in [0, 1] and `0 <= min <= max` (`initial` is clamped to them); returns what
    /// is wrong, by key.
    pub fn validate(&self) -> Result<(), dycot_interface::InvalidSettings> {
        let values = [
            ("entropy_low", self.entropy_low),
            ("entropy_high", self.entropy_high),
            ("entropy_up", self.entropy_up),
            ("entropy_down", self.entropy_down),
            ("confidence_high", self.confidence_high),
            ("confidence_low", self.confidence_low),
            ("confidence_down", self.confidence_down),
            ("confidence_up", self.confidence_up),
            ("drop_ratio", self.drop_ratio),
            ("drop_factor", self.drop_factor),
            ("improve_factor", self.improve_factor),
            ("momentum", self.momentum),
            ("min", self.min),
            ("max", self.max),
            ("initial", self.initial),
        ];
        let mut bad: Vec<String> = values
            .iter()
            .filter(|(_, v)| !v.is_finite())
            .map(|(k, v)| format!("{k} must be a finite number, got {v}"))
            .collect();
        if bad.is_empty() {
            for (k, v) in [
                ("entropy_up", self.entropy_up),
                ("entropy_down", self.entropy_down),
                ("confidence_down", self.confidence_down),
                ("confidence_up", self.confidence_up),
                ("drop_factor", self.drop_factor),
                ("improve_factor", self.improve_factor),
            ] {
                if v <= 0.0 {
                    bad.push(format!("{k} is a multiplicative factor and must be positive, got {v}"));
                }
            }
            if !(0.0..=1.0).contains(&self.momentum) {
                bad.push(format!("momentum must lie in [0, 1], got {}", self.momentum));
            }
            if self.min < 0.0 || self.min > self.max {
                bad.push(format!("the bounds must satisfy 0 <= min <= max, got min {} and max {}", self.min, self.max));
            }
        }
        dycot_interface::InvalidSettings::check(bad)
    }
}

/// Keeps `t` within `[min, max]` without `f64::clamp`'s panic on bounds that a hand-edited
/// config got wrong (validation reports those; this only keeps a bad state from aborting).
fn bound(t: f64, min: f64, max: f64) -> f64 {
    t.min(max).max(min)
}

/// One update of the temperature: (H_k, C_k, R_k, T_k) and the factors behind it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TemperatureStep {
    /// KDE entropy of this iteration's rewards.
    pub entropy: f64,
    /// Confidence (1/CV); infinite (`null` in JSON) for rewards without spread.
    #[serde(deserialize_with = "null_is_infinite")]
    pub confidence: f64,
    /// Best reward of this iteration.
    pub current_best: f64,
    /// Best reward before this iteration (`None` at the first).
    pub historical_best: Option<f64>,
    /// Product of the factors applied.
    pub factor: f64,
    /// The temperature before the update.
    pub previous: f64,
    /// The temperature after momentum and clipping (used by the next iteration).
    pub temperature: f64,
}

/// Algorithm 2: entropy-driven temperature adjustment. Serialisable, so a resumed search
/// continues with the same state.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TemperatureController {
    cfg: TemperatureConfig,
    t: f64,
    history: Vec<f64>,
    trace: Vec<TemperatureStep>,
}

impl TemperatureController {
    /// A controller at `cfg.initial`.
    pub fn new(cfg: TemperatureConfig) -> Self {
        let t = bound(cfg.initial, cfg.min, cfg.max);
        TemperatureController { cfg, t, history: Vec::new(), trace: Vec::new() }
    }

    /// The settings it runs with.
    pub fn config(&self) -> &TemperatureConfig {
        &self.cfg
    }

    /// The temperature for the next iteration.
    pub fn temperature(&self) -> f64 {
        self.t
    }

    /// Every update so far.
    pub fn trace(&self) -> &[TemperatureStep] {
        &self.trace
    }

    /// Updates from this iteration's candidate rewards `r` (empty: no change is recorded).
    pub fn update(&mut self, r: &[f64]) -> Option<&TemperatureStep> {
        let r: Vec<f64> = r.iter().copied().filter(|v| v.is_finite()).collect();
        if r.is_empty() {
            return None;
        }
        let c = &self.cfg;
        let entropy = kde_entropy(&r);
        let conf = confidence(&r);
        let mut factor = 1.0;
        if entropy < c.entropy_low {
            factor *= c.entropy_up;
        } else if entropy > c.entropy_high {
            factor *= c.entropy_down;
        }
        if conf > c.confidence_high {
            factor *= c.confidence_down;
        } else if conf < c.confidence_low {
            factor *= c.confidence_up;
        }
        let current_best = r.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        // With no history there is nothing to compare against (the appendix is silent).
        let historical_best =
            (!self.history.is_empty()).then(|| self.history.iter().copied().fold(f64::NEG_INFINITY, f64::max));
        if let Some(hb) = historical_best {
            // `drop_ratio × hb` for a positive best; normalised fitness below random play is
            // negative, and a drop is then the same distance below it.
            if current_best < hb - (1.0 - c.drop_ratio) * hb.abs() {
                factor *= c.drop_factor;
            } else if current_best >= hb {
                factor *= c.improve_factor;
            }
        }
        let previous = self.t;
        let target = previous * factor;
        self.t = bound(c.momentum * previous + (1.0 - c.momentum) * target, c.min, c.max);
        self.history.extend(&r);
        self.trace.push(TemperatureStep {
            entropy,
            confidence: conf,
            current_best,
            historical_best,
            factor,
            previous,
            temperature: self.t,
        });
        self.trace.last()
    }
}

/// How a stage's model is chosen (Algorithm 1).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Strategy {
    /// `models[i mod |models|]`.
    RoundRobin,
    /// 40% a random model, 60% `preferred[i mod |preferred|]` (the pool itself when empty).
    StageBased {
        /// Preferred models, in order.
        preferred: Vec<String>,
    },
    /// FinalScore with ε-exploration and a forced switch (the default).
    Performance,
}

/// Parameters of the performance-oriented strategy.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SelectorConfig {
    /// γ: weight of the historical score in FinalScore.
    pub gamma: f64,
    /// Exploration probability with a fresh model.
    pub epsilon_start: f64,
    /// Exploration probability cap.
    pub epsilon_max: f64,
    /// Added to ε for each further consecutive use of the same model.
    pub epsilon_step: f64,
    /// After this many consecutive iterations on one model, another is forced.
    pub force_switch_after: u32,
    /// Probability of a random pick in the stage-based strategy.
    pub stage_random: f64,
}

impl SelectorConfig {
    /// Checks the probabilities lie in [0, 1] (and are numbers); returns what is wrong, by key.
    pub fn validate(&self) -> Result<(), dycot_interface::InvalidSettings> {
        let bad: Vec<String> = [
            ("gamma", self.gamma),
            ("epsilon_start", self.epsilon_start),
            ("epsilon_max", self.epsilon_max),
            ("epsilon_step", self.epsilon_step),
            ("stage_random", self.stage_random),
        ]
        .iter()
        .filter(|(_, v)| !(0.0..=1.0).contains(v))
        .map(|(k, v)| format!("{k} must lie in [0, 1], got {v}"))
        .collect();
        dycot_interface::InvalidSettings::check(bad)
    }
}

impl Default for SelectorConfig {
    fn default() -> Self {
        SelectorConfig {
            gamma: 0.5,
            epsilon_start: 0.2,
            epsilon_max: 0.5,
            epsilon_step: 0.15,
            force_switch_after: 2,
            stage_random: 0.4,
        }
    }
}

/// Per-model record for one stage.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct ModelRecord {
    /// CurrentScores of past iterations (their mean is the HistoricalScore).
    pub scores: Vec<f64>,
    /// The last FinalScore.
    pub final_score: Option<f64>,
    /// Times chosen.
    pub uses: u32,
}

/// CurrentScore = (0.7·max + 0.3·mean) · (0.8 + 0.2·e^(−std)) of one iteration's (normalised)
/// rewards; population std.
pub fn current_score(rewards: &[f64]) -> f64 {
    let n = rewards.len() as f64;
    let max = rewards.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let mean = rewards.iter().sum::<f64>() / n;
    let std = (rewards.iter().map(|r| (r - mean) * (r - mean)).sum::<f64>() / n).sqrt();
    let base = 0.7 * max + 0.3 * mean;
    // base · (0.8 + 0.2·e^(−σ)) for base ≥ 0; below random play (negative normalised fitness)
    // the same share of |base| is taken off, so spread never raises a score.
    base - base.abs() * 0.2 * (1.0 - (-std).exp())
}

/// FinalScore = (1 − γ)·CurrentScore + γ·HistoricalScore, with HistoricalScore the mean of the
/// model's earlier CurrentScores (0 before any).
pub fn final_score(rewards: &[f64], earlier_scores: &[f64], gamma: f64) -> f64 {
    let hist =
        if earlier_scores.is_empty() { 0.0 } else { earlier_scores.iter().sum::<f64>() / earlier_scores.len() as f64 };
    (1.0 - gamma) * current_score(rewards) + gamma * hist
}

/// A stage was asked for a model and its pool is empty.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("no models configured for stage `{0}`")]
pub struct NoModels(pub Stage);

/// Why a model was chosen.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Choice {
    /// The stage.
    pub stage: Stage,
    /// Iteration.
    pub iteration: u32,
    /// The model.
    pub model: String,
    /// `round_robin`, `stage_random`, `stage_preferred`, `untried`, `best`, `explore`, `forced_switch`.
    pub reason: String,
    /// ε in force (performance strategy).
    pub epsilon: Option<f64>,
}

/// Algorithm 1: per-stage model selection. Serialisable: its random draws come from the seed
/// and the number of choices made so far, so a resumed search draws what a straight one would.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ModelSelector {
    pools: BTreeMap<Stage, Vec<String>>,
    strategy: Strategy,
    cfg: SelectorConfig,
    /// stage -> model -> record.
    records: BTreeMap<Stage, BTreeMap<String, ModelRecord>>,
    streak: BTreeMap<Stage, (String, u32)>,
    seed: u64,
    trace: Vec<Choice>,
}

impl ModelSelector {
    /// A selector over `pools` (stage → models) with `strategy`, seeded for reproducibility.
    pub fn new(pools: BTreeMap<Stage, Vec<String>>, strategy: Strategy, cfg: SelectorConfig, seed: u64) -> Self {
        ModelSelector {
            pools,
            strategy,
            cfg,
            records: BTreeMap::new(),
            streak: BTreeMap::new(),
            seed,
            trace: Vec::new(),
        }
    }

    /// Every choice so far.
    pub fn trace(&self) -> &[Choice] {
        &self.trace
    }

    /// The record of `model` in `stage`.
    pub fn record(&self, stage: Stage, model: &str) -> Option<&ModelRecord> {
        self.records.get(&stage).and_then(|m| m.get(model))
    }

    /// ε for a model used `k` consecutive times.
    pub fn epsilon(&self, k: u32) -> f64 {
        (self.cfg.epsilon_start + self.cfg.epsilon_step * f64::from(k.saturating_sub(1))).min(self.cfg.epsilon_max)
    }

    /// Picks the model for `stage` at `iteration`.
    pub fn select(&mut self, stage: Stage, iteration: u32) -> Result<String, NoModels> {
        let pool = self.pools.get(&stage).filter(|p| !p.is_empty()).ok_or(NoModels(stage))?.clone();
        let mut rng =
            ChaCha8Rng::seed_from_u64(self.seed ^ (self.trace.len() as u64 + 1).wrapping_mul(0x9e37_79b9_7f4a_7c15));
        let (model, reason, epsilon) = match &self.strategy {
            Strategy::RoundRobin => (pool[iteration as usize % pool.len()].clone(), "round_robin", None),
            Strategy::StageBased { preferred } => {
                if rng.random::<f64>() < self.cfg.stage_random {
                    (pool[rng.random_range(0..pool.len())].clone(), "stage_random", None)
                } else {
                    let list = if preferred.is_empty() { &pool } else { preferred };
                    (list[iteration as usize % list.len()].clone(), "stage_preferred", None)
                }
            }
            Strategy::Performance => self.performance_pick(stage, &pool, &mut rng),
        };
        let streak = self.streak.entry(stage).or_insert((model.clone(), 0));
        if streak.0 == model {
            streak.1 += 1;
        } else {
            *streak = (model.clone(), 1);
        }
        self.records.entry(stage).or_default().entry(model.clone()).or_default().uses += 1;
        self.trace.push(Choice { stage, iteration, model: model.clone(), reason: reason.into(), epsilon });
        Ok(model)
    }

    fn performance_pick(
        &self,
        stage: Stage,
        pool: &[String],
        rng: &mut ChaCha8Rng,
    ) -> (String, &'static str, Option<f64>) {
        let score = |m: &String| self.record(stage, m).and_then(|r| r.final_score);
        // Every model is tried once before scores decide.
        if let Some(m) = pool.iter().find(|m| score(m).is_none()) {
            return (m.clone(), "untried", None);
        }
        let mut ranked: Vec<&String> = pool.iter().collect();
        ranked.sort_by(|a, b| score(b).partial_cmp(&score(a)).unwrap_or(std::cmp::Ordering::Equal));
        let (last, k) = self.streak.get(&stage).cloned().unwrap_or_default();
        let eps = self.epsilon(if ranked[0] == &last { k + 1 } else { 1 });
        if pool.len() > 1 && ranked[0] == &last && k >= self.cfg.force_switch_after {
            return (ranked[1].clone(), "forced_switch", Some(eps));
        }
        if pool.len() > 1 && rng.random::<f64>() < eps {
            // Eq. 12: a random model other than the current one (the best-ranked before any).
            let current = if last.is_empty() { ranked[0] } else { &last };
            let others: Vec<&String> = pool.iter().filter(|m| *m != current).collect();
            if !others.is_empty() {
                return (others[rng.random_range(0..others.len())].clone(), "explore", Some(eps));
            }
        }
        (ranked[0].clone(), "best", Some(eps))
    }

    /// Records the (normalised) rewards that `model` produced in `stage` this iteration.
    pub fn report(&mut self, stage: Stage, model: &str, rewards: &[f64]) {
        let rewards: Vec<f64> = rewards.iter().copied().filter(|r| r.is_finite()).collect();
        if rewards.is_empty() {
            return;
        }
        let gamma = self.cfg.gamma;
        let rec = self.records.entry(stage).or_default().entry(model.to_string()).or_default();
        rec.final_score = Some(final_score(&rewards, &rec.scores, gamma));
        rec.scores.push(current_score(&rewards));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-9
    }

    #[test]
    fn entropy_is_zero_when_concentrated_and_high_when_spread() {
        assert_eq!(kde_entropy(&[1.0, 1.0, 1.0]), 0.0);
        assert_eq!(kde_entropy(&[2.0]), 0.0);
        assert!(kde_entropy(&[0.5, 0.5 + 1e-9]).is_sign_positive(), "printed as 0.000, not -0.000");
        let spread = kde_entropy(&[0.0, 0.14, 0.29, 0.43, 0.57, 0.71, 0.86, 1.0]);
        let narrow = kde_entropy(&[0.49, 0.5, 0.51, 0.5]);
        assert!(spread > 0.5 && spread <= 1.0, "{spread}");
        assert!(narrow < 0.3, "{narrow}");
        assert!(confidence(&[1.0, 1.0]).is_infinite());
        assert!(close(confidence(&[1.0, 3.0]), 2.0));
    }

    #[test]
    fn temperature_follows_algorithm_2_by_hand() {
        let mut t = TemperatureController::new(TemperatureConfig::default());
        // Iteration 1: identical rewards -> entropy 0 (x1.1), infinite confidence (x0.95), no history.
        let s = t.update(&[1.0, 1.0, 1.0, 1.0]).unwrap().clone();
        assert!(close(s.factor, 1.1 * 0.95));
        assert!(close(s.temperature, 0.9 * 0.7 + 0.1 * 0.7 * 1.045), "{}", s.temperature);
        // Iteration 2: best 0.5 < 0.8 x 1.0 -> x2; spread values, mean 0.35 std ~0.15 -> confidence > 0.8 (x0.95).
        let before = t.temperature();
        let s = t.update(&[0.2, 0.5, 0.35]).unwrap().clone();
        assert_eq!(s.historical_best, Some(1.0));
        let entropy_factor = if s.entropy < 0.3 {
            1.1
        } else if s.entropy > 0.5 {
            0.9
        } else {
            1.0
        };
        assert!(close(s.factor, entropy_factor * 0.95 * 2.0), "{s:?}");
        assert!(close(s.temperature, (0.9 * before + 0.1 * before * s.factor).clamp(0.1, 1.0)));
        // Iteration 3: a new best (>= historical) -> x0.5.
        let s = t.update(&[1.2, 1.2]).unwrap().clone();
        assert!(close(s.factor, 1.1 * 0.95 * 0.5));
        // Bounds: pushing up from 1.0 stays at 1.0, down from 0.1 stays at 0.1.
        let mut hot = TemperatureController::new(TemperatureConfig { initial: 1.0, ..TemperatureConfig::default() });
        hot.update(&[1.0]);
        hot.update(&[0.1, 0.1, 0.1]);
        assert!(hot.temperature() <= 1.0);
        let mut cold = TemperatureController::new(TemperatureConfig { initial: 0.1, ..TemperatureConfig::default() });
        cold.update(&[1.0, 2.0]);
        cold.update(&[5.0, 5.0]);
        assert!(cold.temperature() >= 0.1);
        assert_eq!(t.trace().len(), 3);
        assert!(t.update(&[f64::NAN]).is_none());
    }

    #[test]
    fn bad_temperature_bounds_are_explained_not_a_panic() {
        let bad = |f: fn(&mut TemperatureConfig)| {
            let mut c = TemperatureConfig::default();
            f(&mut c);
            c
        };
        assert_eq!(TemperatureConfig::default().validate(), Ok(()));
        let inverted = bad(|c| (c.min, c.max) = (1.0, 0.1));
        let e = inverted.validate().unwrap_err().to_string();
        assert!(e.contains("min <= max") && e.contains("min 1") && e.contains("max 0.1"), "{e}");
        for (c, key) in [
            (bad(|c| c.max = f64::NAN), "max"),
            (bad(|c| c.min = f64::NEG_INFINITY), "min"),
            (bad(|c| c.initial = f64::INFINITY), "initial"),
            (bad(|c| c.momentum = f64::NAN), "momentum"),
            (bad(|c| c.momentum = 1.5), "momentum"),
            (bad(|c| c.drop_factor = -2.0), "drop_factor"),
            (bad(|c| c.min = -0.5), "min"),
        ] {
            let e = c.validate().unwrap_err().to_string();
            assert!(e.contains(key), "{key}: {e}");
        }
        // A controller restored with such settings (a hand-edited state.json) keeps running.
        for c in [inverted, bad(|c| c.max = f64::NAN), bad(|c| c.min = f64::NAN)] {
            let mut t = TemperatureController::new(c);
            t.update(&[0.2, 0.5]);
            t.update(&[0.1]);
        }
        let sel = SelectorConfig { epsilon_start: f64::NAN, gamma: 2.0, ..SelectorConfig::default() };
        let e = sel.validate().unwrap_err().to_string();
        assert!(e.contains("epsilon_start") && e.contains("gamma"), "{e}");
        assert_eq!(SelectorConfig::default().validate(), Ok(()));
    }

    #[test]
    fn final_score_matches_the_formula_by_hand() {
        // max 1, mean 0.75, std 0.25: (0.7 + 0.225) * (0.8 + 0.2 e^-0.25) = 0.884086...
        let cs = current_score(&[0.5, 1.0]);
        assert!((cs - 0.925 * (0.8 + 0.2 * (-0.25f64).exp())).abs() < 1e-12);
        assert!((final_score(&[0.5, 1.0], &[], 0.5) - 0.5 * cs).abs() < 1e-12);
        assert!((final_score(&[0.5, 1.0], &[0.2, 0.4], 0.5) - (0.5 * cs + 0.5 * 0.3)).abs() < 1e-12);
    }

    #[test]
    fn below_random_play_spread_never_helps_and_a_drop_is_still_a_drop() {
        // Unclamped normalised fitness is negative below random play: more spread, lower score.
        let (tight, spread) = (current_score(&[-0.5, -0.5]), current_score(&[-0.9, -0.1]));
        assert!((tight + 0.5).abs() < 1e-12 && spread < current_score(&[-0.22, -0.22]), "{tight} {spread}");
        // Historical best -0.2: -0.5 is a drop (x2), -0.21 is not, 0.0 improves (x0.5).
        let step = |now: &[f64]| {
            let mut t = TemperatureController::new(TemperatureConfig::default());
            t.update(&[-0.2, -0.2]);
            let s = t.update(now).unwrap();
            s.factor / (1.1 * 0.95)
        };
        assert!(close(step(&[-0.5, -0.5]), 2.0));
        assert!(close(step(&[-0.21, -0.21]), 1.0));
        assert!(close(step(&[0.0, 0.0]), 0.5));
        // C_k without spread is infinite, recorded as JSON null and read back.
        let mut t = TemperatureController::new(TemperatureConfig::default());
        let json = serde_json::to_string(t.update(&[0.3, 0.3]).unwrap()).unwrap();
        assert!(json.contains("\"confidence\":null"), "{json}");
        let back: TemperatureStep = serde_json::from_str(&json).unwrap();
        assert!(back.confidence.is_infinite() && show_confidence(back.confidence).starts_with('∞'));
    }

    fn pools() -> BTreeMap<Stage, Vec<String>> {
        BTreeMap::from([(Stage::Code, vec!["a".to_string(), "b".to_string(), "c".to_string()])])
    }

    #[test]
    fn round_robin_and_stage_based_follow_their_rules() {
        let mut rr = ModelSelector::new(pools(), Strategy::RoundRobin, SelectorConfig::default(), 0);
        let picks: Vec<String> = (0..5).map(|i| rr.select(Stage::Code, i).unwrap()).collect();
        assert_eq!(picks, ["a", "b", "c", "a", "b"]);
        assert!(rr.select(Stage::Think, 0).is_err());
        let mut sb = ModelSelector::new(
            pools(),
            Strategy::StageBased { preferred: vec!["c".into()] },
            SelectorConfig::default(),
            1,
        );
        let picks: Vec<String> = (0..400).map(|i| sb.select(Stage::Code, i).unwrap()).collect();
        let random_share = sb.trace().iter().filter(|c| c.reason == "stage_random").count() as f64 / 400.0;
        assert!((random_share - 0.4).abs() < 0.07, "{random_share}");
        assert!(sb.trace().iter().filter(|c| c.reason == "stage_preferred").all(|c| c.model == "c"));
        assert!(picks.iter().any(|m| m == "a"));
    }

    #[test]
    fn performance_strategy_tries_all_then_exploits_explores_and_switches() {
        let cfg =
            SelectorConfig { epsilon_start: 0.0, epsilon_step: 0.0, epsilon_max: 0.0, ..SelectorConfig::default() };
        let mut s = ModelSelector::new(pools(), Strategy::Performance, cfg, 0);
        let quality = std::collections::HashMap::from([("a", 0.2), ("b", 0.9), ("c", 0.5)]);
        let mut picks = Vec::new();
        for i in 0..7 {
            let m = s.select(Stage::Code, i).unwrap();
            s.report(Stage::Code, &m, &[quality[m.as_str()], quality[m.as_str()] - 0.1]);
            picks.push(m);
        }
        assert_eq!(picks, ["a", "b", "c", "b", "b", "c", "b"]);
        let reasons: Vec<&str> = s.trace().iter().map(|c| c.reason.as_str()).collect();
        // b is best; after two consecutive iterations on it, the runner-up c is forced once.
        assert_eq!(reasons, ["untried", "untried", "untried", "best", "best", "forced_switch", "best"]);
        // ε rises with repeated use and is capped.
        let s = ModelSelector::new(pools(), Strategy::Performance, SelectorConfig::default(), 0);
        assert_eq!([s.epsilon(1), s.epsilon(2), s.epsilon(3), s.epsilon(9)], [0.2, 0.35, 0.5, 0.5]);
    }

    #[test]
    fn exploration_never_picks_the_current_model_and_can_pick_the_best() {
        let cfg = SelectorConfig {
            epsilon_start: 1.0,
            epsilon_step: 0.0,
            epsilon_max: 1.0,
            force_switch_after: 99,
            ..SelectorConfig::default()
        };
        let mut s = ModelSelector::new(pools(), Strategy::Performance, cfg, 3);
        let quality = std::collections::HashMap::from([("a", 0.2), ("b", 0.9), ("c", 0.5)]);
        let mut previous = String::new();
        let mut picked_best_by_exploring = false;
        for i in 0..40 {
            let m = s.select(Stage::Code, i).unwrap();
            s.report(Stage::Code, &m, &[quality[m.as_str()]]);
            if s.trace().last().unwrap().reason == "explore" {
                assert_ne!(m, previous, "iteration {i}: Eq. 12 excludes the current model");
                picked_best_by_exploring |= m == "b";
            }
            previous = m;
        }
        assert!(picked_best_by_exploring, "away from a worse current model, the best is among the others");
    }

    #[test]
    fn a_restored_selector_and_controller_continue_exactly() {
        let mut a = ModelSelector::new(pools(), Strategy::Performance, SelectorConfig::default(), 9);
        let mut t = TemperatureController::new(TemperatureConfig::default());
        for i in 0..4 {
            let m = a.select(Stage::Code, i).unwrap();
            a.report(Stage::Code, &m, &[0.1 * f64::from(i), 0.3]);
            t.update(&[0.1 * f64::from(i), 0.3]);
        }
        let mut b: ModelSelector = serde_json::from_str(&serde_json::to_string(&a).unwrap()).unwrap();
        let mut u: TemperatureController = serde_json::from_str(&serde_json::to_string(&t).unwrap()).unwrap();
        for i in 4..30 {
            let (ma, mb) = (a.select(Stage::Code, i).unwrap(), b.select(Stage::Code, i).unwrap());
            assert_eq!(ma, mb, "iteration {i}");
            a.report(Stage::Code, &ma, &[0.5]);
            b.report(Stage::Code, &mb, &[0.5]);
            assert_eq!(t.update(&[0.4, 0.6]).cloned(), u.update(&[0.4, 0.6]).cloned());
        }
        assert!(a.trace().iter().any(|c| c.reason == "explore"), "exploration happens with the default epsilon");
    }
}
