//! The paper's published values (`experiments/paper_values.toml`, built into the binary),
//! which every table of the report stands beside.

use serde::Deserialize;

/// The transcription's text.
pub const PAPER_VALUES: &str = include_str!("../../experiments/paper_values.toml");

/// Where the values come from and what produced them.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Source {
    /// The tables transcribed.
    pub paper: String,
    /// The models of the paper's runs.
    pub models: String,
    /// Their training budget.
    pub budget: String,
}

/// A Table 1 row.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Table1 {
    /// Env id.
    pub env: String,
    /// Method (`dycot`, `eureka`, `human`).
    pub method: String,
    /// Steps to the success threshold.
    pub sample_efficiency: f64,
    /// Success rate, percent (none for the human baseline).
    pub success_rate: Option<f64>,
    /// Late-stage gain.
    pub late_gain: f64,
    /// What is odd about the printed value.
    pub note: Option<String>,
}

/// A Table 2 or Table 3 row: statistics over all trained candidates of one setting.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Spread {
    /// The temperature, the model, or `dynamic`.
    pub setting: String,
    /// Average fitness.
    pub avg: f64,
    /// Maximum fitness.
    pub max: f64,
    /// Minimum fitness (Table 2 only).
    pub min: Option<f64>,
    /// Standard deviation.
    pub std: f64,
    /// avg / std.
    pub efficiency: f64,
    /// What is odd about the printed values.
    pub note: Option<String>,
}

/// One sub-reward of a Table 4 row.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Component {
    /// Its formula as printed.
    pub formula: String,
    /// Its weight.
    pub weight: f64,
    /// Its contribution, percent.
    pub contribution: f64,
}

/// A Table 4 row: one iteration's reward decomposition.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Table4 {
    /// The paper's iteration (from 1).
    pub iteration: u32,
    /// The model that wrote it.
    pub model: String,
    /// Its sub-rewards.
    pub components: Vec<Component>,
}

/// A Table 5 row.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Table5 {
    /// The paper's iteration (from 1).
    pub iteration: u32,
    /// The selected model.
    pub model: String,
    /// T_k.
    pub temperature: f64,
    /// H_k.
    pub entropy: f64,
    /// C_k.
    pub confidence: f64,
    /// Best reward (fitness).
    pub best: f64,
}

/// An Appendix D row.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SignalSeparation {
    /// Env id.
    pub env: String,
    /// Within-iteration entropy, mean.
    pub h_noise: f64,
    /// Its spread.
    pub h_noise_sd: f64,
    /// Whole-run entropy, mean.
    pub h_total: f64,
    /// Its spread.
    pub h_total_sd: f64,
    /// σ²_inter / σ²_intra.
    pub ratio: f64,
}

/// Everything transcribed.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PaperValues {
    /// Provenance.
    pub source: Source,
    /// Table 1.
    pub table1: Vec<Table1>,
    /// Table 2.
    pub table2: Vec<Spread>,
    /// Table 3.
    pub table3: Vec<Spread>,
    /// Table 4.
    pub table4: Vec<Table4>,
    /// Table 5.
    pub table5: Vec<Table5>,
    /// Appendix D.
    pub appendix_d: Vec<SignalSeparation>,
}

impl PaperValues {
    /// The built-in transcription.
    pub fn builtin() -> Self {
        toml::from_str(PAPER_VALUES).expect("experiments/paper_values.toml parses (checked by a test)")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_transcription_parses_and_names_known_envs() {
        let p = PaperValues::builtin();
        assert_eq!(p.table1.len(), 12);
        assert_eq!(p.table2.len(), 12);
        assert_eq!(p.table3.len(), 9);
        assert_eq!((p.table4.len(), p.table5.len(), p.appendix_d.len()), (3, 4, 4));
        for env in p.table1.iter().map(|r| &r.env).chain(p.appendix_d.iter().map(|r| &r.env)) {
            assert!(dycot_envs::descriptor(env).is_some(), "{env}");
        }
        // Spot checks against the paper's text.
        assert_eq!(p.table2.last().unwrap().efficiency, 5.30);
        assert_eq!(p.appendix_d[1].ratio, 95.62);
    }
}
