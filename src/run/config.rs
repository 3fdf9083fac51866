//! What a run is configured with: `run.toml`'s `[search]`, `[ppo]` and `[llm]` tables, and the
//! options of one `dycot run`.

use std::path::{Path, PathBuf};

use dycot_interface::untrusted::FileError;
use dycot_interface::InvalidSettings;

use super::RunError;
use serde::{Deserialize, Serialize};

use super::Method;
use crate::controllers::{SelectorConfig, Strategy, TemperatureConfig};
use crate::executor::ray::ActiveJobs;
use crate::executor::{ExecutorChoice, ExecutorConfig};
use dycot_engine::Lang;
use dycot_llm::config::LlmConfig;
use dycot_ppo::PpoConfig;

/// The configured mode: `auto` is structured on the embedded backend, free-form elsewhere.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum ModeChoice {
    /// Structured for the embedded backend, free-form for servers.
    Auto,
    /// Always structured.
    Structured,
    /// Always free-form.
    #[value(alias = "free_form")]
    FreeForm,
}

/// What a reward-hacking finding of the fuzzer does to a candidate.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum HackingPolicy {
    /// To Repair with the finding; not trained unless the repair fixes it.
    #[default]
    Repair,
    /// Trained anyway; the finding goes to the Analysis as feedback.
    Train,
}

/// Search settings (the `[search]` table of a run config).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SearchConfig {
    /// The method.
    pub method: Method,
    /// Iterations of the loop.
    pub iterations: u32,
    /// Candidates sampled per iteration (K).
    pub candidates: u32,
    /// PPO environment steps per candidate.
    pub train_steps: u64,
    /// Seed of sampling, selection and training.
    pub seed: u64,
    /// The language the LLM writes rewards in (`rust` or `as`); structured mode writes Rust.
    pub lang: Lang,
    /// Repair attempts per failing candidate.
    pub repair_attempts: u32,
    /// Structured or free-form stages.
    pub mode: ModeChoice,
    /// A free-form candidate that still fails after its repairs is regenerated in structured mode.
    pub fallback_structured: bool,
    /// Switches the temperature controller off (ablation).
    pub fixed_temperature: Option<f64>,
    /// Switches model selection off: every stage uses this model (ablation).
    pub fixed_model: Option<String>,
    /// Eureka's sampling temperature.
    pub eureka_temperature: f64,
    /// Transitions of the random-policy smoke check.
    pub smoke_transitions: usize,
    /// Seconds `dycot fuzz` spends on each candidate that passed the smoke check (it stops at
    /// the first finding); 0 switches the fuzzer off.
    pub fuzz_seconds: f64,
    /// What a reward-hacking finding does: `repair` (the candidate goes to Repair and is not
    /// trained unless the repair fixes it) or `train` (it is trained; the finding is feedback).
    pub fuzz_hacking: HackingPolicy,
    /// The least trajectory alignment a reward needs (Kendall τ-b between its returns and the
    /// env's fitness over scripted, random and constant-action episodes, in [−1, 1]): below
    /// it the fuzzer reports a `misaligned` reward-hacking finding, which `fuzz_hacking`
    /// handles; −1 (the default) turns the check off, [`crate::fuzz::ALIGNMENT_FLOOR`] is the
    /// fuzzer's own. On the default CartPole run (seeds 0–4) the floor at 0.3 solved no more
    /// seeds than none: the small model's repairs rarely fix what it blocks.
    pub alignment_floor: f64,
    /// Structured candidates: before fuzzing, the host scores every choice of component signs
    /// (2^K, from the components' returns in the alignment's episodes, no model call) by
    /// Kendall τ-b against the env's fitness and reverses the intents of the best choice when
    /// it ranks the episodes at least [`crate::search::SIGN_MARGIN`] better than the model's
    /// own (envs with a scripted policy only); off (the default): the model's intents are
    /// kept. On the default CartPole run (seeds 0–9) it trained 93 candidates instead of 73,
    /// at a mean fitness of 290 instead of 249, but solved 4 seeds instead of 5.
    pub sign_search: bool,
    /// Train iteration k's candidates on a seed drawn from `seed` and k (the paper randomises
    /// training seeds per iteration); off: every training uses `seed`.
    pub train_seed_per_iteration: bool,
    /// Think on every iteration, as the paper's loop does (its decomposition first, the
    /// previous Analysis after it in the Code prompt); off: Think on the first iteration only,
    /// later ones start from the previous Analysis.
    pub think_every_iteration: bool,
    /// Think again (a fresh plan, at iteration k's temperature and seed) when the previous
    /// iteration trained no candidate, so a plan whose every reward failed is not followed
    /// again; off (the default): a later iteration keeps the plan it was given.
    pub rethink_unproductive_plan: bool,
    /// A reward that fails during PPO training (a trap, exhausted fuel or memory, an invalid
    /// output at step N) goes to Repair with that failure, using the repairs it has left, and
    /// is trained again if the repair fixes it; off: the failed training is the result.
    pub repair_after_training: bool,
    /// Token budgets of the stages.
    pub think_tokens: u32,
    /// Token budget of one Code or Repair answer.
    pub code_tokens: u32,
    /// Token budget of an Analysis answer.
    pub analysis_tokens: u32,
    /// Concurrent trainings (default: the machine's parallelism).
    pub train_threads: Option<usize>,
    /// Model selection strategy.
    pub strategy: Strategy,
    /// Algorithm 2 settings.
    pub temperature: TemperatureConfig,
    /// Algorithm 1 settings.
    pub selector: SelectorConfig,
    /// Prompt template directory (default `prompts/`).
    pub prompts: Option<PathBuf>,
}

impl Default for SearchConfig {
    fn default() -> Self {
        SearchConfig {
            method: Method::Dycot,
            iterations: 3,
            candidates: 4,
            train_steps: 20_000,
            seed: 0,
            lang: Lang::Rust,
            repair_attempts: 2,
            mode: ModeChoice::Auto,
            fallback_structured: true,
            fixed_temperature: None,
            fixed_model: None,
            eureka_temperature: 1.0,
            smoke_transitions: 512,
            fuzz_seconds: 1.0,
            fuzz_hacking: HackingPolicy::Repair,
            alignment_floor: -1.0,
            sign_search: false,
            train_seed_per_iteration: false,
            think_every_iteration: false,
            rethink_unproductive_plan: false,
            repair_after_training: true,
            think_tokens: 400,
            code_tokens: 256,
            analysis_tokens: 450,
            train_threads: None,
            strategy: Strategy::Performance,
            temperature: TemperatureConfig::default(),
            selector: SelectorConfig::default(),
            prompts: None,
        }
    }
}

/// A whole run's configuration, as written to `config.toml`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RunConfig {
    /// Env id.
    pub env: String,
    /// The search.
    pub search: SearchConfig,
    /// PPO settings of every candidate's training (`total_timesteps` comes from `search.train_steps`).
    /// A `[ppo]` table sets the keys it names over [`run_ppo_default`].
    #[serde(deserialize_with = "ppo_over_run_default")]
    pub ppo: PpoConfig,
    /// LLM backend and pools.
    pub llm: LlmConfig,
    /// Where the trainings run.
    pub executor: ExecutorConfig,
    /// How a gymnasium env (`env = "gym:<id>"`) is run: its descriptor file, the interpreter.
    pub gym: crate::gym::GymSettings,
}

impl Default for RunConfig {
    fn default() -> Self {
        RunConfig {
            env: "cartpole".into(),
            search: SearchConfig::default(),
            ppo: run_ppo_default(),
            llm: LlmConfig::default(),
            executor: ExecutorConfig::default(),
            gym: crate::gym::GymSettings::default(),
        }
    }
}

/// The PPO settings of a run that sets none: the appendix's PPO with what its budget of 20k
/// steps per candidate needs to judge a reward rather than PPO's luck (measured with
/// `examples/ppo_settings`): observations and rewards normalised by running statistics (SB3's
/// `VecNormalize`; a model-written reward's scale is arbitrary), 512-step rollouts (40 updates
/// instead of 10), evaluation every 5000 steps, the best checkpoint's policy kept, and that
/// policy judged on 10 held-out test episodes.
pub fn run_ppo_default() -> PpoConfig {
    PpoConfig {
        n_steps: 512,
        normalize_obs: true,
        normalize_reward: true,
        eval_freq: 5_000,
        keep_best: true,
        test_episodes: 10,
        ..PpoConfig::default()
    }
}

/// A `[ppo]` table as the keys it sets over [`run_ppo_default`], so a table naming one key
/// keeps the run's other defaults rather than the PPO crate's.
fn ppo_over_run_default<'de, D: serde::Deserializer<'de>>(d: D) -> Result<PpoConfig, D::Error> {
    use serde::de::Error;
    // TOML values, not JSON ones: they hold NaN and infinities, which validation must see.
    let set = toml::Table::deserialize(d)?;
    let mut merged = match toml::Value::try_from(run_ppo_default()) {
        Ok(toml::Value::Table(t)) => t,
        _ => return Err(D::Error::custom("the run's PPO defaults do not serialise as a table")),
    };
    merged.extend(set);
    PpoConfig::deserialize(toml::Value::Table(merged)).map_err(|e| D::Error::custom(one_line(&e)))
}

/// toml's error about one value of the `[ppo]` table on one line, the key it is about after
/// what was expected (`invalid type: string …, expected usize (in `n_steps`)`), where a file
/// error's sanitiser keeps it; toml itself puts it on a line of its own.
fn one_line(e: &toml::de::Error) -> String {
    let key = e.to_string().strip_prefix(e.message()).map(|k| k.trim().to_string()).unwrap_or_default();
    let named = key.strip_prefix("in `").and_then(|k| k.strip_suffix('`')).filter(|k| {
        (1..=48).contains(&k.len())
            && k.bytes().all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b == b'_' || b == b'.')
    });
    match named {
        Some(k) => format!("{} (in `{k}`)", e.message().trim_end()),
        None => e.message().trim_end().to_string(),
    }
}

impl RunConfig {
    /// Reads a config from TOML; unknown keys are errors naming the key.
    pub fn from_toml(text: &str) -> Result<Self, RunError> {
        let c: RunConfig = dycot_interface::untrusted::toml("run config", text).map_err(FileError::from)?;
        let c = c.canonical();
        c.validate()?;
        Ok(c)
    }

    /// Reads a config file a person named (`--config run.toml`); a relative `gym.descriptor`
    /// is taken from the file's directory.
    pub fn load(path: &Path) -> Result<Self, RunError> {
        let mut c: RunConfig =
            dycot_interface::untrusted::read_toml(path, dycot_interface::untrusted::MAX_CONFIG_BYTES)?;
        // A descriptor named in the file is found from the file's directory.
        if let (Some(d), Some(base)) = (&c.gym.descriptor, path.parent()) {
            c.gym.descriptor = Some(base.join(d));
        }
        c.gym = c.gym.absolute();
        let c = c.canonical();
        c.validate().map_err(|e| e.within(path.display()))?;
        Ok(c)
    }

    /// Reads the `config.toml` of the run directory `dir`, which is hostile input: bounded,
    /// no link followed, errors without its bytes.
    pub fn load_in(dir: &Path) -> Result<Self, RunError> {
        use super::dir::RunFile;
        let c: RunConfig = RunFile::Config.read_toml(dir).map_err(|e| {
            if e.is_not_found() {
                RunError::Directory(format!(
                    "{} is not a run directory: it has no config.toml ({})",
                    dir.display(),
                    crate::outdir::what_is(dir)
                ))
            } else {
                RunError::File(e)
            }
        })?;
        c.validate().map_err(|e| e.within(RunFile::Config.shown(dir)))?;
        Ok(c)
    }

    /// The env named by its canonical id (`cartpole` for `CartPole-v1`).
    fn canonical(mut self) -> Self {
        if let Some(d) = dycot_envs::descriptor(&self.env).filter(|_| !crate::gym::is_gym(&self.env)) {
            self.env = d.id.clone();
        }
        self
    }

    /// Checks the values make sense.
    pub fn validate(&self) -> Result<(), InvalidSettings> {
        if crate::gym::is_gym(&self.env) {
            self.gym.validate(&self.env).map_err(|e| InvalidSettings::one(e.to_string()))?;
            if self.executor.kind != crate::executor::ExecutorKind::Local {
                return Err(InvalidSettings::one(format!(
                    "`{}` is stepped by an env worker on this machine: its trainings run with executor `local`",
                    dycot_envs::shown_id(&self.env)
                )));
            }
        } else if dycot_envs::descriptor(&self.env).is_none() {
            return Err(InvalidSettings::one(format!(
                "unknown env `{}` (known: {})",
                dycot_envs::shown_id(&self.env),
                dycot_envs::ids().join(", ")
            )));
        }
        let s = &self.search;
        if s.iterations == 0 || s.candidates == 0 || s.train_steps == 0 {
            return Err(InvalidSettings::one(
                "search.iterations, search.candidates and search.train_steps must be at least 1",
            ));
        }
        if !(-1.0..=1.0).contains(&s.alignment_floor) {
            return Err(InvalidSettings::one(format!(
                "search.alignment_floor must lie in [-1, 1] (-1: no alignment check), got {}",
                s.alignment_floor
            )));
        }
        if let Some(t) = s.fixed_temperature {
            if !(0.0..=2.0).contains(&t) {
                return Err(InvalidSettings::one(format!(
                    "search.fixed_temperature must lie in [0, 2] (0: greedy), got {t}"
                )));
            }
        }
        if !(s.eureka_temperature > 0.0 && s.eureka_temperature <= 2.0) {
            return Err(InvalidSettings::one(format!(
                "search.eureka_temperature must lie in (0, 2], got {}",
                s.eureka_temperature
            )));
        }
        if !(s.fuzz_seconds.is_finite() && (0.0..=600.0).contains(&s.fuzz_seconds)) {
            return Err(InvalidSettings::one(format!(
                "search.fuzz_seconds must lie in [0, 600] (0: no fuzzing), got {}",
                s.fuzz_seconds
            )));
        }
        s.temperature.validate().map_err(|e| e.within("[search.temperature]"))?;
        s.selector.validate().map_err(|e| e.within("[search.selector]"))?;
        self.ppo.validate().map_err(|e| e.within("ppo"))?;
        self.llm.validate().map_err(|e| InvalidSettings::one(format!("[llm]: {e}")))?;
        self.executor.validate()?;
        Ok(())
    }
}

/// Options of one `dycot run`.
#[derive(Debug, Clone, Default)]
pub struct RunOptions {
    /// Run directory.
    pub dir: PathBuf,
    /// Continue the run in `dir`: its `config.toml` wins, except where requests go (the LLM
    /// backend, URL, transcript, key and model file), which stays the caller's.
    pub resume: bool,
    /// Print progress to stderr.
    pub verbose: bool,
    /// With `resume`: the run's new number of iterations (at least those it has), which
    /// continues a finished run.
    pub iterations: Option<u32>,
    /// With `resume`: where the trainings run now, instead of the recorded `[executor]`.
    pub executor: Option<ExecutorChoice>,
    /// With `resume`: the env named again (`--env`). A run on a gymnasium env resumes only
    /// when it is: stepping it runs that env's code, which a run directory does not choose.
    pub env: Option<String>,
    /// The cluster jobs the run has submitted and not seen end (the `ray` executor), for the
    /// caller to stop on Ctrl-C.
    pub active_jobs: ActiveJobs,
    /// Where a person's notes for the Analysis come from (`--human-feedback`, the dashboard);
    /// `None`: nobody is asked (notes recorded in the run are still reused).
    pub human: Option<crate::human::Feedback>,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn run_configs_refuse_unknown_keys_and_bad_values() {
        let c = RunConfig::from_toml("env = \"cartpole\"\n[search]\niterations = 2\nmethod = \"zero-shot\"\n").unwrap();
        assert_eq!((c.search.iterations, c.search.method), (2, Method::ZeroShot));
        assert!(RunConfig::from_toml("[search]\niteratons = 2\n").unwrap_err().to_string().contains("run config"));
        assert!(RunConfig::from_toml("env = \"pong\"\n").is_err());
        assert!(RunConfig::from_toml("[search]\ncandidates = 0\n").is_err());
        let round = RunConfig::from_toml(&toml::to_string(&RunConfig::default()).unwrap()).unwrap();
        assert_eq!(round, RunConfig::default());
    }

    #[test]
    fn a_ppo_table_sets_its_keys_over_the_runs_ppo_defaults() {
        let c = RunConfig::from_toml("[ppo]\nkeep_best = false\ntest_episodes = 0\n").unwrap();
        assert_eq!(c.ppo, PpoConfig { keep_best: false, test_episodes: 0, ..run_ppo_default() });
        assert_eq!((c.ppo.eval_freq, c.ppo.n_steps, c.ppo.normalize_reward), (5_000, 512, true));
        let c = RunConfig::from_toml("[ppo]\neval_freq = 1000\npatience = 5\n").unwrap();
        assert_eq!((c.ppo.eval_freq, c.ppo.patience), (1_000, Some(5)));
        let e = RunConfig::from_toml("[ppo]\nkeep_bset = true\n").unwrap_err().to_string();
        assert!(e.contains("keep_bset"), "{e}");
        let e = RunConfig::from_toml("[ppo]\nn_steps = \"512\"\n").unwrap_err().to_string();
        assert!(e.contains("expected usize (in `n_steps`)") && !e.contains("\\n") && !e.contains('\n'), "{e}");
        assert!(RunConfig::from_toml("[ppo]\neval_freq = \"often\"\n").is_err());
        for bad in ["clip_range_vf = nan", "clip_range_vf = -0.2", "ent_coef = inf", "patience = 0"] {
            let key = bad.split(' ').next().unwrap();
            let e = RunConfig::from_toml(&format!("[ppo]\n{bad}\n")).unwrap_err().to_string();
            assert!(e.contains(key), "{bad}: {e}");
        }
        let e = RunConfig::from_toml("[ppo]\ntest_episodes = 2\ntest_seed = 1000000\n").unwrap_err().to_string();
        assert!(e.contains("include evaluation seed 1000000"), "{e}");
    }
}
