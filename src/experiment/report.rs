//! `dycot experiment report DIR`: the paper's tables and Figure 5 from a grid's finished
//! cells, each table beside the paper's published values, written as one HTML page
//! (`DIR/report/index.html`) and a CSV and a Markdown file per table.
//!
//! The cells' run directories are hostile input like any run directory: they are read through
//! the bounded loaders, and everything shown from them is escaped.

use std::path::Path;

use super::paper::PaperValues;
use super::stats::{self, Spread};
use super::{Ablation, Cell, ExperimentError, Grid};
use crate::report::CompareRow;
use crate::run::{Method, RunConfig, State};

/// A finished cell, loaded.
pub struct Finished {
    /// The cell.
    pub cell: Cell,
    /// Its run's config as recorded.
    pub config: RunConfig,
    /// Its run's state.
    pub state: State,
    /// Its `dycot compare` row.
    pub row: CompareRow,
}

/// One table: ours, and the paper's beside it.
#[derive(Debug, Clone, PartialEq)]
pub struct Table {
    /// File stem (`table1`, …).
    pub id: &'static str,
    /// Title.
    pub title: String,
    /// What our side ran (models, budget, cells).
    pub ours_note: String,
    /// Our columns.
    pub columns: Vec<String>,
    /// Our rows.
    pub rows: Vec<Vec<String>>,
    /// What the paper's side ran, and from where.
    pub paper_note: String,
    /// The paper's columns.
    pub paper_columns: Vec<String>,
    /// The paper's rows.
    pub paper_rows: Vec<Vec<String>>,
}

/// One env's panel of Figure 5: per method, every trained candidate's final fitness.
#[derive(Debug, Clone, PartialEq)]
pub struct Panel {
    /// Env id.
    pub env: String,
    /// (method, fitness values).
    pub groups: Vec<(String, Vec<f64>)>,
}

/// Everything the report shows.
pub struct Report {
    /// Tables 1 to 5 and Appendix D.
    pub tables: Vec<Table>,
    /// Figure 5: per env, the final fitness of dycot's and zero-shot's trained candidates.
    pub figure5: Vec<Panel>,
    /// Cells not finished (not in the tables).
    pub missing: Vec<String>,
}

/// Loads the grid recorded in `dir` and its finished cells.
pub fn load(dir: &Path) -> Result<(Grid, Vec<Finished>, Vec<String>), ExperimentError> {
    let grid_text = dycot_interface::files::read_in(dir, "grid.toml", dycot_interface::untrusted::MAX_CONFIG_BYTES)
        .map_err(|e| {
            ExperimentError::Directory(format!(
                "{}: {e} (is it a directory `dycot experiment run` wrote?)",
                dir.join("grid.toml").display()
            ))
        })?;
    let text = String::from_utf8(grid_text)
        .map_err(|_| ExperimentError::Directory(format!("{} is not UTF-8", dir.join("grid.toml").display())))?;
    let grid = Grid::from_toml(&text)
        .map_err(|e| ExperimentError::Directory(format!("{}: {e}", dir.join("grid.toml").display())))?;
    let mut done = Vec::new();
    let mut missing = Vec::new();
    let mut budget = MAX_STATE_BYTES;
    for cell in grid.cells()? {
        match load_cell(dir, &cell, &mut budget) {
            Ok((config, state, row)) => done.push(Finished { cell, config, state, row }),
            Err(why) => missing.push(format!("{} ({why})", cell.id)),
        }
    }
    Ok((grid, done, missing))
}

/// Most bytes of cells' `state.json` one report reads, all cells together.
pub const MAX_STATE_BYTES: u64 = 512 << 20;

/// A finished cell's config, state and comparison row, or why it is left out: its directory
/// must be a real directory (no link) below a real `cells/`, its recorded settings the grid's,
/// and its state within what is left of the report's budget.
fn load_cell(dir: &Path, cell: &Cell, budget: &mut u64) -> Result<(RunConfig, State, CompareRow), String> {
    let cdir = super::runner::cell_dir(dir, cell);
    for d in [dir.join("cells"), cdir.clone()] {
        match std::fs::symlink_metadata(&d) {
            Ok(m) if m.is_dir() => {}
            Ok(_) => return Err("not a directory of the experiment (a link or a file stands there)".into()),
            Err(_) => return Err("not started".into()),
        }
    }
    let size = std::fs::symlink_metadata(cdir.join("state.json")).map_err(|_| "no state yet".to_string())?.len();
    if size > *budget {
        return Err(format!("over the report's budget of {MAX_STATE_BYTES} bytes of run states"));
    }
    *budget -= size;
    let (config, state) = crate::report::load(&cdir).map_err(|_| "no usable state".to_string())?;
    if !state.finished {
        return Err("not finished".into());
    }
    if !same_cell(&config, &cell.config) {
        return Err("its config.toml is not the grid's cell".into());
    }
    let row = crate::report::compare_row(&cdir).map_err(|_| "no usable state".to_string())?;
    Ok((config, state, row))
}

/// Whether a run's recorded config is the cell's (what the tables group and compare by).
pub fn same_cell(recorded: &RunConfig, cell: &RunConfig) -> bool {
    let (r, c) = (&recorded.search, &cell.search);
    recorded.env == cell.env
        && (r.method, r.seed, r.iterations, r.candidates, r.train_steps)
            == (c.method, c.seed, c.iterations, c.candidates, c.train_steps)
        && r.fixed_temperature == c.fixed_temperature
        && r.fixed_model == c.fixed_model
        && recorded.ppo == cell.ppo
}

fn f(v: Option<f64>, digits: usize) -> String {
    v.filter(|x| x.is_finite()).map_or("–".into(), |x| format!("{x:.digits$}"))
}

/// `(mean, std)` as `m ± s` to 3 digits; `–` where there is none (no iteration of a run with
/// two trained candidates has a within-iteration entropy).
fn mean_sd((m, sd): (f64, f64)) -> String {
    if m.is_finite() {
        format!("{m:.3} ± {:.3}", if sd.is_finite() { sd } else { 0.0 })
    } else {
        "–".into()
    }
}

/// Mean ± std of the finite `values` (an iteration with nothing trained has no entropy).
fn pm(values: &[f64], digits: usize) -> String {
    let values: Vec<f64> = values.iter().copied().filter(|v| v.is_finite()).collect();
    let values = values.as_slice();
    match dycot_ppo::stats::mean_std(values) {
        Some((m, s)) if values.len() > 1 => format!("{m:.digits$} ± {s:.digits$}"),
        Some((m, _)) => format!("{m:.digits$}"),
        None => "–".into(),
    }
}

/// What our side of the comparison ran: backends, models and budget, from the cells' configs.
fn ours_note(cells: &[&Finished]) -> String {
    let mut backends = std::collections::BTreeSet::new();
    let mut budgets = std::collections::BTreeSet::new();
    for c in cells {
        let llm = &c.config.llm;
        let model = llm.model_path.as_ref().map_or_else(
            || {
                if llm.backend == dycot_llm::config::BackendKind::Embedded {
                    "SmolLM2-135M (embedded)".to_string()
                } else {
                    "its pools".into()
                }
            },
            |p| p.display().to_string(),
        );
        backends.insert(format!("{} ({model})", llm.backend.as_str()));
        let (s, ppo) = (&c.cell.config.search, &c.cell.config.ppo);
        let judged = match (ppo.keep_best, ppo.test_episodes) {
            (_, 0) => String::new(),
            (true, n) => format!(", the best checkpoint judged on {n} held-out episodes"),
            (false, n) => format!(", the last policy judged on {n} held-out episodes"),
        };
        budgets.insert(format!(
            "{} iterations × {} candidates, {} PPO steps each, evaluation every {} steps with {} episodes{judged}",
            s.iterations, s.candidates, s.train_steps, ppo.eval_freq, ppo.eval_episodes
        ));
    }
    let join = |s: std::collections::BTreeSet<String>| s.into_iter().collect::<Vec<_>>().join("; ");
    format!("{} cells; LLM: {}; budget: {}", cells.len(), join(backends), join(budgets))
}

/// The report of `done` (the finished cells of `grid`).
pub fn build(grid: &Grid, done: &[Finished], missing: Vec<String>) -> Report {
    let paper = PaperValues::builtin();
    let paper_note = format!("{}; {}; {}", paper.source.paper, paper.source.models, paper.source.budget);
    let main: Vec<&Finished> = done.iter().filter(|c| c.cell.ablation == Ablation::None).collect();
    let mut tables = vec![table1(grid, &main, &paper, &paper_note)];
    tables.push(spreads(done, &paper, &paper_note, true));
    tables.push(spreads(done, &paper, &paper_note, false));
    let best = main.iter().filter(|c| c.cell.config.search.method == Method::Dycot).max_by(|a, b| {
        a.row.final_fitness.unwrap_or(f64::NEG_INFINITY).total_cmp(&b.row.final_fitness.unwrap_or(f64::NEG_INFINITY))
    });
    let (t4, t5) = evolution(best.copied(), &paper, &paper_note);
    tables.extend([t4, t5, appendix_d(grid, &main, &paper, &paper_note)]);
    let figure5 = grid
        .grid
        .envs
        .iter()
        .filter_map(|e| dycot_envs::descriptor(e).map(|d| d.id.clone()))
        .map(|env| {
            let of = |m: Method| {
                stats::fitnesses(
                    main.iter()
                        .filter(|c| c.cell.config.env == env && c.cell.config.search.method == m)
                        .map(|c| &c.state),
                )
            };
            Panel {
                env: env.clone(),
                groups: vec![("dycot".to_string(), of(Method::Dycot)), ("zero-shot".to_string(), of(Method::ZeroShot))],
            }
        })
        .collect();
    Report { tables, figure5, missing }
}

fn table1(grid: &Grid, main: &[&Finished], paper: &PaperValues, paper_note: &str) -> Table {
    let mut rows = Vec::new();
    for env in grid.grid.envs.iter().filter_map(|e| dycot_envs::descriptor(e)) {
        for method in &grid.grid.methods {
            let cells: Vec<&&Finished> =
                main.iter().filter(|c| c.cell.config.env == env.id && c.cell.config.search.method == *method).collect();
            if cells.is_empty() {
                continue;
            }
            let finals: Vec<f64> = cells.iter().filter_map(|c| c.row.final_fitness).filter(|x| x.is_finite()).collect();
            let reached: Vec<f64> = cells.iter().filter_map(|c| c.row.steps_to_threshold).map(|s| s as f64).collect();
            let success: Vec<f64> = cells.iter().filter_map(|c| c.row.success_rate).map(|s| 100.0 * s).collect();
            let gains: Vec<f64> = cells.iter().filter_map(|c| c.row.late_stage_gain).collect();
            let solved = cells
                .iter()
                .filter(|c| c.row.final_fitness.is_some_and(|x| x >= env.success.fitness_threshold))
                .count();
            rows.push(vec![
                env.id.clone(),
                method.as_str().to_string(),
                cells.len().to_string(),
                pm(&finals, 1),
                format!("{solved}/{}", cells.len()),
                if reached.is_empty() {
                    "–".into()
                } else {
                    format!("{} ({}/{})", pm(&reached, 0), reached.len(), cells.len())
                },
                pm(&success, 0),
                pm(&gains, 1),
            ]);
        }
    }
    let paper_rows = paper
        .table1
        .iter()
        .map(|r| {
            vec![
                r.env.clone(),
                r.method.clone(),
                format!("{}{}", r.sample_efficiency, r.note.as_ref().map_or(String::new(), |n| format!(" ({n})"))),
                f(r.success_rate, 0),
                format!("{:+.1}", r.late_gain),
            ]
        })
        .collect();
    Table {
        id: "table1",
        title: "Table 1: per env and method, the best reward of each seed's run".into(),
        ours_note: format!(
            "{}. Final: the best reward's final fitness (its saved policy's held-out test where the budget names one), mean ± std over seeds; solved: seeds whose best reaches the env's success threshold; sample efficiency: steps to the threshold in the best reward's training, over the seeds that reached it; success rate: the best reward's, on the same episodes; late gain: final minus mid-training fitness.",
            ours_note(main)
        ),
        columns: ["env", "method", "seeds", "final fitness", "solved", "sample efficiency (steps)", "success rate (%)", "late gain"]
            .map(String::from)
            .to_vec(),
        rows,
        paper_note: paper_note.to_string(),
        paper_columns: ["env", "method", "sample efficiency (steps)", "success rate (%)", "late gain"].map(String::from).to_vec(),
        paper_rows,
    }
}

fn spread_row(setting: String, s: Option<Spread>) -> Vec<String> {
    match s {
        Some(s) => vec![
            setting,
            s.n.to_string(),
            format!("{:.2}", s.avg),
            format!("{:.2}", s.max),
            format!("{:.2}", s.min),
            format!("{:.2}", s.std),
            f(s.efficiency, 2),
        ],
        None => vec![setting, "0".into(), "–".into(), "–".into(), "–".into(), "–".into(), "–".into()],
    }
}

/// Table 2 (`temperature`) or Table 3: each fixed setting against dynamic, per ablation env.
fn spreads(done: &[Finished], paper: &PaperValues, paper_note: &str, temperature: bool) -> Table {
    let mut rows = Vec::new();
    let mut envs: Vec<&str> = done
        .iter()
        .filter(|c| {
            matches!((&c.cell.ablation, temperature), (Ablation::Temperature(_), true) | (Ablation::Model(_), false))
        })
        .map(|c| c.cell.config.env.as_str())
        .collect();
    envs.dedup();
    for env in envs {
        let mut settings: Vec<(String, Vec<&State>)> = Vec::new();
        for c in done.iter().filter(|c| c.cell.config.env == env) {
            let key = match (&c.cell.ablation, temperature) {
                (Ablation::Temperature(t), true) => super::temperature_key(*t),
                (Ablation::Model(m), false) => dycot_interface::text::escape_controls(m, false),
                (Ablation::None, _) if c.cell.config.search.method == Method::Dycot => "dynamic".into(),
                _ => continue,
            };
            match settings.iter_mut().find(|(k, _)| *k == key) {
                Some((_, v)) => v.push(&c.state),
                None => settings.push((key, vec![&c.state])),
            }
        }
        settings.sort_by_key(|(k, _)| (k == "dynamic", k.clone()));
        for (key, states) in settings {
            let mut row = spread_row(key, stats::spread(&stats::fitnesses(states)));
            row.insert(0, env.to_string());
            rows.push(row);
        }
    }
    let (id, title, source) = if temperature {
        ("table2", "Table 2: the fixed-temperature sweep against dynamic temperature", &paper.table2)
    } else {
        ("table3", "Table 3: each fixed model against dynamic model selection", &paper.table3)
    };
    let paper_rows = source
        .iter()
        .map(|r| {
            let mut row = vec![
                r.setting.clone(),
                format!("{:.2}", r.avg),
                format!("{:.2}", r.max),
                f(r.min, 2),
                format!("{:.2}", r.std),
                format!("{:.2}", r.efficiency),
            ];
            if let Some(n) = &r.note {
                row[0] = format!("{} ({n})", row[0]);
            }
            row
        })
        .collect();
    let cells: Vec<&Finished> = done
        .iter()
        .filter(|c| match (&c.cell.ablation, temperature) {
            (Ablation::Temperature(_), true) | (Ablation::Model(_), false) => true,
            (Ablation::None, _) => c.cell.config.search.method == Method::Dycot,
            _ => false,
        })
        .collect();
    Table {
        id,
        title: title.into(),
        ours_note: format!(
            "{}. Over every trained candidate of the setting's runs (all seeds); efficiency = avg / std as the paper defines it.",
            ours_note(&cells)
        ),
        columns: ["env", "setting", "N", "avg", "max", "min", "std", "efficiency"].map(String::from).to_vec(),
        rows,
        paper_note: format!("BipedalWalker; {paper_note}"),
        paper_columns: ["setting", "avg", "max", "min", "std", "efficiency"].map(String::from).to_vec(),
        paper_rows,
    }
}

/// Tables 4 and 5 of the best dycot run.
fn evolution(best: Option<&Finished>, paper: &PaperValues, paper_note: &str) -> (Table, Table) {
    let mut t4 = Vec::new();
    let mut t5 = Vec::new();
    let note = best.map_or("no finished dycot run".to_string(), |b| {
        format!("the best dycot run, {} (final fitness {}); {}", b.cell.id, f(b.row.final_fitness, 1), ours_note(&[b]))
    });
    if let Some(b) = best {
        for it in &b.state.iterations {
            let models: Vec<String> = it.models.iter().map(|(s, m)| format!("{}: {}", s.as_str(), m)).collect();
            let shown = |s: &str| dycot_interface::text::escape_controls(s, false);
            t5.push(vec![
                it.k.to_string(),
                shown(&models.join(", ")),
                format!("{:.4}", it.temperature),
                format!("{:.4}", it.entropy),
                crate::controllers::show_confidence(it.confidence),
                f(it.best_candidate().and_then(|c| c.fitness()), 1),
            ]);
            let Some(c) = it.best_candidate() else { continue };
            let parts = crate::report::contributions(c, it.plan.as_ref());
            let total: f64 = parts.iter().filter_map(|p| p.2).map(f64::abs).sum();
            for (name, weight, contribution) in parts {
                let formula = c
                    .lines
                    .as_ref()
                    .and_then(|l| l.iter().find(|l| l.name == name))
                    .map_or("–".into(), |l| shown(&l.expr));
                t4.push(vec![
                    it.k.to_string(),
                    shown(&c.model),
                    shown(&name),
                    formula,
                    f(weight, 2),
                    f(contribution.filter(|_| total > 0.0).map(|x| 100.0 * x / total), 1),
                ]);
            }
        }
    }
    let p4 = paper
        .table4
        .iter()
        .flat_map(|r| {
            r.components.iter().map(move |c| {
                vec![
                    r.iteration.to_string(),
                    r.model.clone(),
                    c.formula.clone(),
                    format!("{:.1}", c.weight),
                    format!("{:.1}", c.contribution),
                ]
            })
        })
        .collect();
    let p5 = paper
        .table5
        .iter()
        .map(|r| {
            vec![
                r.iteration.to_string(),
                r.model.clone(),
                format!("{:.4}", r.temperature),
                format!("{:.4}", r.entropy),
                format!("{:.4}", r.confidence),
                format!("{:.1}", r.best),
            ]
        })
        .collect();
    (
        Table {
            id: "table4",
            title: "Table 4: the reward decomposition across iterations (best candidate of each iteration)".into(),
            ours_note: format!("{note}. Contribution: weight × the component's mean per-step value at the last evaluation, as a percentage of the sum of their magnitudes."),
            columns: ["iteration", "model", "component", "formula", "weight", "contribution (%)"].map(String::from).to_vec(),
            rows: t4,
            paper_note: format!("SpaceMining (iterations from 1); {paper_note}"),
            paper_columns: ["iteration", "model", "sub-reward", "weight", "contribution (%)"].map(String::from).to_vec(),
            paper_rows: p4,
        },
        Table {
            id: "table5",
            title: "Table 5: per iteration the selected models, best reward, entropy, confidence, temperature".into(),
            ours_note: note,
            columns: ["iteration", "models", "T_k", "H_k", "C_k", "best fitness"].map(String::from).to_vec(),
            rows: t5,
            paper_note: format!("SpaceMining (iterations from 1); {paper_note}"),
            paper_columns: ["iteration", "model", "temperature", "entropy", "confidence", "best reward"].map(String::from).to_vec(),
            paper_rows: p5,
        },
    )
}

fn appendix_d(grid: &Grid, main: &[&Finished], paper: &PaperValues, paper_note: &str) -> Table {
    let mut rows = Vec::new();
    for env in grid.grid.envs.iter().filter_map(|e| dycot_envs::descriptor(e)) {
        let cells: Vec<&&Finished> = main
            .iter()
            .filter(|c| c.cell.config.env == env.id && c.cell.config.search.method == Method::Dycot)
            .collect();
        let states: Vec<&State> = cells.iter().map(|c| &c.state).collect();
        if let Some(s) = stats::signal_separation(&states) {
            rows.push(vec![env.id.clone(), s.runs.to_string(), mean_sd(s.h_noise), mean_sd(s.h_total), f(s.ratio, 2)]);
        }
    }
    let paper_rows = paper
        .appendix_d
        .iter()
        .map(|r| {
            vec![
                r.env.clone(),
                format!("{:.3} ± {:.3}", r.h_noise, r.h_noise_sd),
                format!("{:.3} ± {:.3}", r.h_total, r.h_total_sd),
                format!("{:.2}", r.ratio),
            ]
        })
        .collect();
    let cells: Vec<&Finished> = main.iter().copied().filter(|c| c.cell.config.search.method == Method::Dycot).collect();
    Table {
        id: "appendix_d",
        title: "Appendix D: signal separation".into(),
        ours_note: format!(
            "{}. H_noise: the normalised KDE entropy (the search's H_k) of the candidates' normalised fitness within an iteration, over every iteration of the dycot runs; H_total: the same over each run's candidates together, over runs; R = σ²_inter / σ²_intra per run (variance of the iteration means over the mean within-iteration variance), mean over runs with two or more iterations.",
            ours_note(&cells)
        ),
        columns: ["env", "runs", "H_noise", "H_total", "R"].map(String::from).to_vec(),
        rows,
        paper_note: paper_note.to_string(),
        paper_columns: ["env", "H_noise", "H_total", "R"].map(String::from).to_vec(),
        paper_rows,
    }
}

/// Reads the experiment in `dir` and writes its report into `dir/report/`; returns the report
/// and the files written.
pub fn write(dir: &Path) -> Result<(Report, Vec<std::path::PathBuf>), ExperimentError> {
    let (grid, done, missing) = load(dir)?;
    let report = build(&grid, &done, missing);
    let files = super::report_html::write(dir, &report)?;
    Ok((report, files))
}

/// A table's Markdown (ours, then the paper's), as the report's `.md` files hold it.
pub fn markdown_of(t: &Table) -> String {
    super::report_html::table_markdown(t)
}

#[cfg(test)]
mod tests {
    #[test]
    fn a_mean_leaves_out_values_that_are_not_finite() {
        assert_eq!(super::pm(&[f64::NAN], 3), "–");
        assert_eq!(super::mean_sd((f64::NAN, f64::NAN)), "–");
        assert_eq!(super::mean_sd((0.5, 0.25)), "0.500 ± 0.250");
        assert_eq!(super::pm(&[f64::NAN, 2.0], 1), "2.0");
        assert!(!super::pm(&[f64::NAN, 1.0, 3.0, f64::INFINITY], 1).contains("NaN"));
    }
}
