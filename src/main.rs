//! The `dycot` command line: thin glue over the library.

use std::io::Write;
use std::process::ExitCode;

use anyhow::{Context, Result};
use clap::Parser;
use cli::train;
use dycot::{check, doctor};
use dycot_engine::{Compiler, Lang};

// stdout is written through these, not std's macros, which panic when stdout is closed
// (`dycot env list | head -1`): a failed write is an error of `run`, and `main` ends quietly
// on a closed pipe. (Resetting SIGPIPE instead would also kill the process on a write to any
// other closed pipe, e.g. a jailed compiler's.)
macro_rules! println {
    ($($t:tt)*) => {
        std::io::Write::write_fmt(&mut std::io::stdout().lock(), format_args!("{}\n", format_args!($($t)*)))?
    };
}
macro_rules! print {
    ($($t:tt)*) => {
        std::io::Write::write_fmt(&mut std::io::stdout().lock(), format_args!($($t)*))?
    };
}

mod cli;

use cli::args::{Cli, Command, EnvCommand, ExperimentCommand, LlmCommand, LogFormat, RewardCommand, ServeCommand};

fn run(cli: Cli) -> Result<ExitCode> {
    match cli.command {
        Command::Fuzz(a) => cli::fuzz::fuzz_command(a),
        Command::Experiment { command: ExperimentCommand::Run { grid, out, parallel, quiet } } => {
            cli::experiment::run(&grid, &out, parallel, quiet)
        }
        Command::Experiment { command: ExperimentCommand::Report { dir } } => cli::experiment::report(&dir),
        Command::Worker { job_dir } => {
            let mut out = std::io::stdout().lock();
            match dycot::executor::worker::run(&job_dir, &mut out) {
                Ok(()) => Ok(ExitCode::SUCCESS),
                Err(e) => {
                    drop(out);
                    eprintln!("dycot worker: {e}");
                    Ok(ExitCode::from(3))
                }
            }
        }
        Command::Serve { command: Some(ServeCommand::HashToken { token }), .. } => {
            println!("{}", dycot_serve::tenants::hash_token(&token));
            Ok(ExitCode::SUCCESS)
        }
        Command::Serve { command: None, listen, tenants, data_dir, config, log_format } => {
            let mut cfg = match &config {
                Some(p) => dycot_serve::ServeConfig::load(p)?,
                None => dycot_serve::ServeConfig::default(),
            };
            if let Some(l) = listen {
                cfg.listen = l;
            }
            if let Some(d) = &data_dir {
                std::fs::create_dir_all(d).with_context(|| format!("creating {}", d.display()))?;
            }
            let logs = tracing_subscriber::fmt().with_writer(std::io::stderr).with_target(false);
            match log_format {
                LogFormat::Json => logs.json().flatten_event(true).init(),
                LogFormat::Text => logs.with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr())).init(),
            }
            let opts = dycot_serve::ServeOptions {
                config: cfg,
                tenants,
                data_dir,
                local_token: std::env::var("DYCOT_SERVE_TOKEN").ok().filter(|t| !t.is_empty()),
            };
            let rt = tokio::runtime::Builder::new_multi_thread().enable_all().build()?;
            rt.block_on(dycot_serve::serve(opts))?;
            Ok(ExitCode::SUCCESS)
        }
        Command::Doctor { json, purpose, ray_address } => {
            let mut r = doctor::diagnose(purpose);
            let address =
                ray_address.clone().or_else(|| std::env::var(dycot_ray::ADDRESS_VAR).ok().filter(|a| !a.is_empty()));
            if let Some(a) = address {
                let rt = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
                let c = rt.block_on(doctor::probe_cluster(&a));
                r.ok &= c.reachable || ray_address.is_none();
                r.cluster = Some(c);
            }
            if json {
                println!("{}", serde_json::to_string_pretty(&r)?);
            } else {
                print!("{}", doctor::render(&r));
            }
            Ok(if r.ok { ExitCode::SUCCESS } else { ExitCode::FAILURE })
        }
        Command::Env { command: EnvCommand::List } => {
            for d in dycot_envs::all() {
                println!("{:<14} {}", d.id, d.reference);
            }
            Ok(ExitCode::SUCCESS)
        }
        Command::Env { command: EnvCommand::Describe { env } } => {
            println!("{}", check::interface(&env)?.to_json());
            Ok(ExitCode::SUCCESS)
        }
        Command::Env { command: EnvCommand::Replay { file, json } } => {
            let text = dycot_interface::untrusted::read_text(&file, 256 << 20)?;
            let r = dycot_envs::golden::replay_str(&text).with_context(|| format!("replaying {}", file.display()))?;
            if json {
                println!("{}", serde_json::to_string_pretty(&r)?);
            } else {
                println!("{} ({} as `{}`), {} steps", file.display(), r.reference_env, r.env, r.steps);
                for f in &r.fields {
                    let verdict = if !f.checked {
                        "info"
                    } else if f.within {
                        "ok"
                    } else {
                        "FAILED"
                    };
                    println!(
                        "  {:<18} max |dev| {:>10.3e} at step {:<4} (tolerance {:.0e})  {verdict}",
                        f.field, f.max_abs, f.at_step, f.tolerance
                    );
                }
                for m in &r.branch_mismatches {
                    println!(
                        "  {} branch `{}` first disagrees at step {}: recorded {}, got {}",
                        m.check, m.field, m.step, m.expected, m.got
                    );
                }
                println!("{}", if r.ok { "agreement within tolerance" } else { "DISAGREEMENT" });
            }
            Ok(if r.ok { ExitCode::SUCCESS } else { ExitCode::FAILURE })
        }
        Command::Train { env, reward, builtin: _, steps, seed, config, out, json, force } => {
            let d = env.descriptor()?;
            let mut cfg = match &config {
                Some(p) => train::load_config(p)?,
                None => dycot_ppo::PpoConfig::default(),
            };
            if let Some(s) = steps {
                cfg.total_timesteps = s;
            }
            if let Some(s) = seed {
                cfg.seed = s;
            }
            let out =
                out.unwrap_or_else(|| train::default_out(&dycot::gym::dir_name(&dycot_envs::name_of(d)), cfg.seed));
            dycot::outdir::claim(&out, &dycot::outdir::TRAINING, force)?;
            Ok(match train::train(d, reward.as_deref(), cfg, &out, json)? {
                train::TrainEnd::Completed => ExitCode::SUCCESS,
                train::TrainEnd::RewardFailed => ExitCode::FAILURE,
                // 128 + SIGINT, what a shell reports for a process an interrupt ended.
                train::TrainEnd::Interrupted => ExitCode::from(130),
            })
        }
        Command::Run(a) => cli::search::run(a),
        Command::Render { env, policy, seed, out, frames, force } => {
            train::render(env.as_deref(), policy.as_deref(), seed, &out, frames.as_deref().map(|d| (d, force)))?;
            Ok(ExitCode::SUCCESS)
        }
        Command::Report { dir, out } => {
            let out = out.unwrap_or_else(|| dir.join("report.html"));
            dycot::report::write(&dir, &out)?;
            println!("{}", out.display());
            Ok(ExitCode::SUCCESS)
        }
        Command::Dashboard { dirs, listen } => cli::dashboard::run(dirs, &listen),
        Command::Compare { dirs, json } => {
            let rows = dirs.iter().map(|d| dycot::report::compare_row(d)).collect::<Result<Vec<_>, _>>()?;
            if json {
                println!("{}", serde_json::to_string_pretty(&rows)?);
            } else {
                print!("{}", dycot::report::compare_table(&rows));
            }
            Ok(ExitCode::SUCCESS)
        }
        Command::Llm { command: LlmCommand::Ping { backend, url, model, replay, timeout } } => {
            let cfg = dycot_llm::ping::config(backend, url, replay, timeout, model.as_deref());
            let client = cfg.client(None)?;
            let model = dycot_llm::ping::model(&cfg, client.backend(), model)?;
            let req = dycot_llm::ping::request(&model);
            let rt = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
            let r = rt.block_on(client.complete(&req))?;
            println!("{} / {}: {}", r.backend, r.model, r.text.trim());
            let tps = if r.latency_ms > 0.0 { r.completion_tokens as f64 / (r.latency_ms / 1e3) } else { 0.0 };
            println!(
                "latency {:.0} ms, {} prompt + {} generated tokens, {tps:.1} tokens/s",
                r.latency_ms, r.prompt_tokens, r.completion_tokens
            );
            Ok(ExitCode::SUCCESS)
        }
        Command::Eval { env, policy, episodes, seed, json, render } => {
            train::eval(env.as_deref(), &policy, episodes, seed, json)?;
            if let Some(gif) = render {
                train::render(env.as_deref(), Some(&policy), seed, &gif, None)?;
            }
            Ok(ExitCode::SUCCESS)
        }
        Command::Reward { command: RewardCommand::Prelude { env, lang } } => {
            let lang = Lang::parse(&lang).expect("clap validated");
            print!("{}", dycot_engine::snippet::prelude(check::interface(&env)?, lang, &[]));
            Ok(ExitCode::SUCCESS)
        }
        Command::Reward { command: RewardCommand::Check { file, env, lang, transitions, seed, json, skip_scan } } => {
            let (d, snippet, sandbox) =
                match check::prepare(&file, lang.as_deref().map(|l| Lang::parse(l).expect("clap validated")), &env) {
                    Ok(p) => p,
                    Err(e) if json => {
                        println!("{}", serde_json::to_string_pretty(&e.to_json(&env))?);
                        return Ok(ExitCode::from(2));
                    }
                    Err(e) => return Err(e.into()),
                };
            let opts = dycot_ppo::smoke::CheckOptions { transitions, seed, ..Default::default() };
            let compiler = if skip_scan { Compiler::default().skip_scan() } else { Compiler::default() };
            let r = dycot_ppo::smoke::check(&compiler, &sandbox, &snippet, d, opts);
            if json {
                println!("{}", serde_json::to_string_pretty(&r.to_json())?);
            } else {
                print!("{}", check::render(&r));
            }
            Ok(if r.ok { ExitCode::SUCCESS } else { ExitCode::FAILURE })
        }
        Command::Reward { command: RewardCommand::Eval { file, env, lang, transitions } } => {
            let lang = lang.as_deref().map(|l| Lang::parse(l).expect("clap validated"));
            let (answer, ok) = match check::prepare(&file, lang, &env) {
                Ok((d, snippet, sandbox)) => {
                    check::evaluate_file(&Compiler::default(), &sandbox, &snippet, d, &transitions)
                }
                Err(e) => (e.to_json(&env), false),
            };
            println!("{}", serde_json::to_string(&answer)?);
            Ok(if ok { ExitCode::SUCCESS } else { ExitCode::FAILURE })
        }
    }
}

fn main() -> ExitCode {
    quiet_on_closed_output();
    let cli = match Cli::try_parse() {
        Ok(cli) => cli,
        Err(e) if e.use_stderr() && json_check_requested() => {
            // `reward check --json` answers in JSON even when its arguments are wrong.
            let err = serde_json::json!({ "ok": false, "error": { "kind": "usage", "message": e.render().to_string().trim_end() } });
            let _ = writeln!(std::io::stdout(), "{}", serde_json::to_string_pretty(&err).unwrap_or_default());
            return ExitCode::from(2);
        }
        Err(e) => e.exit(),
    };
    if cli.unjailed {
        dycot_engine::jail::set_process_default(dycot_engine::JailMode::Unjailed);
    }
    match run(cli) {
        Ok(code) => code,
        Err(e) if closed_pipe(&e) => ExitCode::from(CLOSED_PIPE_EXIT),
        Err(e) => {
            let _ = writeln!(
                std::io::stderr(),
                "error: {}",
                dycot_interface::text::escape_controls(&format!("{e:#}"), true)
            );
            ExitCode::from(2)
        }
    }
}

/// Exit status when a reader closed our output early: 128 + SIGPIPE, what a shell reports
/// for a process that SIGPIPE ended.
const CLOSED_PIPE_EXIT: u8 = 141;

/// Whether `e` comes from writing to a closed pipe.
fn closed_pipe(e: &anyhow::Error) -> bool {
    e.chain().any(|c| c.downcast_ref::<std::io::Error>().is_some_and(|io| io.kind() == std::io::ErrorKind::BrokenPipe))
}

/// Writes elsewhere (library code, other threads) still go through std's `print!` family,
/// which panics on a closed stdout or stderr: end those quietly too, like a closed pipe ends a
/// Unix tool.
fn quiet_on_closed_output() {
    let default = std::panic::take_hook();
    std::panic::set_hook(Box::new(move |info| {
        let msg = info.payload_as_str().unwrap_or("");
        if msg.starts_with("failed printing to std") && msg.contains("Broken pipe") {
            std::process::exit(i32::from(CLOSED_PIPE_EXIT));
        }
        default(info)
    }));
}

/// Whether the (unparsable) command line asks for `reward check --json`.
fn json_check_requested() -> bool {
    let args: Vec<String> = std::env::args_os().skip(1).map(|a| a.to_string_lossy().into_owned()).collect();
    let at = |w: &str| args.iter().position(|a| a == w);
    matches!((at("reward"), at("check")), (Some(r), Some(c)) if r < c) && args.iter().any(|a| a == "--json")
}
