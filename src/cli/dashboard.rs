//! `dycot dashboard RUN_DIR...` and the dashboard of `dycot run --dashboard`: starting it on the
//! command's runtime and printing where it is.

use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Context, Result};
use dycot::dashboard::{self, Options, Run, Started, TOKEN_VAR};

/// The token for a dashboard off loopback, from the environment (`None`: one is made).
fn token() -> Option<String> {
    std::env::var(TOKEN_VAR).ok().filter(|t| !t.is_empty())
}

/// Starts a dashboard of `runs` at `listen` on `rt` and prints `dashboard on http://…`.
pub(crate) fn start(rt: &tokio::runtime::Runtime, listen: &str, runs: Vec<Run>) -> Result<Started> {
    let from_env = token().is_some();
    let started = rt.block_on(dashboard::start(Options { listen: listen.to_string(), runs, token: token() }))?;
    let mut out = std::io::stdout().lock();
    writeln!(out, "{}", started.line(from_env))?;
    out.flush()?;
    Ok(started)
}

/// `dycot dashboard`: serves the run directories until Ctrl-C.
pub(crate) fn run(dirs: Vec<PathBuf>, listen: &str) -> Result<ExitCode> {
    for d in &dirs {
        let meta = std::fs::metadata(d).with_context(|| format!("reading {}", d.display()))?;
        anyhow::ensure!(meta.is_dir(), "{} is not a run directory", d.display());
    }
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?;
    let runs = dirs.into_iter().map(|dir| Run { dir, feedback: None }).collect();
    let _started = start(&rt, listen, runs)?;
    rt.block_on(async {
        let _ = tokio::signal::ctrl_c().await;
    });
    Ok(ExitCode::SUCCESS)
}
