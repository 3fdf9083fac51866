//! `dycot experiment run` and `dycot experiment report`.

use std::path::Path;
use std::process::ExitCode;

use anyhow::{Context, Result};
use dycot::experiment::runner::{self, CellStatus};
use dycot::experiment::{report, Grid};

/// Runs `dycot experiment run`: the unfinished cells, then the report.
pub(crate) fn run(grid_file: &Path, out: &Path, parallel: Option<usize>, quiet: bool) -> Result<ExitCode> {
    let grid = Grid::load(grid_file)?;
    if parallel == Some(0) {
        anyhow::bail!("--parallel must be at least 1");
    }
    let exe = std::env::current_exe().context("finding the dycot binary the cells run in")?;
    // The first Ctrl-C lets the cells save and stop; a second ends it.
    let stop = super::stop_on_first_interrupt();
    let opts = runner::Options {
        out,
        exe: &exe,
        parallel: parallel.unwrap_or_else(|| grid.parallel()),
        verbose: !quiet,
        stop,
    };
    let outcome = runner::run(&grid, &opts)?;
    let failed: Vec<&str> =
        outcome.cells.iter().filter(|c| matches!(c.status, CellStatus::Failed { .. })).map(|c| c.id.as_str()).collect();
    let (_, files) = report::write(out)?;
    let index = files.iter().find(|f| f.ends_with("index.html")).map_or(String::new(), |f| f.display().to_string());
    let finished =
        outcome.cells.iter().filter(|c| matches!(c.status, CellStatus::Done | CellStatus::AlreadyDone)).count();
    std::io::Write::write_fmt(
        &mut std::io::stdout().lock(),
        format_args!("{finished} of {} cells finished; report {index}\n", outcome.cells.len()),
    )?;
    if outcome.interrupted {
        eprintln!("stopped; `dycot experiment run {} --out {}` continues it", grid_file.display(), out.display());
        return Ok(ExitCode::from(130));
    }
    if !failed.is_empty() {
        eprintln!(
            "{} cells failed: {} (their logs are in {})",
            failed.len(),
            failed.join(", "),
            out.join("logs").display()
        );
        return Ok(ExitCode::from(1));
    }
    Ok(ExitCode::SUCCESS)
}

/// Runs `dycot experiment report DIR`.
pub(crate) fn report(dir: &Path) -> Result<ExitCode> {
    let (r, files) = report::write(dir)?;
    let mut out = std::io::stdout().lock();
    for t in &r.tables {
        std::io::Write::write_fmt(&mut out, format_args!("{}\n", dycot::experiment::report::markdown_of(t)))?;
    }
    if !r.missing.is_empty() {
        std::io::Write::write_fmt(&mut out, format_args!("not finished, left out: {}\n", r.missing.join(", ")))?;
    }
    if let Some(index) = files.iter().find(|f| f.ends_with("index.html")) {
        std::io::Write::write_fmt(
            &mut out,
            format_args!("wrote {} and {} other files\n", index.display(), files.len() - 1),
        )?;
    }
    Ok(ExitCode::SUCCESS)
}
