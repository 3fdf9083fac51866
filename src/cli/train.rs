//! `dycot train` and `dycot eval`: train a policy on an env's built-in reward or a sandboxed
//! snippet, write the learning curve, checkpoint and summary; evaluate a checkpoint.

use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use dycot_engine::Compiler;
use dycot_envs::EnvDescriptor;
use indicatif::{ProgressBar, ProgressStyle};
use serde::Serialize;

use dycot_ppo::{self, checkpoint, PpoConfig, RewardSource};

// Output to stdout is fallible here: std's `println!` panics when stdout is closed
// (`dycot train ... | head -1`); this one returns the error (`BrokenPipe`), which `main` turns
// into a quiet exit.
macro_rules! println {
    ($($t:tt)*) => {
        writeln!(std::io::stdout().lock(), $($t)*)?
    };
}

/// Writes a whole output file, replacing (never writing through) what stood at its name.
fn write_file(path: &Path, bytes: &[u8]) -> Result<()> {
    dycot_interface::files::write_replacing(path, bytes, 0o644).with_context(|| format!("writing {}", path.display()))
}

/// Reads a PPO config from TOML; unknown keys are errors that name the key.
pub(crate) fn load_config(path: &Path) -> Result<PpoConfig> {
    let cfg: PpoConfig = dycot_interface::untrusted::read_toml(path, dycot_interface::untrusted::MAX_CONFIG_BYTES)?;
    cfg.validate().map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    Ok(cfg)
}

/// Compiles and loads a snippet file as a reward source for `env`.
pub(crate) fn reward_from_file(file: &Path, env: &'static EnvDescriptor) -> Result<RewardSource> {
    let snippet = dycot::check::read_snippet(file, None)?;
    let compiled =
        Compiler::default().compile(&snippet, env).map_err(|e| anyhow::anyhow!("{}: {e}", file.display()))?;
    let module = dycot_ppo::smoke::default_sandbox()?
        .load(&compiled, env)
        .map_err(|e| anyhow::anyhow!("{}: {e}", file.display()))?;
    Ok(RewardSource::Module(module))
}

/// What `dycot train --json` prints and `summary.json` holds: the training's summary and
/// where it was written.
#[derive(Debug, Serialize)]
pub(crate) struct Summary {
    /// The training.
    #[serde(flatten)]
    pub train: dycot_ppo::TrainSummary,
    /// Output directory.
    pub out: String,
}

/// How `dycot train` ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum TrainEnd {
    /// The whole budget was trained.
    Completed,
    /// The reward module failed; training stopped at that step.
    RewardFailed,
    /// An interrupt stopped it; what existed was saved.
    Interrupted,
}

/// Runs `dycot train` and says how it ended.
pub(crate) fn train(
    env: &'static EnvDescriptor,
    reward_file: Option<&Path>,
    cfg: PpoConfig,
    out: &Path,
    json: bool,
) -> Result<TrainEnd> {
    let reward = match reward_file {
        Some(f) => reward_from_file(f, env)?,
        None => RewardSource::Builtin,
    };
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let created = |name: &str| {
        dycot_interface::files::create_replacing(&out.join(name), 0o644)
            .with_context(|| format!("creating {}", out.join(name).display()))
    };
    write_file(&out.join("config.toml"), toml::to_string(&cfg)?.as_bytes())?;
    let mut jsonl = created("curve.jsonl")?;
    let tb = dycot_interface::files::Dir::open(out)
        .and_then(|d| d.sub("tb", 0o755))
        .map_err(|e| anyhow::anyhow!("creating {}: {e}", out.join("tb").display()))?;
    // The TensorBoard log: its first failure is reported, and training goes on without it.
    let log = std::cell::RefCell::new((Some(dycot::tensorboard::EventLog::create(&tb, true)?), None));
    let logged = |write: &dyn Fn(&mut dycot::tensorboard::EventLog) -> Result<(), dycot::tensorboard::LogError>| {
        let mut l = log.borrow_mut();
        let (writer, failed) = &mut *l;
        if let Some(e) = writer.as_mut().and_then(|w| write(w).err()) {
            *writer = None;
            *failed = Some(e);
        }
    };
    let mut csv = created("curve.csv")?;
    writeln!(csv, "steps,fitness_mean,fitness_std,success_rate,shaped_return,wall_seconds")?;

    let bar = if json { ProgressBar::hidden() } else { ProgressBar::new(cfg.total_timesteps) };
    bar.set_style(
        ProgressStyle::with_template("{bar:40} {pos}/{len} steps  {per_sec}  ETA {eta}  {msg}").expect("template"),
    );
    // Without a terminal the bar does not draw: each checkpoint is a line on stderr instead.
    let lines = !json && !std::io::IsTerminal::is_terminal(&std::io::stderr());
    let total = cfg.total_timesteps;
    let mut io_error = None;
    let mut on_eval = |p: &dycot_ppo::EvalPoint, steps: u64| {
        bar.set_position(steps);
        let msg =
            format!("fitness {:.1} ± {:.1}, success {:.0}%", p.fitness_mean, p.fitness_std, 100.0 * p.success_rate);
        if lines {
            eprintln!("step {steps}/{total} ({:.0} s): {msg}", p.wall_seconds);
        }
        bar.set_message(msg);
        // Written as they happen, so a killed run keeps its curve.
        let line = serde_json::to_string(p).expect("point serialises");
        let row = format!(
            "{},{},{},{},{},{}",
            p.steps,
            p.fitness_mean,
            p.fitness_std,
            p.success_rate,
            p.shaped_return.map(|r| r.to_string()).unwrap_or_default(),
            p.wall_seconds
        );
        if let Err(e) = writeln!(jsonl, "{line}").and_then(|_| writeln!(csv, "{row}")).and_then(|_| jsonl.flush()) {
            io_error.get_or_insert(e);
        }
        logged(&|w| w.eval(p));
    };
    let interrupted = super::stop_on_first_interrupt();
    let watch = dycot_ppo::Watch {
        on_eval: &mut on_eval,
        on_update: &mut |u| {
            bar.set_position(u.steps);
            logged(&|w| w.update(u));
        },
        stop: Some(interrupted),
    };
    let (report, policy) = dycot_ppo::train_watched(env, &reward, &cfg, watch).map_err(|e| match e {
        dycot_ppo::CannotTrain::Settings(_) => anyhow::anyhow!("config: {e}"),
        e => anyhow::anyhow!("{e}"),
    })?;
    bar.finish_and_clear();
    if let Some(e) = io_error {
        bail!("writing the learning curve: {e}");
    }
    if let (_, Some(e)) = log.into_inner() {
        eprintln!("warning: {e}; the TensorBoard log stops there");
    }
    checkpoint::save(&policy, &out.join("policy.safetensors"))?;
    let reward_name = reward_file.map(|f| f.display().to_string()).unwrap_or_else(|| "builtin".into());
    let summary =
        Summary { train: dycot_ppo::TrainSummary::new(env, reward_name, &report), out: out.display().to_string() };
    write_file(&out.join("summary.json"), serde_json::to_string_pretty(&summary)?.as_bytes())?;
    if json {
        println!("{}", serde_json::to_string(&summary)?);
    } else {
        println!(
            "{} steps in {:.1} s ({:.0} steps/s); final fitness {} (the saved policy, after the update at step {}); success {}",
            summary.train.steps,
            summary.train.wall_seconds,
            summary.train.steps_per_second,
            summary.train.final_fitness.map(|f| format!("{f:.1}")).unwrap_or("-".into()),
            summary.train.policy_steps,
            summary.train.success_rate.map(|s| format!("{:.0}%", 100.0 * s)).unwrap_or("-".into()),
        );
        if let Some(t) = &report.test {
            println!(
                "held-out test of the saved policy: fitness {:.1} ± {:.1} over {} episodes (seeds {}..), success {:.0}%",
                t.fitness_mean,
                t.fitness_std,
                t.episodes,
                cfg.test_seed,
                100.0 * t.success_rate
            );
        }
        if let Some(f) = &report.error {
            println!("stopped at step {}: {}", f.step, dycot::check::show(&f.error));
        }
        if report.interrupted {
            println!(
                "interrupted at step {} of {}: saved the policy as last updated, with its evaluation",
                report.steps, cfg.total_timesteps
            );
        }
        println!("wrote {}", out.display());
    }
    Ok(if report.error.is_some() {
        TrainEnd::RewardFailed
    } else if report.interrupted {
        TrainEnd::Interrupted
    } else {
        TrainEnd::Completed
    })
}

/// Runs `dycot eval`.
pub(crate) fn eval(env_id: Option<&str>, policy_path: &Path, episodes: usize, seed: u64, json: bool) -> Result<()> {
    let policy_path = &policy_file(policy_path)?;
    let policy = checkpoint::load(policy_path)?;
    if let Some(id) = env_id {
        if dycot_envs::descriptor(id).map(|d| d.id.as_str()) != Some(policy.env.as_str()) {
            bail!("{} was trained on `{}`, not `{id}`", policy_path.display(), policy.env);
        }
    }
    let env = dycot_envs::descriptor(&policy.env).expect("checked at load");
    let fit = dycot_ppo::evaluate(env, &policy.model, &policy.norm, episodes.max(1), seed)?;
    let (mean, std) = dycot_ppo::stats::mean_std(&fit).expect("at least one episode");
    let success = fit.iter().filter(|f| **f >= env.success.fitness_threshold).count() as f64 / fit.len() as f64;
    if json {
        println!(
            "{}",
            serde_json::json!({ "env": env.id, "episodes": fit.len(), "fitness_mean": mean, "fitness_std": std, "success_rate": success, "fitness": fit })
        );
    } else {
        println!("{}: {} episodes, fitness {mean:.1} ± {std:.1}, success {:.0}%", env.id, fit.len(), 100.0 * success);
    }
    Ok(())
}

/// The checkpoint `path` names: the file itself, or in a directory, a training's
/// `policy.safetensors` or a run's best policy (`best/policy.safetensors`).
pub(crate) fn policy_file(path: &Path) -> Result<PathBuf> {
    if !path.is_dir() {
        return Ok(path.to_path_buf());
    }
    for candidate in [path.join("policy.safetensors"), path.join("best").join("policy.safetensors")] {
        if candidate.is_file() {
            return Ok(candidate);
        }
    }
    bail!(
        "{} is a directory without a policy ({}); give a policy.safetensors that `dycot train` or `dycot run` wrote",
        path.display(),
        dycot::outdir::what_is(path)
    )
}

/// The default output directory: `runs/train-<env>-<seed>`.
pub(crate) fn default_out(env: &str, seed: u64) -> PathBuf {
    PathBuf::from(format!("runs/train-{env}-{seed}"))
}

use dycot_ppo::render::{frame_size, render_episode};

/// Runs `dycot render` (and `eval --render`): writes the GIF and, with `frames_dir`, every
/// frame as PNG into that directory, claimed as [`outdir::FRAMES`](dycot::outdir::FRAMES)
/// (the flag is `--force`).
pub(crate) fn render(
    env_id: Option<&str>,
    policy_path: Option<&Path>,
    seed: u64,
    out: &Path,
    frames_dir: Option<(&Path, bool)>,
) -> Result<()> {
    if !out.extension().is_some_and(|e| e.eq_ignore_ascii_case("gif")) {
        bail!(
            "{} is not a .gif path: the episode is written as an animated GIF (use --frames DIR for PNG frames)",
            out.display()
        );
    }
    if let Some((dir, force)) = frames_dir {
        dycot::outdir::claim(dir, &dycot::outdir::FRAMES, force)?;
    }
    let policy_path = policy_path.map(policy_file).transpose()?;
    let policy = policy_path.as_deref().map(checkpoint::load).transpose()?;
    let env_id = env_id.map(|id| dycot_envs::descriptor(id).map_or(id, |d| d.id.as_str()));
    let id = match (&policy, env_id) {
        (Some(p), Some(id)) if p.env != id => {
            bail!("{} was trained on `{}`, not `{id}`", policy_path.as_deref().expect("some").display(), p.env)
        }
        (Some(p), _) => p.env.clone(),
        (None, Some(id)) => id.to_string(),
        (None, None) => bail!("pass --env or --policy"),
    };
    let env = dycot_envs::descriptor(&id).with_context(|| {
        format!("unknown env `{}` (known: {})", dycot_envs::shown_id(&id), dycot_envs::ids().join(", "))
    })?;
    let (frames, fitness) = render_episode(env, policy.as_ref(), seed, 200, frame_size(env));
    if let Some((dir, _)) = frames_dir {
        for (i, f) in frames.iter().enumerate() {
            f.save_png(&dir.join(format!("frame-{i:04}.png")))?;
        }
    }
    dycot_envs::render::save_gif(&frames, 4, out)?;
    println!(
        "{}: {} frames, episode fitness {fitness:.1} ({})",
        out.display(),
        frames.len(),
        if policy.is_some() { "policy" } else { "random actions" }
    );
    Ok(())
}
