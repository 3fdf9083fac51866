//! Rollouts in the real env: random play, each constant action and the scripted policy
//! through one persistent instance, as training feeds it.

use super::*;

impl Policy {
    pub(super) fn act(&mut self, d: &EnvDescriptor, rng: &mut ChaCha8Rng, t: u32, obs: &[f32], action: &mut [f32]) {
        match self {
            Policy::Random => d.action.sample(rng, action),
            Policy::Constant(c) => action.copy_from_slice(c),
            Policy::Scripted(f) => f(t, obs, action),
            Policy::Trained(p) => {
                let mut x = obs.to_vec();
                p.norm.obs(&mut x);
                let acted = p.model.act(&nalgebra::DMatrix::from_column_slice(x.len(), 1, &x), false, rng);
                p.model.env_action(acted.actions.as_slice(), action);
            }
        }
    }
}

/// Each constant action worth trying: every discrete action; for continuous spaces zero,
/// the lower and the upper bounds.
pub(super) fn constant_actions(d: &EnvDescriptor) -> Vec<Vec<f32>> {
    match &d.action {
        ActionSpace::Discrete { n, .. } => (0..*n).take(8).map(|k| vec![k as f32]).collect(),
        ActionSpace::Continuous { dims } => {
            let at = |pick: fn((f64, f64)) -> f64| {
                dims.iter().map(|f| pick(f.range.unwrap_or((-1.0, 1.0))) as f32).collect()
            };
            vec![at(|_| 0.0), at(|r| r.0), at(|r| r.1)]
        }
    }
}

impl Rollout {
    pub(super) fn new(
        d: &'static EnvDescriptor,
        seed: u64,
        trained: Option<&Arc<TrainedPolicy>>,
    ) -> Result<Rollout, dycot_envs::EnvError> {
        let mut policies = vec![Policy::Random];
        policies.push(match trained {
            Some(p) => Policy::Trained(p.clone()),
            None => Policy::Random,
        });
        for a in constant_actions(d).into_iter().take(3) {
            policies.push(Policy::Constant(a));
        }
        while policies.len() < SLOTS {
            match dycot_envs::policies::scripted(&d.id) {
                Some((_, p)) => policies.push(Policy::Scripted(p)),
                None => policies.push(Policy::Random),
            }
        }
        let layout = Layout::of(d);
        Ok(Rollout {
            venv: dycot_envs::vec_env(d, SLOTS, seed)?,
            policies,
            steps: vec![0; SLOTS],
            histories: vec![Vec::new(); SLOTS],
            inst: None,
            actions: vec![0.0; SLOTS * d.action_dim()],
            records: vec![0.0; SLOTS * layout.stride()],
        })
    }
}

impl Fuzzer<'_> {
    /// Steps the rollout envs for one batch and evaluates it in the persistent instance.
    pub(super) fn run_rollout(&mut self, r: &mut Rollout) -> Result<(), dycot_envs::EnvError> {
        let (d, layout) = (self.d, self.layout);
        let (ad, od, stride) = (d.action_dim(), d.obs_dim(), layout.stride());
        self.batch.clear();
        let mut records = Vec::with_capacity(BATCH * stride);
        for _ in 0..BATCH / SLOTS {
            for (i, p) in r.policies.iter_mut().enumerate() {
                p.act(
                    d,
                    &mut self.rng,
                    r.steps[i],
                    &r.venv.obs[i * od..(i + 1) * od],
                    &mut r.actions[i * ad..(i + 1) * ad],
                );
            }
            r.venv.step(&r.actions)?;
            dycot_ppo::reward::write_step_records(&layout, &r.venv, &r.actions, &mut r.records);
            records.extend_from_slice(&r.records);
            for i in 0..SLOTS {
                let f = r.venv.flags[i];
                r.steps[i] = if f.terminated || f.truncated { 0 } else { r.steps[i] + 1 };
            }
        }
        // Ranges reached, for fields without documented ranges.
        for rec in records.chunks_exact(stride) {
            let values =
                rec[layout.next_obs_offset()..layout.quantity_offset()].iter().chain(&rec[layout.quantity_offset()..]);
            for (range, v) in self.seen_ranges.iter_mut().zip(values) {
                if v.is_finite() {
                    *range = (range.0.min(*v), range.1.max(*v));
                }
            }
        }
        self.refresh_domains();
        for rec in records.chunks_exact(stride) {
            self.batch.push_record(rec);
        }
        self.executions += (records.len() / stride) as u64;
        let mut inst = match r.inst.take() {
            Some(i) => i,
            None => match self.exec.module.instantiate() {
                Ok(i) => i,
                Err(_) => return Ok(()),
            },
        };
        if inst.evaluate(&self.batch).is_ok() {
            if self.guided && self.exec.read(&mut inst) {
                self.harvest();
                if self.exec.novel(false) {
                    self.triage(&records);
                }
            }
            r.inst = Some(inst);
            for rec in records.chunks_exact(stride) {
                let h = &mut r.histories[rec[0] as usize];
                if rec[1] != 0.0 || h.len() >= MAX_HISTORY * stride {
                    h.clear();
                }
                h.extend_from_slice(rec);
            }
            return Ok(());
        }
        // Replay each slot's episode so far, then this batch's transitions, in order.
        let mut replay: Vec<f32> = r.histories.concat();
        replay.extend_from_slice(&records);
        let ts = self.transitions(&replay);
        self.failure(&ts);
        *r = Rollout::new(d, self.rng.random(), self.trained.as_ref())?;
        Ok(())
    }
}
