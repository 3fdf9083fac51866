//! `dycot experiment run` and `dycot experiment report`.

use std::path::Path;
use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, Ordering};

use anyhow::{Context, Result};
use dycot::experiment::runner::{self, CellStatus};
use dycot::experiment::{report, Grid};

/// Set by the SIGINT handler [`run`] installs.
static STOP: AtomicBool = AtomicBool::new(false);

extern "C" fn on_sigint(_: libc::c_int) {
    STOP.store(true, Ordering::Relaxed);
}

/// Runs `dycot experiment run`: the unfinished cells, then the report.
pub(crate) fn run(grid_file: &Path, out: &Path, parallel: Option<usize>, quiet: bool) -> Result<ExitCode> {
    let grid = Grid::load(grid_file)?;
    if parallel == Some(0) {
        anyhow::bail!("--parallel must be at least 1");
    }
    let exe = std::env::current_exe().context("finding the dycot binary the cells run in")?;
    // SAFETY: a zeroed sigaction is valid; the handler only stores to an atomic, which is
    // async-signal-safe. The first Ctrl-C lets the cells save and stop; a second ends it.
    unsafe {
        let mut sa: libc::sigaction = std::mem::zeroed();
        sa.sa_sigaction = on_sigint as *const () as libc::sighandler_t;
        sa.sa_flags = libc::SA_RESETHAND | libc::SA_RESTART;
        libc::sigemptyset(&mut sa.sa_mask);
        libc::sigaction(libc::SIGINT, &sa, std::ptr::null_mut());
    }
    let opts = runner::Options {
        out,
        exe: &exe,
        parallel: parallel.unwrap_or_else(|| grid.parallel()),
        verbose: !quiet,
        stop: &STOP,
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
