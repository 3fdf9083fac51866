//! Where rewards come from: the env's built-in reward or a sandboxed reward module.
//!
//! [`Rewarder`] turns the transitions of one vectorised step into rewards. For a module it
//! owns the transition → record conversion: records are written straight into the guest's
//! input buffer (no intermediate batch), and the module is called once for all envs. Training,
//! `reward check` and anything else that scores live transitions go through it.

use dycot_engine::abi::Layout;
use dycot_engine::{RewardError, RewardInstance, RewardModule};
use dycot_envs::VecEnv;

/// Where training rewards come from.
#[derive(Clone)]
pub enum RewardSource {
    /// The env's built-in reward (the paper's "Human" baseline).
    Builtin,
    /// A sandboxed reward module, evaluated once per step over all envs.
    Module(RewardModule),
}

impl RewardSource {
    /// The module's component names (none for the built-in reward).
    pub fn components(&self) -> &[String] {
        match self {
            RewardSource::Builtin => &[],
            RewardSource::Module(m) => m.components(),
        }
    }

    /// A rewarder for one stream of steps: for a module, a fresh instance (its per-env
    /// `State` starts empty).
    pub fn rewarder(&self) -> Result<Rewarder, RewardError> {
        Ok(Rewarder {
            module: match self {
                RewardSource::Builtin => None,
                RewardSource::Module(m) => Some((m.instantiate()?, m.layout())),
            },
        })
    }
}

/// Scores the transitions of vectorised steps; see [`RewardSource::rewarder`].
pub struct Rewarder {
    module: Option<(RewardInstance, Layout)>,
}

impl Rewarder {
    /// Scores the transitions `venv`'s last step made with `actions` (the env actions, row
    /// major): calls `visit(i, reward, components)` for each env `i` in order. The built-in
    /// reward has no components. A trap or invalid output is the module's error; the
    /// instance is then unusable.
    pub fn score(
        &mut self,
        venv: &VecEnv,
        actions: &[f32],
        mut visit: impl FnMut(usize, f32, &[f32]),
    ) -> Result<(), RewardError> {
        let Some((inst, layout)) = self.module.as_mut() else {
            for (i, r) in venv.rewards.iter().enumerate() {
                visit(i, *r as f32, &[]);
            }
            return Ok(());
        };
        let n = venv.len();
        let out = {
            let mut input = inst.input_mut(n)?;
            write_step_records(layout, venv, actions, &mut input);
            input.evaluate()?
        };
        for i in 0..n {
            visit(i, out.reward(i), out.components(i));
        }
        Ok(())
    }

    /// Fuel the module's last call used, when fuel is metered (never for the built-in reward).
    pub fn last_fuel(&self) -> Option<u64> {
        self.module.as_ref().and_then(|(inst, _)| inst.last_fuel())
    }
}

/// Writes one record per env for the transitions `venv`'s last step made (pre-step
/// observation, `actions`, reached observation, quantities, flags) into `records`
/// (`venv.len()` records of `layout.stride()` words).
pub fn write_step_records(layout: &Layout, venv: &VecEnv, actions: &[f32], records: &mut [f32]) {
    let (od, ad, qd) = (layout.obs_dim, layout.action_dim, layout.quantity_dim);
    for (i, record) in records.chunks_exact_mut(layout.stride()).enumerate().take(venv.len()) {
        let at = |d: usize| i * d..(i + 1) * d;
        layout.write_record(
            record,
            i,
            venv.flags[i],
            &venv.prev_obs[at(od)],
            &actions[at(ad)],
            &venv.next_obs[at(od)],
            &venv.quantities[at(qd)],
        );
    }
}
