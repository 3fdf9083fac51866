//! The command line's grammar: every command, its flags and their checks.

use std::path::PathBuf;

use clap::{Parser, Subcommand};
use dycot::doctor;

#[derive(Parser)]
#[command(name = "dycot", version, about = "DyCoT-RE: LLM-written reward functions, sandboxed in WebAssembly")]
pub(crate) struct Cli {
    /// Compile untrusted reward code WITHOUT the OS jail around the compiler (for kernels
    /// without Landlock; loudly logged). The default refuses to compile unjailed.
    #[arg(long, global = true)]
    pub(crate) unjailed: bool,
    #[command(subcommand)]
    pub(crate) command: Command,
}

#[derive(Subcommand)]
pub(crate) enum Command {
    /// Show each toolchain found (path, version, targets) or how to install what is missing.
    Doctor {
        /// Print the report as JSON.
        #[arg(long)]
        json: bool,
        /// What to judge the machine for (exit 0 when it is ready for that).
        #[arg(long = "for", value_enum, default_value = "all")]
        purpose: doctor::Purpose,
        /// Also ask the Ray cluster at this dashboard address (default: $RAY_ADDRESS, when set)
        /// for its Ray version and CPUs; an unreachable one given here fails the check.
        #[arg(long)]
        ray_address: Option<String>,
    },
    /// The paper's evaluation: run a grid of searches (envs × methods × seeds and the
    /// ablations), resumable cell by cell, and report its tables beside the paper's.
    Experiment {
        #[command(subcommand)]
        command: ExperimentCommand,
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
    Fuzz(FuzzArgs),
    /// Run one training shipped by `dycot run --executor ray` (what a Ray job runs on a cluster
    /// node): reads job.json and reward.wasm from --job-dir, validates the module, trains and
    /// prints its result lines.
    Worker {
        /// The job's working directory.
        #[arg(long, default_value = ".")]
        job_dir: PathBuf,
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
        #[command(flatten)]
        env: EnvArgs,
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
    Run(RunArgs),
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
    /// Watch runs in the browser: finished or running run directories, read from disk, side by
    /// side with `compare`'s table, updated live as their event logs grow. Prints `dashboard
    /// on http://…` and serves until Ctrl-C.
    Dashboard {
        /// Run directories.
        #[arg(required = true)]
        dirs: Vec<PathBuf>,
        /// Address to listen on (port 0 picks a free one); off loopback every request needs a
        /// token: $DYCOT_DASHBOARD_TOKEN, else one is made and printed.
        #[arg(long, default_value = "127.0.0.1:0")]
        listen: String,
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
pub(crate) enum LogFormat {
    /// One line of text each (ANSI colour only when stderr is a terminal).
    Text,
    /// One JSON object each, for log pipelines.
    Json,
}

#[derive(Subcommand)]
pub(crate) enum ExperimentCommand {
    /// Run every unfinished cell of a grid (each a `dycot run` into DIR/cells/<id>/), then
    /// write the report. Exit 0: all cells finished; 1: some failed; 130: stopped (Ctrl-C).
    Run {
        /// The grid file (`experiments/smoke.toml`, `laptop.toml`, `paper.toml`, or your own).
        grid: PathBuf,
        /// The experiment directory (run again with the same grid to continue it).
        #[arg(long)]
        out: PathBuf,
        /// Cells at once (default: the grid's `parallel`, else the machine's cores).
        #[arg(long)]
        parallel: Option<usize>,
        /// No line per cell on stderr.
        #[arg(long)]
        quiet: bool,
    },
    /// Write DIR/report/: index.html, and per table a CSV, the paper's CSV and Markdown.
    Report {
        /// The experiment directory.
        dir: PathBuf,
    },
}

#[derive(Subcommand)]
pub(crate) enum EnvCommand {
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
pub(crate) enum LlmCommand {
    /// Send one short prompt and print the answer, tokens/s and latency.
    Ping {
        /// Backend.
        #[arg(long, value_enum, default_value = "embedded")]
        backend: dycot_llm::config::BackendKind,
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
pub(crate) enum ServeCommand {
    /// Print the hex SHA-256 of a token, as a tenants file's `token_sha256` holds it.
    HashToken {
        /// The token.
        token: String,
    },
}

#[derive(Subcommand)]
pub(crate) enum RewardCommand {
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
    /// Compile a snippet and print its rewards and components for given transitions (JSON).
    Eval {
        /// The snippet file (.rs for Rust, .ts/.as for AssemblyScript).
        file: PathBuf,
        /// Env id, or a descriptor `.json` file.
        #[arg(long)]
        env: String,
        /// Snippet language (default: from the file extension).
        #[arg(long, value_parser = ["rust", "as"])]
        lang: Option<String>,
        /// The transitions: `{"transitions": [{"obs": [...], "action": [...], "next_obs": [...], ...}]}`,
        /// the body `POST /v1/rewards/{id}/evaluate` takes; evaluated in order in one fresh instance.
        #[arg(long)]
        transitions: PathBuf,
    },
}

/// Seeds are unsigned 64-bit integers; say so instead of clap's generic message.
pub(crate) fn parse_seed(s: &str) -> Result<u64, String> {
    s.trim()
        .parse::<u64>()
        .map_err(|_| format!("`{s}` is not a seed: seeds are unsigned integers from 0 to {}", u64::MAX))
}

/// Environment steps: a whole number of at least 1.
pub(crate) fn parse_steps(s: &str) -> Result<u64, String> {
    match s.trim().parse::<u64>() {
        Ok(n) if n >= 1 => Ok(n),
        Ok(_) => Err("at least 1 step is needed".into()),
        Err(_) => Err(format!("`{s}` is not a number of steps: a whole number of at least 1")),
    }
}

pub(crate) fn parse_positive(s: &str) -> Result<usize, String> {
    match s.trim().parse::<usize>() {
        Ok(n) if n >= 1 => Ok(n),
        _ => Err(format!("`{s}` must be a whole number of at least 1")),
    }
}

/// The env a command works on: a built-in id, or a gymnasium env with its descriptor and its
/// worker's step deadline.
#[derive(clap::Args)]
pub(crate) struct EnvArgs {
    /// Built-in env id, or a gymnasium env `gym:<id>` (with --descriptor).
    #[arg(long)]
    pub(crate) env: String,
    /// The descriptor file of a `gym:<id>` env.
    #[arg(long)]
    pub(crate) descriptor: Option<PathBuf>,
    /// Seconds one batched step of a `gym:<id>` env may take before its worker counts as
    /// hung (default 30).
    #[arg(long)]
    pub(crate) step_timeout: Option<f64>,
}

impl EnvArgs {
    /// The env's descriptor (a gymnasium env's read from its file).
    pub(crate) fn descriptor(&self) -> Result<&'static dycot_envs::EnvDescriptor, dycot::check::InputError> {
        dycot::check::env_or_gym(&self.env, self.descriptor.as_deref(), self.step_timeout)
    }
}

/// `dycot fuzz`'s arguments.
#[derive(clap::Args)]
pub(crate) struct FuzzArgs {
    /// The snippet file (`.rs`, `.ts`); with --replay, the snippet the finding is for.
    pub(crate) file: PathBuf,
    #[command(flatten)]
    pub(crate) env: EnvArgs,
    /// Snippet language (default: from the file extension).
    #[arg(long, value_parser = ["rust", "as", "assemblyscript"])]
    pub(crate) lang: Option<String>,
    /// Seconds to fuzz (default 10).
    #[arg(long, conflicts_with = "execs")]
    pub(crate) time: Option<f64>,
    /// Transitions to evaluate instead of a time budget.
    #[arg(long)]
    pub(crate) execs: Option<u64>,
    /// Seed.
    #[arg(long, default_value_t = 0, value_parser = parse_seed)]
    pub(crate) seed: u64,
    /// Where findings are saved, one JSON file each (default: runs/fuzz/<snippet file name>/).
    #[arg(long)]
    pub(crate) corpus: Option<PathBuf>,
    /// A trained policy (`dycot train`'s policy.safetensors) driving one rollout slot.
    #[arg(long)]
    pub(crate) policy: Option<PathBuf>,
    /// Plain random sampling instead of coverage guidance (the baseline).
    #[arg(long)]
    pub(crate) no_coverage: bool,
    /// Re-run one saved finding instead of fuzzing.
    #[arg(long)]
    pub(crate) replay: Option<PathBuf>,
    /// Print the report as one JSON object.
    #[arg(long)]
    pub(crate) json: bool,
}

/// `dycot run`'s arguments.
#[derive(clap::Args)]
pub(crate) struct RunArgs {
    /// Env id, or a gymnasium env `gym:<id>` (with --descriptor).
    #[arg(long, required_unless_present_any = ["resume", "config"])]
    pub(crate) env: Option<String>,
    /// The descriptor file of a `gym:<id>` env (`dycot.Descriptor.from_gymnasium(...).save(FILE)`).
    #[arg(long)]
    pub(crate) descriptor: Option<PathBuf>,
    /// The method (default dycot).
    #[arg(long, value_enum)]
    pub(crate) method: Option<dycot::run::Method>,
    /// LLM backend (default embedded).
    #[arg(long, value_enum)]
    pub(crate) llm: Option<dycot_llm::config::BackendKind>,
    /// Base URL of the LLM server.
    #[arg(long)]
    pub(crate) url: Option<String>,
    /// Transcript to answer from, for --llm replay.
    #[arg(long)]
    pub(crate) replay: Option<PathBuf>,
    /// The embedded model's GGUF file (default: the one the bootstrap fetched), as
    /// `llm.model_path`; needed again to resume a run that used one.
    #[arg(long)]
    pub(crate) model_file: Option<PathBuf>,
    /// Iterations of the loop.
    #[arg(long)]
    pub(crate) iterations: Option<u32>,
    /// Candidates per iteration (K).
    #[arg(long)]
    pub(crate) candidates: Option<u32>,
    /// PPO environment steps per candidate (at least 1).
    #[arg(long, value_parser = parse_steps)]
    pub(crate) train_steps: Option<u64>,
    /// Seed.
    #[arg(long, value_parser = parse_seed, allow_negative_numbers = true)]
    pub(crate) seed: Option<u64>,
    /// Stage mode (default auto: structured on the embedded backend, free-form on servers).
    #[arg(long, value_enum)]
    pub(crate) mode: Option<dycot::run::ModeChoice>,
    /// The language rewards are written in (default rust).
    #[arg(long, value_parser = ["rust", "as"])]
    pub(crate) lang: Option<String>,
    /// Seconds the fuzzer spends on each candidate that passed the smoke check (default 1).
    #[arg(long, conflicts_with = "no_fuzz")]
    pub(crate) fuzz_seconds: Option<f64>,
    /// No fuzzing of candidates before training.
    #[arg(long)]
    pub(crate) no_fuzz: bool,
    /// Ablation: no temperature controller, this temperature throughout.
    #[arg(long)]
    pub(crate) fixed_temperature: Option<f64>,
    /// Ablation: no model selection, this model for every stage.
    #[arg(long)]
    pub(crate) fixed_model: Option<String>,
    /// Run config as TOML (tables [search], [ppo], [llm]); flags override it.
    #[arg(long)]
    pub(crate) config: Option<PathBuf>,
    /// Run directory (default runs/<env>-<method>-<seed>).
    #[arg(long)]
    pub(crate) out: Option<PathBuf>,
    /// Write into a non-empty --out that holds no run (a finished run is never replaced).
    #[arg(long)]
    pub(crate) force: bool,
    /// Continue the run in this directory where it stopped, with its own config.toml; only
    /// --iterations (to continue a finished run further), --quiet, --env (the run's env named
    /// again; required for a gymnasium env, whose code a run directory does not choose), the
    /// person's options (--dashboard, --human-feedback, --feedback-timeout) and where requests
    /// go (--llm, --url, --replay, --model-file, --executor, --ray-address, --ray-worker: a run
    /// directory never chooses them) may go with it.
    #[arg(long, conflicts_with_all = ["descriptor", "config", "out", "method", "candidates", "train_steps", "seed", "mode", "lang", "fuzz_seconds", "no_fuzz", "fixed_temperature", "fixed_model", "force"])]
    pub(crate) resume: Option<PathBuf>,
    /// Where the trainings run: `local` (this machine, the default) or `ray` (one Ray job per
    /// training on the cluster at --ray-address, else $RAY_ADDRESS, else
    /// http://127.0.0.1:8265; a token in $RAY_AUTH_TOKEN). With --resume it replaces the
    /// run's recorded executor.
    #[arg(long, value_enum)]
    pub(crate) executor: Option<dycot::executor::ExecutorKind>,
    /// The Ray dashboard's address (`http://HEAD:8265`), for --executor ray.
    #[arg(long)]
    pub(crate) ray_address: Option<String>,
    /// How the cluster's nodes start dycot (default `dycot`, on their PATH), for --executor ray.
    #[arg(long)]
    pub(crate) ray_worker: Option<String>,
    /// Print only the final summary.
    #[arg(long)]
    pub(crate) quiet: bool,
    /// Serve this run's live dashboard at ADDR (default 127.0.0.1:0: a free loopback port),
    /// printed as `dashboard on http://…`; it closes with the run. An address off loopback
    /// needs a token on every request: $DYCOT_DASHBOARD_TOKEN, else one is made and printed.
    #[arg(long, value_name = "ADDR", num_args = 0..=1, default_missing_value = "127.0.0.1:0")]
    pub(crate) dashboard: Option<String>,
    /// After each iteration's trainings, wait for a person's note for its Analysis: on the
    /// dashboard's page with --dashboard (whose button also turns this on), else one line on
    /// the terminal. A note is kept in the run and reused by --resume without asking again.
    #[arg(long)]
    pub(crate) human_feedback: bool,
    /// Seconds to wait for a note before going on without one (default: wait for it).
    #[arg(long, value_name = "SECS", value_parser = parse_timeout)]
    pub(crate) feedback_timeout: Option<f64>,
}

/// A timeout in seconds: positive and finite.
pub(crate) fn parse_timeout(s: &str) -> Result<f64, String> {
    match s.trim().parse::<f64>() {
        Ok(t) if t.is_finite() && t > 0.0 && t <= 1e7 => Ok(t),
        _ => Err(format!("`{s}` is not a timeout: seconds above 0 (at most 10^7)")),
    }
}
