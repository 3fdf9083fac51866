//! Runs a grid's cells, each as a `dycot run` child process of this binary (its own run
//! directory `OUT/cells/<id>/`, its output in `OUT/logs/<id>.log`), up to `parallel` at once,
//! each on its share of this process's CPUs (its affinity mask: the cell's model threads and
//! trainings size themselves to it, so cells never oversubscribe the cores, which slows
//! llama.cpp's spinning thread barrier ten-fold).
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
    names: &["grid.toml", "configs", "cells", "logs", "report", LOCK],
    finished: &[],
    evidence: &["configs"],
};

/// The file an `experiment run` holds locked while it runs, so two never share a directory.
const LOCK: &str = "experiment.lock";

/// A running cell.
struct Running {
    cell: usize,
    child: Child,
    started: Instant,
    /// Its share of the CPUs.
    share: usize,
}

/// Runs every unfinished cell of `grid` into `opts.out`.
pub fn run(grid: &Grid, opts: &Options<'_>) -> Result<GridOutcome, ExperimentError> {
    let cells = grid.cells()?;
    crate::outdir::claim(opts.out, &EXPERIMENT, false).map_err(|e| ExperimentError::Directory(e.to_string()))?;
    let io = |what: String| move |error: std::io::Error| ExperimentError::Io { what, error };
    let root = Dir::open(opts.out).map_err(|e| ExperimentError::Directory(format!("{}: {e}", opts.out.display())))?;
    let lock =
        root.open_append(Path::new(LOCK), 0o644).map_err(io(format!("opening {}", opts.out.join(LOCK).display())))?;
    // SAFETY: flock on a descriptor this process owns; released when `lock` is dropped.
    if unsafe { libc::flock(std::os::fd::AsRawFd::as_raw_fd(&lock), libc::LOCK_EX | libc::LOCK_NB) } != 0 {
        return Err(ExperimentError::Directory(format!(
            "another `dycot experiment run` is running into {}; wait for it or stop it",
            opts.out.display()
        )));
    }
    let sub = |name: &str| {
        root.sub(name, 0o755).map_err(|e| {
            ExperimentError::Directory(format!(
                "{}: {e} (a link or a file stands there?)",
                opts.out.join(name).display()
            ))
        })
    };
    let (configs, logs, cells_dir) = (sub("configs")?, sub("logs")?, sub("cells")?);

    // Every cell's settings are checked against what it started with before anything is
    // written or run.
    let mut new_configs = Vec::new();
    for cell in &cells {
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
            Err(e) if e.is_not_found() => new_configs.push((name, text)),
            Err(e) => return Err(ExperimentError::Directory(format!("{}: {e}", configs.path().join(&name).display()))),
        }
    }
    let grid_text = toml::to_string(grid).expect("a grid serialises");
    root.write_replacing(Path::new("grid.toml"), grid_text.as_bytes(), 0o644)
        .map_err(io(format!("writing {}", opts.out.join("grid.toml").display())))?;
    for (name, text) in new_configs {
        configs
            .write_replacing(Path::new(&name), text.as_bytes(), 0o644)
            .map_err(io(format!("writing {}", configs.path().join(&name).display())))?;
    }
    let mut todo = Vec::new();
    let mut outcomes: Vec<CellOutcome> = Vec::with_capacity(cells.len());
    for (i, cell) in cells.iter().enumerate() {
        let status = if finished(&cells_dir, cell) { CellStatus::AlreadyDone } else { CellStatus::NotRun };
        if status == CellStatus::NotRun {
            todo.push(i);
        }
        outcomes.push(CellOutcome { id: cell.id.clone(), status, seconds: 0.0 });
    }
    let parallel = opts.parallel.clamp(1, super::MAX_PARALLEL).min(todo.len().max(1));
    if opts.verbose {
        eprintln!(
            "experiment: {} cells ({} already done), {parallel} at once, into {}",
            cells.len(),
            cells.len() - todo.len(),
            opts.out.display()
        );
    }
    let mut running = Vec::new();
    let ran = schedule(opts, &cells, &cells_dir, &logs, todo, parallel, &mut running, &mut outcomes);
    if ran.is_err() {
        // Whatever went wrong here, no cell keeps running unwatched.
        for r in &mut running {
            // SAFETY: signalling a child this process started and has not yet reaped.
            unsafe { libc::kill(r.child.id() as libc::pid_t, libc::SIGINT) };
        }
        for r in &mut running {
            let _ = r.child.wait();
        }
    }
    ran?;
    drop(lock);
    Ok(GridOutcome { cells: outcomes, interrupted: opts.stop.load(Ordering::Relaxed) })
}

/// Starts the cells of `todo`, `parallel` at a time, and waits for them.
#[allow(clippy::too_many_arguments)]
fn schedule(
    opts: &Options<'_>,
    cells: &[Cell],
    cells_dir: &Dir,
    logs: &Dir,
    todo: Vec<usize>,
    parallel: usize,
    running: &mut Vec<Running>,
    outcomes: &mut [CellOutcome],
) -> Result<(), ExperimentError> {
    let total = cells.len();
    let say = |line: String| {
        if opts.verbose {
            eprintln!("{line}");
        }
    };
    let mut queue = todo.into_iter();
    let shares = cpu_shares(parallel);
    let mut ended = total - queue.len();
    let mut asked_to_stop = false;
    loop {
        let stopping = opts.stop.load(Ordering::Relaxed);
        if stopping && !asked_to_stop {
            asked_to_stop = true;
            for r in running.iter() {
                // SAFETY: signalling a child this process started and has not yet reaped.
                unsafe { libc::kill(r.child.id() as libc::pid_t, libc::SIGINT) };
            }
        }
        while !stopping && running.len() < parallel {
            let Some(i) = queue.next() else { break };
            let cell = &cells[i];
            if let Err(why) = startable(cells_dir, cell) {
                ended += 1;
                outcomes[i].status = CellStatus::Failed { exit: None };
                say(format!("[{ended}/{total}] {}: not started: {why}", cell.id));
                continue;
            }
            let log_name = format!("{}.log", cell.id);
            let log = logs.open_append(Path::new(&log_name), 0o644).map_err(|e| ExperimentError::Io {
                what: format!("opening {}", logs.path().join(&log_name).display()),
                error: e,
            })?;
            let share = (0..shares.len()).find(|s| running.iter().all(|r| r.share != *s)).expect("a free share");
            let (child, resumed) = spawn(opts, cell, log, &shares[share])?;
            say(format!(
                "[{}/{total}] {}: started{}",
                ended + running.len() + 1,
                cell.id,
                if resumed { " (resumed)" } else { "" }
            ));
            running.push(Running { cell: i, child, started: Instant::now(), share });
        }
        if running.is_empty() {
            return Ok(());
        }
        std::thread::sleep(Duration::from_millis(200));
        let mut k = 0;
        while k < running.len() {
            let exit = match running[k].child.try_wait() {
                Ok(Some(status)) => status.code(),
                Ok(None) => {
                    k += 1;
                    continue;
                }
                Err(e) => {
                    return Err(ExperimentError::Io {
                        what: format!("waiting for cell {}", cells[running[k].cell].id),
                        error: e,
                    })
                }
            };
            let r = running.swap_remove(k);
            let cell = &cells[r.cell];
            ended += 1;
            let seconds = r.started.elapsed().as_secs_f64();
            let done = exit == Some(0) && finished(cells_dir, cell);
            outcomes[r.cell].status = if done { CellStatus::Done } else { CellStatus::Failed { exit } };
            outcomes[r.cell].seconds = seconds;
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
}

/// A cell's run directory.
pub fn cell_dir(out: &Path, cell: &Cell) -> PathBuf {
    out.join("cells").join(&cell.id)
}

/// Whether `cells/<id>` is absent or a real directory (`Ok(true)`: it exists).
fn real_dir(cells_dir: &Dir, cell: &Cell) -> Result<bool, String> {
    match std::fs::symlink_metadata(cells_dir.held_path().join(&cell.id)) {
        Ok(m) if m.is_dir() => Ok(true),
        Ok(_) => Err(format!(
            "{} is not a directory (a link or a file stands there); remove it",
            cells_dir.path().join(&cell.id).display()
        )),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(false),
        Err(e) => Err(format!("{}: {e}", cells_dir.path().join(&cell.id).display())),
    }
}

/// Whether the cell's run directory, a real one, holds a finished run.
fn finished(cells_dir: &Dir, cell: &Cell) -> bool {
    real_dir(cells_dir, cell) == Ok(true)
        && crate::report::load(&cells_dir.path().join(&cell.id)).is_ok_and(|(_, state)| state.finished)
}

/// Why a cell cannot start: its directory is not a real one, or the run it holds was started
/// with other settings than the grid's.
fn startable(cells_dir: &Dir, cell: &Cell) -> Result<(), String> {
    let dir = cells_dir.path().join(&cell.id);
    if real_dir(cells_dir, cell)? && dir.join("config.toml").exists() {
        let recorded = crate::run::RunConfig::load_in(&dir).map_err(|e| e.to_string())?;
        if !super::report::same_cell(&recorded, &cell.config) {
            return Err(format!("its run's config.toml is not the grid's cell; delete {} to redo it", dir.display()));
        }
    }
    Ok(())
}

/// This process's CPUs split into `parallel` shares (shared round-robin when there are more
/// shares than CPUs); empty shares mean no affinity is set.
fn cpu_shares(parallel: usize) -> Vec<Vec<usize>> {
    // SAFETY: an all-zero cpu_set_t is valid, and the call fills it for this process.
    let mut set: libc::cpu_set_t = unsafe { std::mem::zeroed() };
    let ok = unsafe { libc::sched_getaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &mut set) } == 0;
    let cpus: Vec<usize> = if ok {
        // SAFETY: reading bits of a filled set below its size.
        (0..libc::CPU_SETSIZE as usize).filter(|c| unsafe { libc::CPU_ISSET(*c, &set) }).collect()
    } else {
        Vec::new()
    };
    if cpus.is_empty() {
        return vec![Vec::new(); parallel];
    }
    (0..parallel)
        .map(|s| {
            if parallel >= cpus.len() {
                vec![cpus[s % cpus.len()]]
            } else {
                cpus[s * cpus.len() / parallel..(s + 1) * cpus.len() / parallel].to_vec()
            }
        })
        .collect()
}

/// Starts a cell's `dycot run` (new, or `--resume` when its directory holds a started run) on
/// the CPUs of `share`; says whether it resumes.
fn spawn(
    opts: &Options<'_>,
    cell: &Cell,
    log: std::fs::File,
    share: &[usize],
) -> Result<(Child, bool), ExperimentError> {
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
        if let Some(m) = &llm.model_path {
            cmd.arg("--model-file").arg(m);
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
    if !share.is_empty() {
        // SAFETY: an all-zero cpu_set_t is valid; CPU_SET writes bits below CPU_SETSIZE.
        let mut set: libc::cpu_set_t = unsafe { std::mem::zeroed() };
        for &c in share {
            unsafe { libc::CPU_SET(c, &mut set) };
        }
        // SAFETY: between fork and exec the hook makes one system call and allocates nothing.
        unsafe {
            std::os::unix::process::CommandExt::pre_exec(&mut cmd, move || {
                if libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set) == 0 {
                    Ok(())
                } else {
                    Err(std::io::Error::last_os_error())
                }
            });
        }
    }
    let child = cmd.stdin(Stdio::null()).stdout(log).stderr(err).spawn().map_err(|e| ExperimentError::Io {
        what: format!("starting {} for cell {}", opts.exe.display(), cell.id),
        error: e,
    })?;
    Ok((child, resumed))
}
