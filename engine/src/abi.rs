//! Guest ABI v1: the memory layout shared by the host and every reward module.
//! `guest-sdk/ABI.md` is the prose version of this file.

use dycot_interface::{EnvDescriptor, TransitionFlags};

/// The ABI version this host speaks; modules export it from `dycot_abi_version`.
pub const ABI_VERSION: i32 = 1;

/// Words before the observation in each transition record:
/// `env_index`, `episode_start`, `terminated`, `truncated` (all as `f32` numbers).
pub const HEADER_WORDS: usize = 4;

/// Largest `env_index` a transition may carry (an integer as `f32` in the record header,
/// exact far beyond it): the service and the fuzzer refuse larger ones, and modules may size
/// per-slot state by it.
pub const MAX_ENV_INDEX: usize = 4095;

/// Names of the functions a module must export, besides `memory`.
pub const REQUIRED_EXPORTS: &[&str] = &[
    "dycot_abi_version",
    "dycot_layout_hash",
    "dycot_component_count",
    "dycot_component_names",
    "dycot_component_names_len",
    "dycot_reserve",
    "dycot_output",
    "dycot_compute",
    "dycot_message",
    "dycot_message_len",
];

/// Size in bytes of the guest's message buffer (panic / abort text).
pub const MESSAGE_CAPACITY: usize = 1024;

/// Where each part of a transition record sits, in `f32` words.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Layout {
    /// Observation length.
    pub obs_dim: usize,
    /// Action length.
    pub action_dim: usize,
    /// Number of per-step quantities.
    pub quantity_dim: usize,
    /// FNV-1a hash of the descriptor's layout signature.
    pub hash: i64,
}

impl Layout {
    /// The layout of env `d`.
    pub fn of(d: &EnvDescriptor) -> Self {
        Layout {
            obs_dim: d.obs_dim(),
            action_dim: d.action_dim(),
            quantity_dim: d.quantity_dim(),
            hash: fnv1a(d.layout_signature().as_bytes()) as i64,
        }
    }

    /// Offset of the observation before the step.
    pub fn obs_offset(&self) -> usize {
        HEADER_WORDS
    }

    /// Offset of the action.
    pub fn action_offset(&self) -> usize {
        HEADER_WORDS + self.obs_dim
    }

    /// Offset of the observation after the step.
    pub fn next_obs_offset(&self) -> usize {
        self.action_offset() + self.action_dim
    }

    /// Offset of the per-step quantities.
    pub fn quantity_offset(&self) -> usize {
        self.next_obs_offset() + self.obs_dim
    }

    /// Words per transition record.
    pub fn stride(&self) -> usize {
        self.quantity_offset() + self.quantity_dim
    }

    /// Writes one transition as a record into `dst` (`stride` words), e.g. straight into guest
    /// memory from `RewardInstance::input_mut`. Panics when a slice does not match the layout.
    #[allow(clippy::too_many_arguments)]
    pub fn write_record(
        &self,
        dst: &mut [f32],
        env_index: usize,
        flags: TransitionFlags,
        obs: &[f32],
        action: &[f32],
        next_obs: &[f32],
        quantities: &[f32],
    ) {
        assert!(
            dst.len() == self.stride()
                && obs.len() == self.obs_dim
                && next_obs.len() == self.obs_dim
                && action.len() == self.action_dim
                && quantities.len() == self.quantity_dim,
            "transition does not match the layout"
        );
        let b = |v: bool| if v { 1.0 } else { 0.0 };
        dst[..HEADER_WORDS].copy_from_slice(&[
            env_index as f32,
            b(flags.episode_start),
            b(flags.terminated),
            b(flags.truncated),
        ]);
        dst[self.obs_offset()..self.action_offset()].copy_from_slice(obs);
        dst[self.action_offset()..self.next_obs_offset()].copy_from_slice(action);
        dst[self.next_obs_offset()..self.quantity_offset()].copy_from_slice(next_obs);
        dst[self.quantity_offset()..].copy_from_slice(quantities);
    }
}

fn fnv1a(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf29ce484222325u64, |h, b| (h ^ u64::from(*b)).wrapping_mul(0x100000001b3))
}
