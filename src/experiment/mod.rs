//! The paper's evaluation as one grid of ordinary runs: envs × methods × seeds, plus the
//! ablations (the fixed-temperature sweep and each fixed model, on the ablation envs), each
//! cell a run directory `dycot run` would write. [`runner`] runs the cells, resumable cell by
//! cell; [`report`] turns the finished cells into the paper's tables and figure, each next to
//! the paper's published values ([`paper`]).
//!
//! A grid file is TOML: `[grid]` names the axes ([`Axes`]), `[run]` is a `run.toml` applied to
//! every cell (the grid sets each cell's env, method, seed and ablation setting).

pub mod paper;
pub mod report;
mod report_html;
pub mod runner;
mod stats;

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::run::{Method, RunConfig};

/// Most cells one grid may hold.
pub const MAX_CELLS: usize = 4096;
/// Most cells run at once.
pub const MAX_PARALLEL: usize = 256;

/// Why a grid cannot be read or run, or a report not written.
#[derive(Debug, thiserror::Error)]
pub enum ExperimentError {
    /// The grid file is unusable; says what and where.
    #[error("{0}")]
    Grid(String),
    /// The output directory cannot receive the experiment, or a file in it is unusable.
    #[error("{0}")]
    Directory(String),
    /// A cell's settings differ from those it was started with.
    #[error("cell {cell}: the grid now gives it other settings than {config} records; run the changed grid into another --out, or delete that cell's config and run directory to redo it")]
    Changed {
        /// The cell's id.
        cell: String,
        /// The recorded config file.
        config: String,
    },
    /// Writing a file failed.
    #[error("{what}: {error}")]
    Io {
        /// What was being written, with its path.
        what: String,
        /// The operating system's reason.
        error: std::io::Error,
    },
}

/// The axes of a grid (`[grid]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Axes {
    /// Envs of the main comparison (Table 1, Figure 5, Appendix D).
    pub envs: Vec<String>,
    /// Methods of the main comparison.
    pub methods: Vec<Method>,
    /// Seeds: every cell runs once per seed.
    pub seeds: Vec<u64>,
    /// The fixed-temperature sweep (Table 2): one `dycot` cell per temperature, env and seed,
    /// on `ablation_envs`.
    pub temperatures: Vec<f64>,
    /// Fixed models (Table 3): one `dycot` cell per model, env and seed, on `ablation_envs`.
    pub models: Vec<String>,
    /// Envs of the ablations (the paper's: `bipedal_walker`); default: `envs`.
    pub ablation_envs: Option<Vec<String>>,
    /// Cells run at once (default: the machine's cores).
    pub parallel: Option<usize>,
}

impl Default for Axes {
    fn default() -> Self {
        Axes {
            envs: Vec::new(),
            methods: vec![Method::Dycot],
            seeds: vec![0],
            temperatures: Vec::new(),
            models: Vec::new(),
            ablation_envs: None,
            parallel: None,
        }
    }
}

/// What a cell varies beyond env, method and seed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Ablation {
    /// The main comparison.
    None,
    /// `dycot` with the temperature controller off at this temperature.
    Temperature(f64),
    /// `dycot` with model selection off: every stage uses this model.
    Model(String),
}

/// One run of the grid.
#[derive(Debug, Clone, PartialEq)]
pub struct Cell {
    /// Its id, also its directory's name (`cartpole-dycot-s0`, `cartpole-dycot-t0.40-s1`, …).
    pub id: String,
    /// What it varies.
    pub ablation: Ablation,
    /// Its run config.
    pub config: RunConfig,
}

/// A grid file, read and checked.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Grid {
    /// The axes.
    pub grid: Axes,
    /// The run config every cell starts from.
    #[serde(default)]
    pub run: RunConfig,
}

impl Grid {
    /// Reads a grid file a person named.
    pub fn load(path: &Path) -> Result<Self, ExperimentError> {
        let g: Grid = dycot_interface::untrusted::read_toml(path, dycot_interface::untrusted::MAX_CONFIG_BYTES)
            .map_err(|e| ExperimentError::Grid(format!("{}: {e}", path.display())))?;
        g.cells().map_err(|e| ExperimentError::Grid(format!("{}: {e}", path.display())))?;
        Ok(g)
    }

    /// Reads a grid from TOML text.
    pub fn from_toml(text: &str) -> Result<Self, ExperimentError> {
        let g: Grid =
            dycot_interface::untrusted::toml("grid", text).map_err(|e| ExperimentError::Grid(e.to_string()))?;
        g.cells()?;
        Ok(g)
    }

    /// Cells run at once: `parallel`, or the machine's cores.
    pub fn parallel(&self) -> usize {
        self.grid.parallel.unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get())).max(1)
    }

    /// Every cell, main comparison first, each with its checked config.
    pub fn cells(&self) -> Result<Vec<Cell>, ExperimentError> {
        let bad = |m: String| ExperimentError::Grid(m);
        let a = &self.grid;
        if a.envs.is_empty() || a.methods.is_empty() || a.seeds.is_empty() {
            return Err(bad("[grid] needs at least one of each of envs, methods and seeds".into()));
        }
        if a.parallel.is_some_and(|p| p == 0 || p > MAX_PARALLEL) {
            return Err(bad(format!("[grid] parallel must lie in [1, {MAX_PARALLEL}]")));
        }
        // The size first, from the axes' lengths, before anything is built from them.
        let abl = a.ablation_envs.as_ref().map_or(a.envs.len(), Vec::len);
        let count = a
            .envs
            .len()
            .checked_mul(a.methods.len())
            .zip(abl.checked_mul(a.temperatures.len() + a.models.len()))
            .and_then(|(m, x)| m.checked_add(x))
            .and_then(|k| k.checked_mul(a.seeds.len()));
        if count.is_none_or(|c| c > MAX_CELLS) {
            return Err(bad(format!("the grid has more than {MAX_CELLS} cells")));
        }
        let canonical = |e: &String| {
            dycot_envs::descriptor(e).map(|d| d.id.clone()).ok_or_else(|| {
                bad(format!(
                    "[grid] unknown env `{}` (known: {})",
                    dycot_envs::shown_id(e),
                    dycot_envs::ids().join(", ")
                ))
            })
        };
        let envs = a.envs.iter().map(canonical).collect::<Result<Vec<_>, _>>()?;
        let ablation_envs = match &a.ablation_envs {
            Some(v) => v.iter().map(canonical).collect::<Result<Vec<_>, _>>()?,
            None => envs.clone(),
        };
        if let Some(t) = a.temperatures.iter().find(|t| !(0.0..=2.0).contains(*t)) {
            return Err(bad(format!("[grid] temperatures must lie in [0, 2], got {t}")));
        }
        // -0.0 is 0.0 (one cell, one row).
        let temperatures: Vec<f64> = a.temperatures.iter().map(|t| t + 0.0).collect();
        if let Some(m) = a.models.iter().find(|m| m.is_empty() || m.len() > 200 || m.chars().any(char::is_control)) {
            return Err(bad(format!(
                "[grid] models must be names of 1 to 200 characters without control characters, got {:?}",
                dycot_interface::text::escape_controls(m, false)
            )));
        }
        let main = envs.iter().flat_map(|e| a.methods.iter().map(move |m| (e, *m, Ablation::None)));
        let temps = ablation_envs
            .iter()
            .flat_map(|e| temperatures.iter().map(move |t| (e, Method::Dycot, Ablation::Temperature(*t))));
        let models = ablation_envs
            .iter()
            .flat_map(|e| a.models.iter().map(move |m| (e, Method::Dycot, Ablation::Model(m.clone()))));
        let kinds: Vec<_> = main.chain(temps).chain(models).collect();
        let mut cells = Vec::new();
        let mut seen = std::collections::BTreeSet::new();
        for (env, method, ablation) in kinds {
            for &seed in &a.seeds {
                let mut config = self.run.clone();
                config.env = env.clone();
                config.search.method = method;
                config.search.seed = seed;
                if matches!(method, Method::ZeroShot | Method::Human) {
                    // What the run records for a one-iteration baseline.
                    config.search.iterations = 1;
                }
                let tag = match &ablation {
                    Ablation::None => String::new(),
                    Ablation::Temperature(t) => {
                        config.search.fixed_temperature = Some(*t);
                        format!("-t{}", temperature_key(*t))
                    }
                    Ablation::Model(m) => {
                        config.search.fixed_model = Some(m.clone());
                        format!("-m{}", file_safe(m))
                    }
                };
                let id = format!("{env}-{}{tag}-s{seed}", method.as_str());
                if !seen.insert(id.clone()) {
                    return Err(bad(format!("two cells would both be `{id}` (a value repeated on an axis?)")));
                }
                config.validate().map_err(|e| bad(format!("cell {id}: {e}")))?;
                cells.push(Cell { id, ablation: ablation.clone(), config });
            }
        }
        Ok(cells)
    }
}

/// A temperature as cell ids and Table 2 show it (two decimals; two temperatures that agree
/// to two decimals are one cell).
pub fn temperature_key(t: f64) -> String {
    format!("{:.2}", t + 0.0)
}

/// `name` with every character but ASCII letters, digits, `.` and `-` as `_` (at most 48).
fn file_safe(name: &str) -> String {
    name.chars().take(48).map(|c| if c.is_ascii_alphanumeric() || c == '.' || c == '-' { c } else { '_' }).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cells_cover_the_axes_and_the_ablations() {
        let g = Grid::from_toml(
            "[grid]\nenvs = [\"CartPole-v1\", \"spacemining\"]\nmethods = [\"dycot\", \"zero-shot\"]\nseeds = [0, 1]\ntemperatures = [0.0, 0.4]\nmodels = [\"qwen2.5:7b\"]\nablation_envs = [\"cartpole\"]\n[run.search]\niterations = 1\n",
        )
        .unwrap();
        let cells = g.cells().unwrap();
        assert_eq!(cells.len(), 2 * 2 * 2 + 2 * 2 + 2);
        let ids: Vec<&str> = cells.iter().map(|c| c.id.as_str()).collect();
        assert_eq!(&ids[..2], ["cartpole-dycot-s0", "cartpole-dycot-s1"]);
        assert!(ids.contains(&"spacemining-zero_shot-s1"));
        assert!(ids.contains(&"cartpole-dycot-t0.00-s0"));
        assert!(ids.contains(&"cartpole-dycot-mqwen2.5_7b-s1"));
        let t = cells.iter().find(|c| c.id == "cartpole-dycot-t0.40-s1").unwrap();
        assert_eq!(t.config.search.fixed_temperature, Some(0.4));
        assert_eq!((t.config.search.seed, t.config.search.iterations), (1, 1));
        let m = cells.iter().find(|c| c.id == "cartpole-dycot-mqwen2.5_7b-s0").unwrap();
        assert_eq!(m.config.search.fixed_model.as_deref(), Some("qwen2.5:7b"));
    }

    #[test]
    fn bad_grids_are_explained() {
        for (text, needle) in [
            ("[grid]\nmethods = [\"dycot\"]\n", "at least one"),
            ("[grid]\nenvs = [\"pong\"]\n", "unknown env"),
            ("[grid]\nenvs = [\"cartpole\"]\ntemperatures = [3.0]\n", "[0, 2]"),
            ("[grid]\nenvs = [\"cartpole\"]\nseeds = [1, 1]\n", "repeated"),
            ("[grid]\nenvs = [\"cartpole\"]\nparallel = 0\n", "parallel"),
            ("[grid]\nenvs = [\"cartpole\"]\nsedes = [1]\n", "sedes"),
            ("[grid]\nenvs = [\"cartpole\"]\n[run.search]\ncandidates = 0\n", "cell cartpole-dycot-s0"),
        ] {
            let e = Grid::from_toml(text).unwrap_err().to_string();
            assert!(e.contains(needle), "{text}: {e}");
        }
        // Repeated values cannot make the axes' product huge before the count is checked.
        let wide = format!(
            "[grid]\nenvs = [{}]\nmethods = [{}]\n",
            vec!["\"ant\""; 50_000].join(","),
            vec!["\"dycot\""; 50_000].join(",")
        );
        assert!(Grid::from_toml(&wide).unwrap_err().to_string().contains("4096"));
        assert!(Grid::from_toml("[grid]\nenvs = [\"cartpole\"]\nparallel = 100000\n").is_err());
        let g = Grid::from_toml("[grid]\nenvs = [\"cartpole\"]\ntemperatures = [-0.0, 0.0]\n");
        assert!(g.unwrap_err().to_string().contains("repeated"), "-0.0 and 0.0 are one cell");
        let many = format!(
            "[grid]\nenvs = [\"cartpole\"]\nseeds = [{}]\n",
            (0..5000).map(|s| s.to_string()).collect::<Vec<_>>().join(",")
        );
        assert!(Grid::from_toml(&many).unwrap_err().to_string().contains("4096"));
    }
}
