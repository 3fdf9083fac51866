//! A compiled reward from Python: compile in the jail, evaluate numpy batches with the GIL
//! released, check and fuzz.

use std::sync::{Arc, Mutex, OnceLock};
use std::time::Duration;

use dycot_engine::{
    CompiledReward, Compiler, Lang, Limits, RewardError, RewardInstance, RewardModule, Sandbox, Snippet,
    TransitionBatch,
};
use dycot_envs::EnvDescriptor;
use numpy::{PyArray1, PyArray2, PyArrayMethods, PyReadonlyArray1, PyReadonlyArray2, PyUntypedArrayMethods};
use pyo3::exceptions::{PyTypeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::PyDict;

use crate::descriptor::Descriptor;
use crate::errors::reward_error;

/// The process's compiler: jailed, caching modules in the default cache directory, with warm
/// AssemblyScript workers shared by every `Reward`.
fn compiler() -> &'static Compiler {
    static C: OnceLock<Compiler> = OnceLock::new();
    C.get_or_init(Compiler::default)
}

/// Most distinct limit sets whose sandbox (a wasmtime engine with its instance pool and epoch
/// thread) the process keeps; a `Reward` with yet other limits gets a sandbox of its own.
const MAX_SANDBOXES: usize = 8;

/// The sandbox for `limits`, shared by every `Reward` with the same limits.
fn sandbox(limits: Limits) -> Result<Arc<Sandbox>, RewardError> {
    static KEPT: Mutex<Vec<(Limits, Arc<Sandbox>)>> = Mutex::new(Vec::new());
    let mut kept = KEPT.lock().unwrap_or_else(|e| e.into_inner());
    if let Some((_, s)) = kept.iter().find(|(l, _)| *l == limits) {
        return Ok(s.clone());
    }
    let s = Arc::new(Sandbox::new(limits)?);
    if kept.len() < MAX_SANDBOXES {
        kept.push((limits, s.clone()));
    }
    Ok(s)
}

/// `limits=` (a dict; missing keys keep their defaults, unknown keys are an error) as
/// [`Limits`].
fn parse_limits(d: Option<&Bound<'_, PyDict>>) -> PyResult<Limits> {
    let mut l = Limits::default();
    let Some(d) = d else { return Ok(l) };
    for (k, v) in d.iter() {
        let key: String = k.extract().map_err(|_| PyTypeError::new_err("limits keys must be strings"))?;
        let positive = |what: &str| -> PyResult<u64> {
            let n: u64 = v
                .extract()
                .map_err(|_| PyValueError::new_err(format!("limits[{what:?}] must be a positive integer")))?;
            if n == 0 {
                return Err(PyValueError::new_err(format!("limits[{what:?}] must be at least 1")));
            }
            Ok(n)
        };
        match key.as_str() {
            "fuel_per_transition" => l.fuel_per_transition = if v.is_none() { None } else { Some(positive(&key)?) },
            "deadline_seconds" => {
                l.deadline = if v.is_none() {
                    None
                } else {
                    let s: f64 = v.extract()?;
                    if !(s.is_finite() && s > 0.0 && s <= 3600.0) {
                        return Err(PyValueError::new_err("limits['deadline_seconds'] must be in (0, 3600] or None"));
                    }
                    Some(Duration::from_secs_f64(s))
                }
            }
            "memory_bytes" => {
                let n = positive(&key)?;
                if n > 4 << 30 {
                    return Err(PyValueError::new_err("limits['memory_bytes'] is at most 4 GiB (wasm32)"));
                }
                l.memory_bytes = n as usize;
            }
            "max_wasm_stack" => {
                let n = positive(&key)?;
                if n > 1 << 20 {
                    return Err(PyValueError::new_err("limits['max_wasm_stack'] is at most 1 MiB (1048576)"));
                }
                l.max_wasm_stack = n as usize;
            }
            "max_batch" => {
                let n = positive(&key)?;
                if n > 1 << 24 {
                    return Err(PyValueError::new_err("limits['max_batch'] is at most 16777216"));
                }
                l.max_batch = n as usize;
            }
            "max_abs_output" => {
                let x: f32 = v.extract()?;
                if !(x.is_finite() && x > 0.0) {
                    return Err(PyValueError::new_err("limits['max_abs_output'] must be a positive finite number"));
                }
                l.max_abs_output = x;
            }
            other => {
                return Err(PyValueError::new_err(format!(
                    "unknown limit {other:?}; known: fuel_per_transition, deadline_seconds, memory_bytes, max_wasm_stack, max_batch, max_abs_output"
                )))
            }
        }
    }
    Ok(l)
}

/// What `evaluate` returns: the rewards `(n,)` and the components `(components, n)`.
type Columns<'py> = (Bound<'py, PyArray1<f32>>, Bound<'py, PyArray2<f32>>);

/// Rewards and component-major components, or the error with the transition it names.
type Evaluated = Result<(Vec<f32>, Vec<f32>), (RewardError, Option<usize>)>;

/// A reward snippet compiled in the jail and loaded in the sandbox, with one instance whose
/// `State` persists across `evaluate` calls.
#[pyclass(frozen, module = "dycot._native")]
pub(crate) struct Reward {
    env: Arc<EnvDescriptor>,
    snippet: Snippet,
    sandbox: Arc<Sandbox>,
    compiled: CompiledReward,
    module: RewardModule,
    instance: Mutex<RewardInstance>,
}

#[pymethods]
impl Reward {
    /// Compiles `code` (`lang` `"rust"` or `"as"`) for `descriptor` under `limits`.
    #[new]
    #[pyo3(signature = (code, descriptor, lang = "rust", limits = None))]
    fn new(
        py: Python<'_>,
        code: String,
        descriptor: &Descriptor,
        lang: &str,
        limits: Option<&Bound<'_, PyDict>>,
    ) -> PyResult<Self> {
        let lang = Lang::parse(lang)
            .ok_or_else(|| PyValueError::new_err(format!("unknown language {lang:?}; use \"rust\" or \"as\"")))?;
        let limits = parse_limits(limits)?;
        let env = descriptor.inner.clone();
        let snippet = Snippet { lang, source: code };
        let built = py.detach(|| -> Result<_, RewardError> {
            let sandbox = sandbox(limits)?;
            let compiled = compiler().compile(&snippet, &env)?;
            let module = sandbox.load(&compiled, &env)?;
            let instance = module.instantiate()?;
            Ok((sandbox, compiled, module, instance))
        });
        let (sandbox, compiled, module, instance) = built.map_err(|e| reward_error(py, &e, None))?;
        Ok(Reward { env, snippet, sandbox, compiled, module, instance: Mutex::new(instance) })
    }

    /// Component names, in output order.
    #[getter]
    fn components(&self) -> Vec<String> {
        self.module.components().to_vec()
    }

    /// The module's hash (its cache key).
    #[getter]
    fn wasm_hash(&self) -> &str {
        &self.compiled.hash
    }

    /// Whether the module came from the cache.
    #[getter]
    fn cache_hit(&self) -> bool {
        self.compiled.cache_hit
    }

    /// The descriptor the reward was compiled for.
    #[getter]
    fn descriptor(&self) -> Descriptor {
        Descriptor { inner: self.env.clone() }
    }

    /// The snippet's source.
    #[getter]
    fn code(&self) -> &str {
        &self.snippet.source
    }

    /// `"rust"` or `"as"`.
    #[getter]
    fn lang(&self) -> &'static str {
        self.snippet.lang.as_str()
    }

    /// Forgets every env slot's `State` (a fresh instance).
    fn reset(&self, py: Python<'_>) -> PyResult<()> {
        let fresh = py.detach(|| self.module.instantiate()).map_err(|e| reward_error(py, &e, None))?;
        *self.instance.lock().unwrap_or_else(|e| e.into_inner()) = fresh;
        Ok(())
    }

    /// Rewards and components (shape `(components, n)`) of `n` transitions given as
    /// C-contiguous float32 arrays: `obs` and `next_obs` `(n, obs_dim)`, `action`
    /// `(n, action_dim)`, `flags` `(n, 3)` (episode_start, terminated, truncated as 0/1),
    /// `quantities` `(n, quantity_dim)`, `env_index` int64 `(n,)`.
    #[allow(clippy::too_many_arguments)]
    fn evaluate<'py>(
        &self,
        py: Python<'py>,
        obs: PyReadonlyArray2<'py, f32>,
        action: PyReadonlyArray2<'py, f32>,
        next_obs: PyReadonlyArray2<'py, f32>,
        flags: PyReadonlyArray2<'py, f32>,
        quantities: PyReadonlyArray2<'py, f32>,
        env_index: PyReadonlyArray1<'py, i64>,
    ) -> PyResult<Columns<'py>> {
        let d = &*self.env;
        let n = obs.shape()[0];
        let shape = |name: &str, a: &[usize], want: usize| -> PyResult<()> {
            if a != [n, want] {
                return Err(PyValueError::new_err(format!("`{name}` has shape {a:?}; expected ({n}, {want})")));
            }
            Ok(())
        };
        shape("obs", obs.shape(), d.obs_dim())?;
        shape("next_obs", next_obs.shape(), d.obs_dim())?;
        shape("action", action.shape(), d.action_dim())?;
        shape("flags", flags.shape(), 3)?;
        shape("quantities", quantities.shape(), d.quantity_dim())?;
        if env_index.shape() != [n] {
            return Err(PyValueError::new_err(format!(
                "`env_index` has shape {:?}; expected ({n},)",
                env_index.shape()
            )));
        }
        let contiguous = |name: &str| PyValueError::new_err(format!("`{name}` must be C-contiguous"));
        let (o, a, no) = (
            obs.as_slice().map_err(|_| contiguous("obs"))?,
            action.as_slice().map_err(|_| contiguous("action"))?,
            next_obs.as_slice().map_err(|_| contiguous("next_obs"))?,
        );
        let (f, q, ix) = (
            flags.as_slice().map_err(|_| contiguous("flags"))?,
            quantities.as_slice().map_err(|_| contiguous("quantities"))?,
            env_index.as_slice().map_err(|_| contiguous("env_index"))?,
        );
        let rows = Rows { d, n, obs: o, action: a, next_obs: no, flags: f, quantities: q, env_index: ix };
        rows.check().map_err(PyValueError::new_err)?;
        let (layout, c) = (self.module.layout(), self.module.components().len());
        let result = py.detach(|| -> Evaluated {
            let mut inst = self.instance.lock().unwrap_or_else(|e| e.into_inner());
            // Records are written straight into guest memory: no intermediate batch.
            let evaluated = inst.input_mut(n).and_then(|mut records| {
                rows.write(layout, &mut records);
                let out = records.evaluate()?;
                let rewards: Vec<f32> = out.rewards().collect();
                let mut comps = vec![0f32; c * n];
                for i in 0..n {
                    for (k, v) in out.components(i).iter().enumerate() {
                        comps[k * n + i] = *v;
                    }
                }
                Ok((rewards, comps))
            });
            let failed = match evaluated {
                Ok(columns) => return Ok(columns),
                Err(e) => e,
            };
            // The failed instance is replaced: the object stays usable, its State starts over.
            if let Ok(fresh) = self.module.instantiate() {
                *inst = fresh;
            }
            let at = self.module.failing_transition(&failed, &rows.batch(layout));
            Err((failed, at))
        });
        let (rewards, comps) = result.map_err(|(e, at)| reward_error(py, &e, at))?;
        let comps = PyArray1::from_vec(py, comps).reshape([c, n])?;
        Ok((PyArray1::from_vec(py, rewards), comps))
    }

    /// The smoke check `dycot reward check --json` runs, as its JSON text.
    fn check(&self, py: Python<'_>) -> PyResult<String> {
        let report = py.detach(|| {
            dycot_ppo::smoke::check(compiler(), &self.sandbox, &self.snippet, &self.env, Default::default())
        });
        Ok(report.to_json().to_string())
    }

    /// Fuzzes the reward for `seconds` (or `executions` transitions) as `dycot fuzz --json`
    /// does, stopping at the first finding when `stop_on_finding`; returns its report as JSON
    /// text. Needs a built-in env (the fuzzer rolls it out).
    #[pyo3(signature = (seconds = 10.0, executions = None, seed = 0, coverage = true, policy = None, stop_on_finding = false))]
    #[allow(clippy::too_many_arguments)]
    fn fuzz(
        &self,
        py: Python<'_>,
        seconds: f64,
        executions: Option<u64>,
        seed: u64,
        coverage: bool,
        policy: Option<std::path::PathBuf>,
        stop_on_finding: bool,
    ) -> PyResult<String> {
        use dycot::fuzz;
        let env = dycot_envs::built_in(&self.env).ok_or_else(|| {
            PyValueError::new_err(format!(
                "fuzzing rolls out the env; `{}` is known only by its descriptor (use check() for it)",
                dycot_envs::shown_id(&self.env.id)
            ))
        })?;
        let budget = match executions {
            Some(0) => return Err(PyValueError::new_err("executions must be at least 1")),
            Some(n) => fuzz::Budget::Executions(n),
            None if seconds.is_finite() && seconds > 0.0 && seconds <= 86_400.0 => {
                fuzz::Budget::Time(Duration::from_secs_f64(seconds))
            }
            None => return Err(PyValueError::new_err(format!("seconds={seconds}: between 0 and 86400"))),
        };
        let policy = match policy {
            None => None,
            Some(p) => {
                let pol = dycot_ppo::checkpoint::load(&p)
                    .map_err(|e| PyValueError::new_err(format!("policy {}: {e}", p.display())))?;
                if pol.env != env.id {
                    return Err(PyValueError::new_err(format!(
                        "policy {}: trained on `{}`, not `{}`",
                        p.display(),
                        pol.env,
                        env.id
                    )));
                }
                Some(Arc::new(pol))
            }
        };
        let guidance = if coverage { fuzz::Guidance::Coverage } else { fuzz::Guidance::Random };
        let opts = fuzz::Options {
            budget,
            seed,
            guidance,
            hacking_probe: true,
            policy,
            stop_on_finding,
            ..Default::default()
        };
        let report = py.detach(|| fuzz::fuzz(&self.sandbox, &self.compiled, env, &opts));
        let report = report.map_err(|e| reward_error(py, &e, None))?;
        Ok(serde_json::to_string(&report).expect("a fuzz report serialises"))
    }
}

/// `n` transitions as the row-major columns Python passed (shapes already checked).
struct Rows<'a> {
    d: &'a EnvDescriptor,
    n: usize,
    obs: &'a [f32],
    action: &'a [f32],
    next_obs: &'a [f32],
    /// `(n, 3)`: episode_start, terminated, truncated.
    flags: &'a [f32],
    quantities: &'a [f32],
    env_index: &'a [i64],
}

impl Rows<'_> {
    /// Checks each value as the service checks a binary request: flags 0 or 1, env slots
    /// `0..=MAX_ENV_INDEX`, actions the env's space can produce
    /// ([`dycot_engine::transition::check_action`]).
    fn check(&self) -> Result<(), String> {
        let max = dycot_engine::abi::MAX_ENV_INDEX;
        if let Some((i, slot)) = self.env_index.iter().enumerate().find(|(_, s)| !(0..=max as i64).contains(s)) {
            return Err(format!("env_index[{i}] = {slot}: env slots are 0..={max}"));
        }
        if let Some(k) = self.flags.iter().position(|v| *v != 0.0 && *v != 1.0) {
            let name = ["episode_start", "terminated", "truncated"][k % 3];
            return Err(format!("{name}[{}] = {}: flags are 0 or 1", k / 3, self.flags[k]));
        }
        for (i, action) in self.action.chunks_exact(self.d.action_dim()).enumerate() {
            dycot_engine::transition::check_action(self.d, action).map_err(|e| format!("transition {i}: {e}"))?;
        }
        Ok(())
    }

    /// Writes the records into `dst` (`n × stride` words of `layout`, the layout of
    /// [`dycot_engine::abi::Layout::write_record`]: env slot and flags, obs, action, next obs,
    /// quantities), column by column: the flags are already the 0/1 words a record holds.
    fn write(&self, layout: dycot_engine::abi::Layout, dst: &mut [f32]) {
        let (od, ad, qd) = (self.d.obs_dim(), self.d.action_dim(), self.d.quantity_dim());
        let (o, a, no, q) =
            (layout.obs_offset(), layout.action_offset(), layout.next_obs_offset(), layout.quantity_offset());
        let rows = dst.chunks_exact_mut(layout.stride()).take(self.n);
        let cols = self
            .env_index
            .iter()
            .zip(self.flags.chunks_exact(3))
            .zip(self.obs.chunks_exact(od))
            .zip(self.action.chunks_exact(ad))
            .zip(self.next_obs.chunks_exact(od));
        for (i, (rec, ((((slot, flags), obs), action), next))) in rows.zip(cols).enumerate() {
            rec[0] = *slot as f32;
            rec[1..4].copy_from_slice(flags);
            rec[o..a].copy_from_slice(obs);
            rec[a..no].copy_from_slice(action);
            rec[no..q].copy_from_slice(next);
            rec[q..].copy_from_slice(&self.quantities[qd * i..qd * (i + 1)]);
        }
    }

    /// The records as a batch (to replay one that failed).
    fn batch(&self, layout: dycot_engine::abi::Layout) -> TransitionBatch {
        let mut words = vec![0f32; self.n * layout.stride()];
        self.write(layout, &mut words);
        let mut batch = TransitionBatch::new(layout);
        for rec in words.chunks_exact(layout.stride()) {
            batch.push_record(rec);
        }
        batch
    }
}
