//! The environment interface and the vectorised runner.

use crate::render::Frame;
use crate::worker::protocol::Stepped;
use crate::worker::{EnvError, Worker};
use dycot_interface::{EnvDescriptor, TransitionFlags};

/// What one `step` returns besides the observation and quantities it writes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepOutcome {
    /// The env's built-in ("human") reward for this step.
    pub reward: f64,
    /// The episode ended by the task's own rule (failure or success).
    pub terminated: bool,
    /// The episode was cut by the step limit.
    pub truncated: bool,
}

/// A reinforcement-learning environment, deterministic given its seed and actions.
pub trait Env: Send {
    /// The interface descriptor (observation, action, quantities, task).
    fn descriptor(&self) -> &'static EnvDescriptor;

    /// Starts an episode. `Some(seed)` reseeds the env's generator; `None` continues it
    /// (gymnasium's semantics). Writes the first observation into `obs`.
    fn reset(&mut self, seed: Option<u64>, obs: &mut [f32]);

    /// Applies `action` (length `descriptor().action_dim()`), writes the next observation into
    /// `obs` and the named per-step quantities into `quantities`.
    fn step(&mut self, action: &[f32], obs: &mut [f32], quantities: &mut [f32]) -> StepOutcome;

    /// The task's true fitness of the current episode so far (at the end: of the episode).
    fn fitness(&self) -> f64;

    /// Steps taken in the current episode.
    fn elapsed_steps(&self) -> u32;

    /// Draws the current state into `frame` (sets its view; any size works).
    fn render(&self, frame: &mut Frame);
}

/// N environments stepped together with automatic reset.
///
/// Buffers are flat and row-major (`env * dim + i`). After `step`, `prev_obs` holds where each
/// transition started, `next_obs` the real observation it reached (also at episode end), and
/// `obs` where each env now stands (the reset observation after an episode ended).
///
/// The envs are this process's own ([`VecEnv::new`]: the built-in dynamics) or a batch stepped
/// by an env worker process ([`VecEnv::worker`]: a gymnasium env in Python); a worker's
/// failures come back as [`EnvError`]s, which local envs never return.
pub struct VecEnv {
    backend: Backend,
    descriptor: &'static EnvDescriptor,
    /// Current observations, the policy's input.
    pub obs: Vec<f32>,
    /// Observations the last step started from (its transitions' `obs`).
    pub prev_obs: Vec<f32>,
    /// Observations reached by the last step, before any auto-reset.
    pub next_obs: Vec<f32>,
    /// Per-step quantities of the last step.
    pub quantities: Vec<f32>,
    /// Built-in rewards of the last step.
    pub rewards: Vec<f64>,
    /// Flags of the last step's transitions.
    pub flags: Vec<TransitionFlags>,
    /// Fitness of each episode finished during the last step, with its env index.
    pub finished: Vec<(usize, f64)>,
    starts: Vec<bool>,
}

/// Where the envs of a [`VecEnv`] live.
enum Backend {
    /// In this process, stepped on the caller's thread or on a pool.
    Local { envs: Vec<Box<dyn Env>>, pool: Option<rayon::ThreadPool> },
    /// In an env worker process, one round trip per batched step.
    Worker(Box<Worker>),
}

/// One env's share of a batched step: the env, its action, and its next-observation, quantity
/// and observation slices.
type StepSlot<'a> = ((((&'a mut Box<dyn Env>, &'a [f32]), &'a mut [f32]), &'a mut [f32]), &'a mut [f32]);

impl VecEnv {
    /// Builds `n` envs with `make` and resets env `i` with seed `seed + i`.
    pub fn new(n: usize, seed: u64, mut make: impl FnMut() -> Box<dyn Env>) -> Self {
        assert!(n > 0, "a VecEnv needs at least one env");
        let envs: Vec<Box<dyn Env>> = (0..n).map(|_| make()).collect();
        let d = envs[0].descriptor();
        let mut v = VecEnv::with_buffers(d, n, Backend::Local { envs, pool: None });
        let od = d.obs_dim();
        if let Backend::Local { envs, .. } = &mut v.backend {
            for (i, env) in envs.iter_mut().enumerate() {
                env.reset(Some(seed.wrapping_add(i as u64)), &mut v.obs[i * od..(i + 1) * od]);
            }
        }
        v
    }

    /// The envs of `worker` (already started), reset with seeds `seed + i`.
    pub fn worker(mut worker: Worker, seed: u64) -> Result<Self, EnvError> {
        let (d, n) = (worker.descriptor(), worker.len());
        let mut obs = vec![0.0; n * d.obs_dim()];
        worker.reset_all(seed, &mut obs)?;
        let mut v = VecEnv::with_buffers(d, n, Backend::Worker(Box::new(worker)));
        v.obs = obs;
        Ok(v)
    }

    fn with_buffers(d: &'static EnvDescriptor, n: usize, backend: Backend) -> Self {
        VecEnv {
            descriptor: d,
            obs: vec![0.0; n * d.obs_dim()],
            prev_obs: vec![0.0; n * d.obs_dim()],
            next_obs: vec![0.0; n * d.obs_dim()],
            quantities: vec![0.0; n * d.quantity_dim()],
            rewards: vec![0.0; n],
            flags: vec![TransitionFlags { episode_start: true, terminated: false, truncated: false }; n],
            finished: Vec::new(),
            starts: vec![true; n],
            backend,
        }
    }

    /// Number of envs.
    pub fn len(&self) -> usize {
        self.starts.len()
    }

    /// Always false: a VecEnv holds at least one env.
    pub fn is_empty(&self) -> bool {
        false
    }

    /// The shared descriptor.
    pub fn descriptor(&self) -> &'static EnvDescriptor {
        self.descriptor
    }

    /// Steps local envs on `threads` worker threads (1 = on the caller's thread, the default).
    /// Results are identical to sequential stepping; it pays when a step costs microseconds
    /// (physics envs) or there are many envs. A worker's envs step in the worker.
    pub fn with_threads(mut self, threads: usize) -> Self {
        if let Backend::Local { pool, .. } = &mut self.backend {
            *pool = (threads > 1)
                .then(|| rayon::ThreadPoolBuilder::new().num_threads(threads).build().expect("a thread pool"));
        }
        self
    }

    /// Starts a new episode in env `i` (reseeded with `seed` if given) and marks its next
    /// transition as an episode start.
    pub fn reset_env(&mut self, i: usize, seed: Option<u64>) -> Result<(), EnvError> {
        let od = self.descriptor.obs_dim();
        let obs = &mut self.obs[i * od..(i + 1) * od];
        match &mut self.backend {
            Backend::Local { envs, .. } => envs[i].reset(seed, obs),
            Backend::Worker(w) => w.reset_one(i, seed, obs)?,
        }
        self.starts[i] = true;
        Ok(())
    }

    /// Steps every env with its slice of `actions` (row-major, `action_dim` per env).
    ///
    /// # Panics
    /// If `actions` does not hold one action per env.
    pub fn step(&mut self, actions: &[f32]) -> Result<(), EnvError> {
        let d = self.descriptor;
        let (od, ad, qd) = (d.obs_dim(), d.action_dim(), d.quantity_dim());
        assert_eq!(actions.len(), self.len() * ad, "one action per env");
        self.finished.clear();
        self.prev_obs.copy_from_slice(&self.obs);
        let results: Vec<Stepped> = match &mut self.backend {
            Backend::Worker(w) => w.step(actions, &mut self.next_obs, &mut self.obs, &mut self.quantities)?,
            Backend::Local { envs, pool } => {
                let one = |((((env, act), next), q), obs): StepSlot<'_>| {
                    let out = env.step(act, next, q);
                    let done = out.terminated || out.truncated;
                    let fitness = done.then(|| env.fitness());
                    if done {
                        env.reset(None, obs);
                    } else {
                        obs.copy_from_slice(next);
                    }
                    (out.reward, out.terminated, out.truncated, fitness)
                };
                let n = envs.len();
                let mut qs: Vec<&mut [f32]> = if qd == 0 {
                    (0..n).map(|_| &mut [][..]).collect()
                } else {
                    self.quantities.chunks_mut(qd).collect()
                };
                match pool {
                    None => envs
                        .iter_mut()
                        .zip(actions.chunks(ad))
                        .zip(self.next_obs.chunks_mut(od))
                        .zip(qs.iter_mut().map(|q| &mut **q))
                        .zip(self.obs.chunks_mut(od))
                        .map(one)
                        .collect(),
                    Some(pool) => {
                        use rayon::prelude::*;
                        let (next_obs, obs) = (&mut self.next_obs, &mut self.obs);
                        pool.install(|| {
                            envs.par_iter_mut()
                                .zip(actions.par_chunks(ad))
                                .zip(next_obs.par_chunks_mut(od))
                                .zip(qs.par_iter_mut().map(|q| &mut **q))
                                .zip(obs.par_chunks_mut(od))
                                .map(one)
                                .collect()
                        })
                    }
                }
            }
        };
        for (i, (reward, terminated, truncated, fitness)) in results.into_iter().enumerate() {
            self.rewards[i] = reward;
            self.flags[i] =
                TransitionFlags { episode_start: self.starts[i], terminated, truncated: truncated && !terminated };
            self.starts[i] = terminated || truncated;
            if let Some(f) = fitness {
                self.finished.push((i, f));
            }
        }
        Ok(())
    }
}
