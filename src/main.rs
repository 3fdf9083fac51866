//! The `dycot` command line: thin glue over the library.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand};
use dycot::{check, doctor, train_cli};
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

#[derive(Parser)]
#[command(name = "dycot", version, about = "DyCoT-RE: LLM-written reward functions, sandboxed in WebAssembly")]
struct Cli {
    /// Compile untrusted reward code WITHOUT the OS jail around the compiler (for kernels
    /// without Landlock; loudly logged). The default refuses to compile unjailed.
    #[arg(long, global = true)]
    unjailed: bool,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Show each toolchain found (path, version, targets) or how to install what is missing.
    Doctor {
        /// Print the report as JSON.
        #[arg(long)]
        json: bool,
        /// What to judge the machine for (exit 0 when it is ready for that).
        #[arg(long = "for", value_enum, default_value = "all")]
        purpose: doctor::Purpose,
    },
    /// Environments: list, describe, replay reference trajectories.
    Env {
        #[command(subcommand)]
        command: EnvCommand,
    },
    /// Reward snippets.
    Reward {
        #[command(subcommand)]
        command: RewardCommand,
    },
    /// Fuzz a reward snippet: long rollouts, descriptor sampling with edge values and the
    /// code's own constants, corpus mutation; traps, invalid outputs, nondeterminism, state
    /// leaks and reward hacking against the env's scripted policy. Exit 0: nothing found, 1:
    /// findings, 2: usage or compile errors.
    Fuzz {
        /// The snippet file (`.rs`, `.ts`); with --replay, the snippet the finding is for.
        file: PathBuf,
        /// Built-in env id.
        #[arg(long)]
        env: String,
        /// Snippet language (default: from the file extension).
        #[arg(long, value_parser = ["rust", "as", "assemblyscript"])]
        lang: Option<String>,
        /// Seconds to fuzz (default 10).
        #[arg(long, conflicts_with = "execs")]
        time: Option<f64>,
        /// Transitions to evaluate instead of a time budget.
        #[arg(long)]
        execs: Option<u64>,
        /// Seed.
        #[arg(long, default_value_t = 0, value_parser = parse_seed)]
        seed: u64,
        /// Where findings are saved, one JSON file each (default: runs/fuzz/<snippet file name>/).
        #[arg(long)]
        corpus: Option<PathBuf>,
        /// A trained policy (`dycot train`'s policy.safetensors) driving one rollout slot.
        #[arg(long)]
        policy: Option<PathBuf>,
        /// Plain random sampling instead of coverage guidance (the baseline).
        #[arg(long)]
        no_coverage: bool,
        /// Re-run one saved finding instead of fuzzing.
        #[arg(long)]
        replay: Option<PathBuf>,
        /// Print the report as one JSON object.
        #[arg(long)]
        json: bool,
    },
    /// Serve the sandbox over HTTP to tenants (compile, check, evaluate, train).
    Serve {
        #[command(subcommand)]
        command: Option<ServeCommand>,
        /// Address to listen on (default 127.0.0.1:8080; port 0 picks a free one).
        #[arg(long)]
        listen: Option<String>,
        /// Tenants file (TOML, `[[tenant]]` with `name` and `token_sha256`); without it the
        /// server has one local tenant and listens on loopback only.
        #[arg(long)]
        tenants: Option<PathBuf>,
        /// Directory for stored rewards and compile caches (kept across restarts).
        #[arg(long)]
        data_dir: Option<PathBuf>,
        /// Server settings (TOML): limits, timeouts, pools, the maximal quotas.
        #[arg(long)]
        config: Option<PathBuf>,
        /// Log lines as text (coloured only on a terminal) or as one JSON object each.
        #[arg(long, value_enum, default_value = "text")]
        log_format: LogFormat,
    },
    /// Train PPO on an env's built-in reward or a sandboxed reward snippet.
    Train {
        /// Env id.
        #[arg(long)]
        env: String,
        /// A reward snippet (.rs or .ts) to train on.
        #[arg(long, conflicts_with = "builtin")]
        reward: Option<PathBuf>,
        /// Train on the env's built-in reward (the default).
        #[arg(long)]
        builtin: bool,
        /// Total environment steps (overrides the config; at least 1).
        #[arg(long, value_parser = parse_steps)]
        steps: Option<u64>,
        /// Seed (overrides the config).
        #[arg(long, value_parser = parse_seed, allow_negative_numbers = true)]
        seed: Option<u64>,
        /// PPO settings as TOML (keys as in `config.toml` of a run).
        #[arg(long)]
        config: Option<PathBuf>,
        /// Output directory (default runs/train-<env>-<seed>).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Write into a non-empty --out that is not a training's, or replace a finished training.
        #[arg(long)]
        force: bool,
        /// Print the summary as one JSON object.
        #[arg(long)]
        json: bool,
    },
    /// Search for a reward function with LLMs (DyCoT-RE or a baseline) and write a run directory.
    Run {
        /// Env id.
        #[arg(long, required_unless_present_any = ["resume", "config"])]
        env: Option<String>,
        /// The method (default dycot).
        #[arg(long, value_enum)]
        method: Option<dycot::search::Method>,
        /// LLM backend (default embedded).
        #[arg(long, value_enum)]
        llm: Option<dycot::llm::config::BackendKind>,
        /// Base URL of the LLM server.
        #[arg(long)]
        url: Option<String>,
        /// Transcript to answer from, for --llm replay.
        #[arg(long)]
        replay: Option<PathBuf>,
        /// Iterations of the loop.
        #[arg(long)]
        iterations: Option<u32>,
        /// Candidates per iteration (K).
        #[arg(long)]
        candidates: Option<u32>,
        /// PPO environment steps per candidate (at least 1).
        #[arg(long, value_parser = parse_steps)]
        train_steps: Option<u64>,
        /// Seed.
        #[arg(long, value_parser = parse_seed, allow_negative_numbers = true)]
        seed: Option<u64>,
        /// Stage mode (default auto: structured on the embedded backend, free-form on servers).
        #[arg(long, value_enum)]
        mode: Option<dycot::search::ModeChoice>,
        /// The language rewards are written in (default rust).
        #[arg(long, value_parser = ["rust", "as"])]
        lang: Option<String>,
        /// Seconds the fuzzer spends on each candidate that passed the smoke check (default 1).
        #[arg(long, conflicts_with = "no_fuzz")]
        fuzz_seconds: Option<f64>,
        /// No fuzzing of candidates before training.
        #[arg(long)]
        no_fuzz: bool,
        /// Ablation: no temperature controller, this temperature throughout.
        #[arg(long)]
        fixed_temperature: Option<f64>,
        /// Ablation: no model selection, this model for every stage.
        #[arg(long)]
        fixed_model: Option<String>,
        /// Run config as TOML (tables [search], [ppo], [llm]); flags override it.
        #[arg(long)]
        config: Option<PathBuf>,
        /// Run directory (default runs/<env>-<method>-<seed>).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Write into a non-empty --out that holds no run (a finished run is never replaced).
        #[arg(long)]
        force: bool,
        /// Continue the run in this directory where it stopped, with its own config.toml; only
        /// --iterations (to continue a finished run further), --quiet and where requests go
        /// (--llm, --url, --replay: a run directory never chooses them) may go with it.
        #[arg(long, conflicts_with_all = ["env", "config", "out", "method", "candidates", "train_steps", "seed", "mode", "lang", "fuzz_seconds", "no_fuzz", "fixed_temperature", "fixed_model", "force"])]
        resume: Option<PathBuf>,
        /// Print only the final summary.
        #[arg(long)]
        quiet: bool,
    },
    /// Render an episode as an animated GIF (and PNG frames), with a trained policy or random actions.
    Render {
        /// Env id (default: the policy's).
        #[arg(long)]
        env: Option<String>,
        /// A policy.safetensors written by `dycot train`; without it, random actions.
        #[arg(long)]
        policy: Option<PathBuf>,
        /// Episode seed.
        #[arg(long, default_value_t = 1_000_000, value_parser = parse_seed, allow_negative_numbers = true)]
        seed: u64,
        /// The GIF to write.
        #[arg(long)]
        out: PathBuf,
        /// Also write every frame as PNG into this directory (empty, or one render wrote).
        #[arg(long)]
        frames: Option<PathBuf>,
        /// Write the frames into a --frames directory that holds other files.
        #[arg(long, requires = "frames")]
        force: bool,
    },
    /// Write the HTML report (SVG charts) of a run directory.
    Report {
        /// The run directory.
        dir: PathBuf,
        /// Output file (default <dir>/report.html).
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Compare runs: the paper's Table 1 metrics and Table 2/3 statistics side by side.
    Compare {
        /// Run directories.
        #[arg(required = true)]
        dirs: Vec<PathBuf>,
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
    /// LLM backends.
    Llm {
        #[command(subcommand)]
        command: LlmCommand,
    },
    /// Evaluate a trained policy with the deterministic policy on fixed seeds.
    Eval {
        /// Env id (checked against the checkpoint).
        #[arg(long)]
        env: Option<String>,
        /// A policy.safetensors written by `dycot train`.
        #[arg(long)]
        policy: PathBuf,
        /// Episodes (at least 1).
        #[arg(long, default_value_t = 10, value_parser = parse_positive)]
        episodes: usize,
        /// Seed of the first episode.
        #[arg(long, default_value_t = 1_000_000, value_parser = parse_seed, allow_negative_numbers = true)]
        seed: u64,
        /// Print one JSON object.
        #[arg(long)]
        json: bool,
        /// Also render the first episode as an animated GIF.
        #[arg(long)]
        render: Option<PathBuf>,
    },
}

/// How `dycot serve` writes its log lines.
#[derive(Clone, Copy, clap::ValueEnum)]
enum LogFormat {
    /// One line of text each (ANSI colour only when stderr is a terminal).
    Text,
    /// One JSON object each, for log pipelines.
    Json,
}

#[derive(Subcommand)]
enum EnvCommand {
    /// List the environments.
    List,
    /// Print an environment's interface descriptor as JSON (or validate a descriptor file).
    Describe {
        /// Env id (see `dycot env list`), or a descriptor `.json` file to validate and print.
        env: String,
    },
    /// Replay a recorded reference trajectory and compare step by step.
    Replay {
        /// A golden trajectory file (shared/golden/*.json).
        file: PathBuf,
        /// Print the report as JSON.
        #[arg(long)]
        json: bool,
    },
}

#[derive(Subcommand)]
enum LlmCommand {
    /// Send one short prompt and print the answer, tokens/s and latency.
    Ping {
        /// Backend.
        #[arg(long, value_enum, default_value = "embedded")]
        backend: dycot::llm::config::BackendKind,
        /// Base URL of the server.
        #[arg(long)]
        url: Option<String>,
        /// Model (default: the first of the code pool); for the embedded backend, a GGUF file to load.
        #[arg(long)]
        model: Option<String>,
        /// Transcript for the replay backend.
        #[arg(long)]
        replay: Option<PathBuf>,
        /// Per-request timeout in seconds.
        #[arg(long, default_value_t = 120.0)]
        timeout: f64,
    },
}

#[derive(Subcommand)]
enum ServeCommand {
    /// Print the hex SHA-256 of a token, as a tenants file's `token_sha256` holds it.
    HashToken {
        /// The token.
        token: String,
    },
}

#[derive(Subcommand)]
enum RewardCommand {
    /// Print the generated prelude (typed accessors) that snippets for an env compile against.
    Prelude {
        /// Env id, or a descriptor `.json` file for an env described at run time.
        #[arg(long)]
        env: String,
        /// Language.
        #[arg(long, value_parser = ["rust", "as"], default_value = "rust")]
        lang: String,
    },
    /// Compile a snippet, run it on random-policy and adversarial transitions, report.
    Check {
        /// The snippet file (.rs for Rust, .ts/.as for AssemblyScript).
        file: PathBuf,
        /// Env id, or a descriptor `.json` file (then synthetic transitions sampled from its ranges replace the random policy).
        #[arg(long)]
        env: String,
        /// Snippet language (default: from the file extension).
        #[arg(long, value_parser = ["rust", "as"])]
        lang: Option<String>,
        /// Random-policy transitions to evaluate.
        #[arg(long, default_value_t = 4096)]
        transitions: usize,
        /// Seed of the envs and the random policy.
        #[arg(long, default_value_t = 0, value_parser = parse_seed, allow_negative_numbers = true)]
        seed: u64,
        /// Print one JSON object (`ok`, `error.kind`, statistics).
        #[arg(long)]
        json: bool,
        /// Security testing: compile without the token scanner, so the OS jail alone must hold.
        /// Refused unless the jail is active.
        #[arg(long)]
        skip_scan: bool,
    },
}

/// Seeds are unsigned 64-bit integers; say so instead of clap's generic message.
fn parse_seed(s: &str) -> Result<u64, String> {
    s.trim()
        .parse::<u64>()
        .map_err(|_| format!("`{s}` is not a seed: seeds are unsigned integers from 0 to {}", u64::MAX))
}

/// Environment steps: a whole number of at least 1.
fn parse_steps(s: &str) -> Result<u64, String> {
    match s.trim().parse::<u64>() {
        Ok(n) if n >= 1 => Ok(n),
        Ok(_) => Err("at least 1 step is needed".into()),
        Err(_) => Err(format!("`{s}` is not a number of steps: a whole number of at least 1")),
    }
}

fn parse_positive(s: &str) -> Result<usize, String> {
    match s.trim().parse::<usize>() {
        Ok(n) if n >= 1 => Ok(n),
        _ => Err(format!("`{s}` must be a whole number of at least 1")),
    }
}

fn run(cli: Cli) -> Result<ExitCode> {
    match cli.command {
        Command::Fuzz { file, env, lang, time, execs, seed, corpus, policy, no_coverage, replay, json } => {
            fuzz_command(FuzzArgs { file, env, lang, time, execs, seed, corpus, policy, no_coverage, replay, json })
        }
        Command::Serve { command: Some(ServeCommand::HashToken { token }), .. } => {
            println!("{}", dycot::serve::tenants::hash_token(&token));
            Ok(ExitCode::SUCCESS)
        }
        Command::Serve { command: None, listen, tenants, data_dir, config, log_format } => {
            let mut cfg = match &config {
                Some(p) => dycot::serve::ServeConfig::load(p)?,
                None => dycot::serve::ServeConfig::default(),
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
            let opts = dycot::serve::ServeOptions {
                config: cfg,
                tenants,
                data_dir,
                local_token: std::env::var("DYCOT_SERVE_TOKEN").ok().filter(|t| !t.is_empty()),
            };
            let rt = tokio::runtime::Builder::new_multi_thread().enable_all().build()?;
            rt.block_on(dycot::serve::serve(opts))?;
            Ok(ExitCode::SUCCESS)
        }
        Command::Doctor { json, purpose } => {
            let r = doctor::diagnose(purpose);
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
            let text = dycot::untrusted::read_text(&file, 256 << 20)?;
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
            let d = check::env_descriptor(&env)?;
            let mut cfg = match &config {
                Some(p) => train_cli::load_config(p)?,
                None => dycot::ppo::PpoConfig::default(),
            };
            if let Some(s) = steps {
                cfg.total_timesteps = s;
            }
            if let Some(s) = seed {
                cfg.seed = s;
            }
            let out = out.unwrap_or_else(|| train_cli::default_out(&d.id, cfg.seed));
            dycot::outdir::claim(&out, &dycot::outdir::TRAINING, force)?;
            Ok(match train_cli::train(d, reward.as_deref(), cfg, &out, json)? {
                train_cli::TrainEnd::Completed => ExitCode::SUCCESS,
                train_cli::TrainEnd::RewardFailed => ExitCode::FAILURE,
                // 128 + SIGINT, what a shell reports for a process an interrupt ended.
                train_cli::TrainEnd::Interrupted => ExitCode::from(130),
            })
        }
        Command::Run {
            env,
            method,
            llm,
            url,
            replay,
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
            quiet,
            force,
        } => {
            use dycot::search::{self, Method, RunConfig, RunOptions};
            let (cfg, dir, resume) = match resume {
                Some(dir) => {
                    // Where requests go is the caller's: the run's own config.toml keeps the rest.
                    let mut cfg = RunConfig::default();
                    if let Some(b) = llm {
                        cfg.llm.backend = b;
                    }
                    cfg.llm.url = url;
                    cfg.llm.replay = replay;
                    (cfg, dir, true)
                }
                None => {
                    let mut cfg = match &config {
                        Some(p) => RunConfig::load(p)?,
                        None => RunConfig::default(),
                    };
                    if let Some(e) = env {
                        cfg.env = check::env_descriptor(&e)?.id.clone();
                    }
                    if let Some(m) = method {
                        cfg.search.method = m;
                    }
                    if let Some(l) = &lang {
                        cfg.search.lang = Lang::parse(l).expect("clap validated");
                    }
                    if let Some(s) = fuzz_seconds {
                        cfg.search.fuzz_seconds = s;
                    }
                    if no_fuzz {
                        cfg.search.fuzz_seconds = 0.0;
                    }
                    if let Some(b) = llm {
                        cfg.llm.backend = b;
                    }
                    if url.is_some() {
                        cfg.llm.url = url;
                    }
                    if replay.is_some() {
                        cfg.llm.replay = replay;
                    }
                    if let Some(v) = iterations {
                        cfg.search.iterations = v;
                    }
                    if matches!(cfg.search.method, Method::ZeroShot | Method::Human) {
                        if let Some(v) = iterations.filter(|v| *v != 1) {
                            bail!("--iterations {v}: the {} baseline runs one iteration", cfg.search.method.as_str());
                        }
                        cfg.search.iterations = 1;
                    }
                    if let Some(v) = candidates {
                        cfg.search.candidates = v;
                    }
                    if let Some(v) = train_steps {
                        cfg.search.train_steps = v;
                    }
                    if let Some(v) = seed {
                        cfg.search.seed = v;
                    }
                    if let Some(m) = mode {
                        cfg.search.mode = m;
                    }
                    if fixed_temperature.is_some() {
                        cfg.search.fixed_temperature = fixed_temperature;
                    }
                    if fixed_model.is_some() {
                        cfg.search.fixed_model = fixed_model;
                    }
                    let dir = out.unwrap_or_else(|| {
                        PathBuf::from(format!("runs/{}-{}-{}", cfg.env, cfg.search.method.as_str(), cfg.search.seed))
                    });
                    (cfg, dir, false)
                }
            };
            let threads = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(2).max(2);
            let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(threads).enable_all().build()?;
            if !resume {
                // Before the directory exists: a server that does not answer fails once, here.
                rt.block_on(search::preflight::check(&cfg))?;
                dycot::outdir::claim(&dir, &dycot::outdir::RUN, force)?;
            }
            let opts =
                RunOptions { dir: dir.clone(), resume, verbose: !quiet, iterations: iterations.filter(|_| resume) };
            let state = rt.block_on(async {
                tokio::select! {
                    r = search::run(cfg, opts) => r.map(Some),
                    _ = tokio::signal::ctrl_c() => Ok(None),
                }
            });
            let Some(state) = state? else {
                let _ = writeln!(std::io::stderr(), "\n{}", search::interrupted_message(&dir));
                // The trainings and generations still running on other threads end with the process.
                std::process::exit(130);
            };
            let o = dycot::report::Outcomes::of(&state);
            let fitness = |b: &search::Candidate| b.fitness().map_or("-".into(), |f| format!("{f:.2}"));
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
        Command::Render { env, policy, seed, out, frames, force } => {
            train_cli::render(env.as_deref(), policy.as_deref(), seed, &out, frames.as_deref().map(|d| (d, force)))?;
            Ok(ExitCode::SUCCESS)
        }
        Command::Report { dir, out } => {
            let (cfg, state) = dycot::report::load(&dir)?;
            let out = out.unwrap_or_else(|| dir.join("report.html"));
            let html = dycot::report::html(&state, &cfg, dycot::report::episode_gif(&dir).as_deref());
            dycot_interface::files::write_replacing(&out, html.as_bytes(), 0o644)
                .with_context(|| format!("writing {}", out.display()))?;
            println!("{}", out.display());
            Ok(ExitCode::SUCCESS)
        }
        Command::Compare { dirs, json } => {
            let rows = dirs.iter().map(|d| dycot::report::compare_row(d)).collect::<Result<Vec<_>>>()?;
            if json {
                println!("{}", serde_json::to_string_pretty(&rows)?);
            } else {
                print!("{}", dycot::report::compare_table(&rows));
            }
            Ok(ExitCode::SUCCESS)
        }
        Command::Llm { command: LlmCommand::Ping { backend, url, model, replay, timeout } } => {
            use dycot::llm::{
                config::{BackendKind, LlmConfig},
                Message, Request, Role,
            };
            let mut cfg = LlmConfig { backend, url, replay, timeout_s: timeout, attempts: 1, ..LlmConfig::default() };
            // The embedded backend's model is a GGUF file: `--model` names one to load.
            if cfg.backend == BackendKind::Embedded {
                if let Some(m) = model.as_deref().filter(|m| std::path::Path::new(m).is_file()) {
                    cfg.model_path = Some(PathBuf::from(m));
                }
            }
            let client = cfg.client(None)?;
            let model = match (model, client.backend()) {
                (Some(m), dycot::llm::Backend::Embedded(e)) if m != e.name() && cfg.model_path.is_none() => {
                    bail!("--model `{m}`: no such GGUF file; the embedded backend's default model is `{}`", e.name())
                }
                (_, dycot::llm::Backend::Embedded(e)) => e.name().to_string(),
                (Some(m), dycot::llm::Backend::Replay(r)) if !r.models().contains(&m) => {
                    bail!("--model `{m}`: the transcript has no answers of it; it has: {}", r.models().join(", "))
                }
                (Some(m), _) => m,
                (None, _) => cfg.pools.code[0].clone(),
            };
            let mut req = Request::new(
                Role::Ping,
                &model,
                vec![Message::user("Reply with one short sentence: what is a reward function?")],
            );
            req.max_tokens = 48;
            req.tag.stage = "ping".into();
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
            train_cli::eval(env.as_deref(), &policy, episodes, seed, json)?;
            if let Some(gif) = render {
                train_cli::render(env.as_deref(), Some(&policy), seed, &gif, None)?;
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
            let opts = check::CheckOptions { transitions, seed, ..Default::default() };
            let compiler = if skip_scan { Compiler::default().skip_scan() } else { Compiler::default() };
            let r = check::check(&compiler, &sandbox, &snippet, d, opts);
            if json {
                println!("{}", serde_json::to_string_pretty(&r.to_json())?);
            } else {
                print!("{}", check::render(&r));
            }
            Ok(if r.ok { ExitCode::SUCCESS } else { ExitCode::FAILURE })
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
            let _ = writeln!(std::io::stderr(), "error: {}", check::escape_controls(&format!("{e:#}"), true));
            ExitCode::from(2)
        }
    }
}

/// A `POST /v1/rewards/{id}/evaluate` body, as `--replay` reads it.
#[derive(serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct EvaluateBody {
    transitions: Vec<dycot::fuzz::Transition>,
}

struct FuzzArgs {
    file: PathBuf,
    env: String,
    lang: Option<String>,
    time: Option<f64>,
    execs: Option<u64>,
    seed: u64,
    corpus: Option<PathBuf>,
    policy: Option<PathBuf>,
    no_coverage: bool,
    replay: Option<PathBuf>,
    json: bool,
}

fn fuzz_command(a: FuzzArgs) -> Result<ExitCode> {
    use dycot::fuzz;
    let usage = |kind: &str, message: String| -> Result<ExitCode> {
        if a.json {
            println!("{}", serde_json::json!({"ok": false, "error": {"kind": kind, "message": message}}));
        } else {
            eprintln!("error: {}", check::escape_controls(&message, true));
        }
        Ok(ExitCode::from(2))
    };
    let d = match check::env_descriptor(&a.env) {
        Ok(d) => d,
        Err(e) => return usage(e.kind, e.message),
    };
    let snippet = match check::read_snippet(&a.file, a.lang.as_deref().map(|l| Lang::parse(l).expect("clap validated")))
    {
        Ok(s) => s,
        Err(e) => return usage(e.kind, e.message),
    };
    let sandbox = check::default_sandbox()?;
    let compiled = match Compiler::default().compile(&snippet, d) {
        Ok(c) => c,
        Err(e) => {
            if a.json {
                let mut v = serde_json::json!({"ok": false, "error": e});
                v["error"]["message"] = e.to_string().into();
                println!("{v}");
            } else {
                eprintln!("error: {}", check::show(&e));
            }
            return Ok(ExitCode::from(2));
        }
    };
    let module = match sandbox.load(&compiled, d) {
        Ok(m) => m,
        Err(e) => return usage(e.kind(), e.to_string()),
    };
    let policy = match &a.policy {
        None => None,
        Some(p) => match train_cli::policy_file(p)
            .map_err(|e| e.to_string())
            .and_then(|p| dycot::ppo::checkpoint::load(&p).map_err(|e| e.to_string()))
        {
            Ok(pol) if pol.env == d.id => Some(std::sync::Arc::new(pol)),
            Ok(pol) => return usage("usage", format!("{}: a policy for `{}`, not `{}`", p.display(), pol.env, d.id)),
            Err(e) => return usage("checkpoint", e),
        },
    };
    if let Some(path) = &a.replay {
        let text = match read_bounded(path, 64 << 20) {
            Ok(t) => t,
            Err(e) => return usage("io", e),
        };
        let input: fuzz::Input = match serde_json::from_str::<fuzz::Finding>(&text) {
            Ok(f) => match f.input {
                Some(i) => i,
                None => {
                    return usage(
                        "invalid_input",
                        "this finding has no input to replay (reward hacking is about whole policies; fuzz again)"
                            .into(),
                    )
                }
            },
            Err(_) => match serde_json::from_str::<fuzz::Input>(&text) {
                Ok(i) => i,
                Err(e) => match serde_json::from_str::<EvaluateBody>(&text) {
                    Ok(b) => fuzz::Input::Episode(b.transitions),
                    Err(_) => {
                        return usage(
                            "invalid_input",
                            format!("{}: not a finding, a transition or an evaluate request: {e}", path.display()),
                        )
                    }
                },
            },
        };
        return match fuzz::replay(&module, d, &input) {
            Err(e) => usage("invalid_input", e),
            Ok(None) => {
                println!(
                    "{}",
                    if a.json {
                        serde_json::json!({"ok": true, "reproduced": false}).to_string()
                    } else {
                        "does not reproduce".into()
                    }
                );
                Ok(ExitCode::SUCCESS)
            }
            Ok(Some(why)) => {
                println!(
                    "{}",
                    if a.json {
                        serde_json::json!({"ok": false, "reproduced": true, "detail": why}).to_string()
                    } else {
                        format!("reproduces: {}", check::escape_controls(&why, false))
                    }
                );
                Ok(ExitCode::FAILURE)
            }
        };
    }
    let budget = match (a.time, a.execs) {
        (_, Some(n)) => fuzz::Budget::Executions(n),
        (Some(t), None) if t.is_finite() && t > 0.0 && t <= 86_400.0 => {
            fuzz::Budget::Time(std::time::Duration::from_secs_f64(t))
        }
        (Some(t), None) => return usage("usage", format!("--time {t}: seconds between 0 and 86400")),
        (None, None) => fuzz::Budget::Time(std::time::Duration::from_secs(10)),
    };
    let guidance = if a.no_coverage { fuzz::Guidance::Random } else { fuzz::Guidance::Coverage };
    let opts = fuzz::Options { budget, seed: a.seed, guidance, hacking_probe: true, policy, stop_on_finding: false };
    let report = match fuzz::fuzz(&sandbox, &compiled, d, &opts) {
        Ok(r) => r,
        Err(e) => return usage(e.kind(), e.to_string()),
    };
    let dir = a.corpus.clone().unwrap_or_else(|| {
        let name = a.file.file_name().map_or_else(|| "snippet".into(), |n| n.to_string_lossy().into_owned());
        PathBuf::from("runs/fuzz").join(name)
    });
    if !report.findings.is_empty() {
        if a.corpus.is_none() {
            // The default place is below the working directory: no link planted there
            // (`runs`, `runs/fuzz`, the snippet's directory) is followed.
            let name = dir.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
            dycot_interface::files::Dir::create(Path::new("runs"))
                .map_err(dycot_interface::files::ReadError::Io)
                .and_then(|runs| runs.sub("fuzz", 0o755))
                .and_then(|fuzz| fuzz.sub(&name, 0o755))
                .with_context(|| format!("creating {} (a link there is not followed)", dir.display()))?;
        }
        std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
        for f in &report.findings {
            let name = format!("{}-{}.json", f.kind.as_str(), f.class);
            replace_file(&dir, &name, &serde_json::to_string_pretty(f)?)?;
            if let Some(input) = &f.input {
                // The same input as a body `POST /v1/rewards/{id}/evaluate` accepts.
                let request = serde_json::json!({ "transitions": input.transitions() });
                replace_file(&dir, &name.replace(".json", ".request.json"), &serde_json::to_string_pretty(&request)?)?;
            }
        }
    }
    if a.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        println!(
            "{} transitions in {:.1} s ({:.0}/s), {} of {} edges, {} inputs in the corpus; reference: {}",
            report.executions,
            report.seconds,
            report.executions as f64 / report.seconds.max(1e-9),
            report.coverage.edges_hit,
            report.coverage.edges_total,
            report.corpus,
            report.reference
        );
        for f in &report.findings {
            let line = f.line.map(|l| format!(" (line {l})")).unwrap_or_default();
            println!("{} [{}]{line}: {}", f.kind.as_str(), f.class, check::escape_controls(&f.detail, false));
        }
        if !report.findings.is_empty() {
            println!("findings saved in {}", check::escape_controls(&dir.display().to_string(), false));
        }
    }
    Ok(if report.ok { ExitCode::SUCCESS } else { ExitCode::FAILURE })
}

/// Writes `dir/name` as a new file renamed into place: whatever stood at that name (a symlink
/// someone planted in a shared corpus directory) is replaced, never written through.
fn replace_file(dir: &std::path::Path, name: &str, text: &str) -> Result<()> {
    let path = dir.join(name);
    dycot_interface::files::write_replacing(&path, text.as_bytes(), 0o644)
        .with_context(|| format!("writing {}", path.display()))
}

/// Reads a regular file of at most `cap` bytes of UTF-8 text.
fn read_bounded(path: &std::path::Path, cap: u64) -> std::result::Result<String, String> {
    let bytes = dycot_interface::files::read_file(path, cap).map_err(|e| format!("{}: {e}", path.display()))?;
    String::from_utf8(bytes).map_err(|_| format!("{}: not UTF-8", path.display()))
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
