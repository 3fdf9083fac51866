//! Runs a grid's cells, each as a `dycot run` child process of this binary (its own run
//! directory `OUT/cells/<id>/`, its output in `OUT/logs/<id>.log`), up to `parallel` at once.
//!
//! Resumable cell by cell: a finished cell is never run again, a started one continues with
//! `dycot run --resume` (which reuses what its run directory holds: no LLM call it recorded
//! is made again), and a cell's settings are fixed once it has started (`OUT/configs/<id>.toml`;
//! a grid that changes them is refused). A cell that fails is reported and the others go on;
//! a stop request (Ctrl-C) lets the running cells save and stop, and starts no new one.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use dycot_interface::files::{Dir, Expect};
use serde::Serialize;

use super::{Cell, ExperimentError, Grid};
use crate::executor::ExecutorKind;
use dycot_llm::config::BackendKind;

/// How a grid is run.
#[derive(Debug)]
pub struct Options<'a> {
    /// The experiment directory.
    pub out: &'a Path,
    /// The `dycot` binary the cells run in.
    pub exe: &'a Path,
    /// Cells at once.
    pub parallel: usize,
    /// Print a line per cell started and ended on stderr.
    pub verbose: bool,
    /// Once set, no cell is started and the running ones are asked to stop (SIGINT).
    pub stop: &'a AtomicBool,
}

/// How a cell ended.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(rename_all = "snake_case", tag = "status")]
pub enum CellStatus {
    /// Finished before this run of the grid.
    AlreadyDone,
    /// Finished now.
    Done,
    /// Its `dycot run` ended without finishing (exit code; `None`: killed by a signal).
    Failed {
        /// The exit code.
        exit: Option<i32>,
    },
    /// Not started (the grid was stopped first).
    NotRun,
}

/// A cell's outcome.
#[derive(Debug, Clone, Serialize)]
pub struct CellOutcome {
    /// The cell.
    pub id: String,
    /// How it ended.
    #[serde(flatten)]
    pub status: CellStatus,
    /// Seconds it ran now.
    pub seconds: f64,
}

/// What running a grid did.
#[derive(Debug, Clone, Serialize)]
pub struct GridOutcome {
    /// Every cell, in grid order.
    pub cells: Vec<CellOutcome>,
    /// Whether a stop request ended it.
    pub interrupted: bool,
}

/// `dycot experiment run`'s output directory.
pub const EXPERIMENT: crate::outdir::Output = crate::outdir::Output {
    kind: "experiment",
    what: "an experiment",
    names: &["grid.toml", "configs", "cells", "logs", "report"],
    finished: &[],
    evidence: &["configs"],
};

/// Runs every unfinished cell of `grid` into `opts.out`.
pub fn run(grid: &Grid, opts: &Options<'_>) -> Result<GridOutcome, ExperimentError> {
    let cells = grid.cells()?;
    crate::outdir::claim(opts.out, &EXPERIMENT, false).map_err(|e| ExperimentError::Directory(e.to_string()))?;
    let io = |what: String| move |error: std::io::Error| ExperimentError::Io { what, error };
    let root = Dir::open(opts.out).map_err(|e| ExperimentError::Directory(format!("{}: {e}", opts.out.display())))?;
    let sub = |name: &str| {
        root.sub(name, 0o755).map_err(|e| {
            ExperimentError::Directory(format!(
                "{}: {e} (a link or a file stands there?)",
                opts.out.join(name).display()
            ))
        })
    };
    let (configs, logs) = (sub("configs")?, sub("logs")?);
    sub("cells")?;
    let grid_text = toml::to_string(grid).expect("a grid serialises");
    root.write_replacing(Path::new("grid.toml"), grid_text.as_bytes(), 0o644)
        .map_err(io(format!("writing {}", opts.out.join("grid.toml").display())))?;

    // Every cell's settings are checked against what it started with before anything runs.
    let mut todo = Vec::new();
    let mut outcomes: Vec<CellOutcome> = Vec::with_capacity(cells.len());
    for (i, cell) in cells.iter().enumerate() {
        let text = toml::to_string(&cell.config).expect("a run config serialises");
        let name = format!("{}.toml", cell.id);
        match configs.read(Path::new(&name), dycot_interface::untrusted::MAX_CONFIG_BYTES, Expect::default()) {
            Ok(recorded) if recorded != text.as_bytes() => {
                return Err(ExperimentError::Changed {
                    cell: cell.id.clone(),
                    config: configs.path().join(&name).display().to_string(),
                })
            }
            Ok(_) => {}
            Err(e) if e.is_not_found() => configs
                .write_replacing(Path::new(&name), text.as_bytes(), 0o644)
                .map_err(io(format!("writing {}", configs.path().join(&name).display())))?,
            Err(e) => return Err(ExperimentError::Directory(format!("{}: {e}", configs.path().join(&name).display()))),
        }
        let status = if finished(&cell_dir(opts.out, cell)) { CellStatus::AlreadyDone } else { CellStatus::NotRun };
        if status == CellStatus::NotRun {
            todo.push(i);
        }
        outcomes.push(CellOutcome { id: cell.id.clone(), status, seconds: 0.0 });
    }
    let total = cells.len();
    let say = |line: String| {
        if opts.verbose {
            eprintln!("{line}");
        }
    };
    say(format!(
        "experiment: {total} cells ({} already done), {} at once, into {}",
        total - todo.len(),
        opts.parallel,
        opts.out.display()
    ));

    let mut queue = todo.into_iter();
    let mut running: Vec<(usize, Child, Instant)> = Vec::new();
    let mut ended = total - queue.len();
    let mut asked_to_stop = false;
    loop {
        let stopping = opts.stop.load(Ordering::Relaxed);
        if stopping && !asked_to_stop {
            asked_to_stop = true;
            for (_, child, _) in &running {
                // SAFETY: signalling a child this process started and has not yet reaped.
                unsafe { libc::kill(child.id() as libc::pid_t, libc::SIGINT) };
            }
        }
        while !stopping && running.len() < opts.parallel {
            let Some(i) = queue.next() else { break };
            let cell = &cells[i];
            let log = logs
                .open_append(Path::new(&format!("{}.log", cell.id)), 0o644)
                .map_err(io(format!("opening {}", logs.path().join(format!("{}.log", cell.id)).display())))?;
            let (child, resumed) = spawn(opts, cell, log)?;
            say(format!(
                "[{}/{total}] {}: started{}",
                ended + running.len() + 1,
                cell.id,
                if resumed { " (resumed)" } else { "" }
            ));
            running.push((i, child, Instant::now()));
        }
        if running.is_empty() {
            break;
        }
        std::thread::sleep(Duration::from_millis(200));
        let mut k = 0;
        while k < running.len() {
            let exit = match running[k].1.try_wait() {
                Ok(Some(status)) => status.code(),
                Ok(None) => {
                    k += 1;
                    continue;
                }
                Err(e) => {
                    return Err(ExperimentError::Io {
                        what: format!("waiting for cell {}", cells[running[k].0].id),
                        error: e,
                    })
                }
            };
            let (i, _, started) = running.swap_remove(k);
            let cell = &cells[i];
            ended += 1;
            let seconds = started.elapsed().as_secs_f64();
            let done = exit == Some(0) && finished(&cell_dir(opts.out, cell));
            outcomes[i].status = if done { CellStatus::Done } else { CellStatus::Failed { exit } };
            outcomes[i].seconds = seconds;
            let log = logs.path().join(format!("{}.log", cell.id));
            say(match (done, exit) {
                (true, _) => format!("[{ended}/{total}] {}: done in {seconds:.0} s", cell.id),
                (false, Some(130)) => format!("[{ended}/{total}] {}: stopped; it resumes on the next run", cell.id),
                (false, code) => format!(
                    "[{ended}/{total}] {}: failed (exit {}); see {}",
                    cell.id,
                    code.map_or("by a signal".into(), |c| c.to_string()),
                    log.display()
                ),
            });
        }
    }
    Ok(GridOutcome { cells: outcomes, interrupted: opts.stop.load(Ordering::Relaxed) })
}

/// A cell's run directory.
pub fn cell_dir(out: &Path, cell: &Cell) -> PathBuf {
    out.join("cells").join(&cell.id)
}

/// Whether the run directory holds a finished run.
fn finished(dir: &Path) -> bool {
    crate::report::load(dir).is_ok_and(|(_, state)| state.finished)
}

/// Starts a cell's `dycot run` (new, or `--resume` when its directory holds a started run);
/// says whether it resumes.
fn spawn(opts: &Options<'_>, cell: &Cell, log: std::fs::File) -> Result<(Child, bool), ExperimentError> {
    let dir = cell_dir(opts.out, cell);
    let resumed = dir.join("config.toml").is_file();
    let mut cmd = Command::new(opts.exe);
    cmd.arg("run");
    if resumed {
        // Where requests and trainings go is the caller's on a resume: named again here.
        cmd.arg("--resume").arg(&dir);
        let llm = &cell.config.llm;
        if llm.backend != BackendKind::Embedded {
            cmd.args(["--llm", llm.backend.as_str()]);
        }
        if let Some(u) = &llm.url {
            cmd.args(["--url", u]);
        }
        if let Some(r) = &llm.replay {
            cmd.arg("--replay").arg(r);
        }
        let ex = &cell.config.executor;
        if ex.kind == ExecutorKind::Ray {
            cmd.args(["--executor", "ray", "--ray-worker", &ex.worker]);
            if let Some(a) = &ex.address {
                cmd.args(["--ray-address", a]);
            }
        }
    } else {
        cmd.arg("--config").arg(opts.out.join("configs").join(format!("{}.toml", cell.id))).arg("--out").arg(&dir);
    }
    let err =
        log.try_clone().map_err(|e| ExperimentError::Io { what: format!("the log of cell {}", cell.id), error: e })?;
    let child = cmd.stdin(Stdio::null()).stdout(log).stderr(err).spawn().map_err(|e| ExperimentError::Io {
        what: format!("starting {} for cell {}", opts.exe.display(), cell.id),
        error: e,
    })?;
    Ok((child, resumed))
}
