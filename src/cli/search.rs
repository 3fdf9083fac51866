//! `dycot run`: a search from the command line, its report and its summary line.

use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Result;
use dycot::check;
use dycot_engine::Lang;

use super::args::RunArgs;
use dycot::executor::ray::ActiveJobs;
use dycot::executor::{ExecutorChoice, ExecutorKind};
use dycot::human::{Feedback, Source};
use std::time::Duration;

/// Runs `dycot run` (or `--resume`).
pub(crate) fn run(a: RunArgs) -> Result<ExitCode> {
    let RunArgs {
        env,
        descriptor,
        method,
        llm,
        url,
        replay,
        model_file,
        iterations,
        candidates,
        train_steps,
        seed,
        mode,
        lang,
        fuzz_seconds,
        no_fuzz,
        fixed_temperature,
        fixed_model,
        config,
        out,
        resume,
        executor,
        ray_address,
        ray_worker,
        quiet,
        force,
        dashboard,
        human_feedback,
        feedback_timeout,
    } = a;
    use dycot::run::{Method, RunConfig, RunOptions};
    use dycot::search;
    if feedback_timeout.is_some() && !human_feedback && dashboard.is_none() {
        anyhow::bail!("--feedback-timeout is for --human-feedback or --dashboard");
    }
    if (ray_address.is_some() || ray_worker.is_some()) && executor == Some(ExecutorKind::Local) {
        anyhow::bail!("--ray-address and --ray-worker are for --executor ray");
    }
    let chosen = (executor.is_some() || ray_address.is_some() || ray_worker.is_some()).then(|| ExecutorChoice {
        kind: executor.unwrap_or(ExecutorKind::Ray),
        address: ray_address,
        worker: ray_worker,
    });
    let named_env = env.clone().filter(|_| resume.is_some());
    let (mut cfg, dir, resume) = match resume {
        Some(dir) => {
            // Where requests go is the caller's: the run's own config.toml keeps the rest.
            let mut cfg = RunConfig::default();
            if let Some(b) = llm {
                cfg.llm.backend = b;
            }
            cfg.llm.url = url;
            cfg.llm.replay = replay;
            cfg.llm.model_path = model_file;
            (cfg, dir, true)
        }
        None => {
            let cfg = match &config {
                Some(p) => RunConfig::load(p)?,
                None => RunConfig::default(),
            };
            // The env is resolved here for `reward check`'s message (a descriptor file is named
            // as one); every other flag is the library's.
            let env = env
                .map(|e| if dycot::gym::is_gym(&e) { Ok(e) } else { check::env_descriptor(&e).map(|d| d.id.clone()) })
                .transpose()?;
            let overrides = dycot::run::Overrides {
                env,
                descriptor,
                method,
                lang: lang.map(|l| Lang::parse(&l).expect("clap validated")),
                fuzz_seconds,
                no_fuzz,
                backend: llm,
                url,
                replay,
                model_file,
                iterations,
                candidates,
                train_steps,
                seed,
                mode,
                fixed_temperature,
                fixed_model,
            };
            let cfg = overrides.apply(cfg)?;
            let dir = out.unwrap_or_else(|| {
                PathBuf::from(format!(
                    "runs/{}-{}-{}",
                    dycot::gym::dir_name(&cfg.env),
                    cfg.search.method.as_str(),
                    cfg.search.seed
                ))
            });
            (cfg, dir, false)
        }
    };
    if human_feedback && !resume && cfg.search.method != Method::Dycot {
        anyhow::bail!("--human-feedback is for --method dycot: its Analysis stage is what reads the note");
    }
    if let (Some(e), false) = (&chosen, resume) {
        e.apply(&mut cfg.executor);
        cfg.validate()?;
    }
    let threads = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(2).max(2);
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(threads).enable_all().build()?;
    if !resume {
        // Before the directory exists: a server that does not answer fails once, here.
        rt.block_on(search::preflight::check(&cfg))?;
        dycot::outdir::claim(&dir, &dycot::outdir::RUN, force)?;
    }
    // A person's notes: from the dashboard's page (whose button may turn asking on), else
    // from the terminal when asked for.
    let source = if dashboard.is_some() { Source::Page } else { Source::Terminal };
    let human = (human_feedback || dashboard.is_some())
        .then(|| Feedback::new(source, human_feedback, feedback_timeout.map(Duration::from_secs_f64)));
    let dashboard = match &dashboard {
        Some(listen) => {
            let run = dycot::dashboard::Run { dir: dir.clone(), feedback: human.clone() };
            Some(super::dashboard::start(&rt, listen, vec![run])?)
        }
        None => None,
    };
    let active_jobs = ActiveJobs::default();
    let opts = RunOptions {
        dir: dir.clone(),
        resume,
        verbose: !quiet,
        iterations: iterations.filter(|_| resume),
        executor: chosen.filter(|_| resume),
        env: named_env,
        active_jobs: active_jobs.clone(),
        human,
    };
    let state = rt.block_on(async {
        tokio::select! {
            r = search::run(cfg, opts) => r.map(Some),
            _ = tokio::signal::ctrl_c() => Ok(None),
        }
    });
    if let Some(d) = &dashboard {
        rt.block_on(d.linger());
    }
    let Some(state) = state? else {
        let stopped = rt.block_on(active_jobs.stop_all());
        if stopped > 0 {
            let _ = writeln!(std::io::stderr(), "\nstopped {stopped} training job(s) on the Ray cluster");
        }
        let _ = writeln!(std::io::stderr(), "\n{}", search::interrupted_message(&dir));
        // The trainings and generations still running on other threads end with the process.
        std::process::exit(130);
    };
    dycot::report::write(&dir, &dir.join("report.html"))?;
    let o = dycot::report::Outcomes::of(&state);
    let fitness = |b: &dycot::run::Candidate| b.fitness().map_or("-".into(), |f| format!("{f:.2}"));
    match state.best() {
        Some(b) if state.method == Method::Human => println!(
            "human baseline (the env's built-in reward): best fitness {} of {} trainings; report {}/report.html",
            fitness(b),
            state.iterations.iter().map(|it| it.candidates.len()).sum::<usize>(),
            dir.display()
        ),
        Some(b) => println!(
            "best reward: iteration {}, candidate {}, fitness {} ({} of {} candidates usable, {} after repair); {}/best/reward.{}, report {}/report.html",
            b.iteration,
            b.index,
            fitness(b),
            o.usable,
            o.generated,
            o.repaired,
            dir.display(),
            b.lang.extension(),
            dir.display()
        ),
        None => println!("no candidate trained successfully ({} generated); see {}/report.html", o.generated, dir.display()),
    }
    Ok(ExitCode::SUCCESS)
}
