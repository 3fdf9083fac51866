//! What `dycot run`'s flags set over a run config (a file's, or the defaults).

use std::path::PathBuf;

use dycot_engine::Lang;
use dycot_interface::InvalidSettings;
use dycot_llm::config::BackendKind;

use super::{Method, ModeChoice, RunConfig};

/// Settings given on the command line; each one given replaces the config's.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Overrides {
    /// `--env` (an id, an alias such as `CartPole-v1`, or a gymnasium env `gym:<id>`).
    pub env: Option<String>,
    /// `--descriptor`: the descriptor file of a `gym:<id>` env.
    pub descriptor: Option<PathBuf>,
    /// `--method`.
    pub method: Option<Method>,
    /// `--lang`.
    pub lang: Option<Lang>,
    /// `--fuzz-seconds`.
    pub fuzz_seconds: Option<f64>,
    /// `--no-fuzz` (wins over `--fuzz-seconds`).
    pub no_fuzz: bool,
    /// `--llm`.
    pub backend: Option<BackendKind>,
    /// `--url`.
    pub url: Option<String>,
    /// `--replay`.
    pub replay: Option<PathBuf>,
    /// `--model-file`.
    pub model_file: Option<PathBuf>,
    /// `--iterations` (the `zero-shot` and `human` baselines run exactly one).
    pub iterations: Option<u32>,
    /// `--candidates`.
    pub candidates: Option<u32>,
    /// `--train-steps`.
    pub train_steps: Option<u64>,
    /// `--seed`.
    pub seed: Option<u64>,
    /// `--mode`.
    pub mode: Option<ModeChoice>,
    /// `--fixed-temperature`.
    pub fixed_temperature: Option<f64>,
    /// `--fixed-model`.
    pub fixed_model: Option<String>,
}

impl Overrides {
    /// `cfg` with these settings in place; an unknown env or an iteration count a one-shot
    /// baseline cannot run is refused (the rest is checked by [`RunConfig::validate`]).
    pub fn apply(self, mut cfg: RunConfig) -> Result<RunConfig, InvalidSettings> {
        if let Some(p) = self.descriptor {
            cfg.gym.descriptor = Some(p);
            cfg.gym = cfg.gym.absolute();
        }
        if let Some(e) = self.env.as_ref().filter(|e| crate::gym::is_gym(e)) {
            cfg.env = e.clone();
        } else if let Some(e) = self.env {
            let d = dycot_envs::descriptor(&e).ok_or_else(|| {
                InvalidSettings::one(format!(
                    "unknown env `{}`; known: {}",
                    dycot_envs::shown_id(&e),
                    dycot_envs::ids().join(", ")
                ))
            })?;
            cfg.env = d.id.clone();
        }
        let s = &mut cfg.search;
        if let Some(m) = self.method {
            s.method = m;
        }
        if let Some(l) = self.lang {
            s.lang = l;
        }
        if let Some(v) = self.fuzz_seconds {
            s.fuzz_seconds = v;
        }
        if self.no_fuzz {
            s.fuzz_seconds = 0.0;
        }
        if let Some(v) = self.iterations {
            s.iterations = v;
        }
        if matches!(s.method, Method::ZeroShot | Method::Human) {
            if let Some(v) = self.iterations.filter(|v| *v != 1) {
                return Err(InvalidSettings::one(format!(
                    "--iterations {v}: the {} baseline runs one iteration",
                    s.method.as_str()
                )));
            }
            s.iterations = 1;
        }
        if let Some(v) = self.candidates {
            s.candidates = v;
        }
        if let Some(v) = self.train_steps {
            s.train_steps = v;
        }
        if let Some(v) = self.seed {
            s.seed = v;
        }
        if let Some(m) = self.mode {
            s.mode = m;
        }
        if self.fixed_temperature.is_some() {
            s.fixed_temperature = self.fixed_temperature;
        }
        if self.fixed_model.is_some() {
            s.fixed_model = self.fixed_model;
        }
        if let Some(b) = self.backend {
            cfg.llm.backend = b;
        }
        if self.url.is_some() {
            cfg.llm.url = self.url;
        }
        if self.replay.is_some() {
            cfg.llm.replay = self.replay;
        }
        if self.model_file.is_some() {
            cfg.llm.model_path = self.model_file;
        }
        Ok(cfg)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flags_replace_what_they_name_and_keep_the_rest() {
        let base = RunConfig::default();
        let o = Overrides {
            env: Some("CartPole-v1".into()),
            candidates: Some(2),
            no_fuzz: true,
            fuzz_seconds: Some(5.0),
            ..Overrides::default()
        };
        let cfg = o.apply(base.clone()).unwrap();
        assert_eq!(cfg.env, "cartpole");
        assert_eq!((cfg.search.candidates, cfg.search.fuzz_seconds), (2, 0.0));
        assert_eq!(cfg.search.iterations, base.search.iterations);
        assert_eq!(Overrides::default().apply(base.clone()).unwrap().search.seed, base.search.seed);
    }

    #[test]
    fn one_shot_baselines_run_one_iteration_and_unknown_envs_are_named() {
        let human = Overrides { method: Some(Method::Human), ..Overrides::default() };
        assert_eq!(human.apply(RunConfig::default()).unwrap().search.iterations, 1);
        let e = Overrides { method: Some(Method::ZeroShot), iterations: Some(3), ..Overrides::default() }
            .apply(RunConfig::default())
            .unwrap_err()
            .to_string();
        assert!(e.contains("--iterations 3") && e.contains("one iteration"), "{e}");
        let e = Overrides { env: Some("\u{1b}[2Jpong".into()), ..Overrides::default() }
            .apply(RunConfig::default())
            .unwrap_err()
            .to_string();
        assert!(e.contains("unknown env") && !e.contains('\u{1b}'), "{e}");
    }
}
