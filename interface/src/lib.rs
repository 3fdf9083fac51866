//! `dycot-interface`: the interface shared by the environments, the sandbox and the host.
//!
//! This crate owns the [`EnvDescriptor`] (what an environment exposes to reward code:
//! observation, action space, per-step quantities, task, fitness and success), the
//! [`TransitionFlags`] every transition carries, [`blocks`], the grouping of alike fields
//! that prompts use, [`files`], bounded reads of files nobody vouches for, [`untrusted`], their
//! parsing with errors that never echo a file's bytes, and [`text`], text from such sources
//! made safe for a terminal. It has no physics, no WebAssembly and no LLMs, so the sandbox
//! (`dycot-engine`) and the environments (`dycot-envs`) both build on it without depending on
//! each other. Descriptors are plain data: built in code by the built-in envs, or read from a
//! JSON file for an env described at run time.

#![warn(missing_docs)]

mod blocks;
mod descriptor;
mod error;
pub mod files;
mod settings;
pub mod text;
pub mod untrusted;

pub use blocks::{blocks, Block};
pub use descriptor::{
    ActionSpace, EnvDescriptor, Field, SuccessCriterion, MAX_DESCRIPTOR_BYTES, MAX_DISCRETE_ACTIONS, MAX_FIELDS,
    MAX_NAME_BYTES, MAX_TEXT_BYTES, RESERVED_NAMES,
};
pub use error::SpecError;
pub use settings::InvalidSettings;

/// How one transition relates to its episode, as seen by reward code.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct TransitionFlags {
    /// This transition is the first of its episode.
    pub episode_start: bool,
    /// The episode terminated with this transition.
    pub terminated: bool,
    /// The episode was truncated with this transition.
    pub truncated: bool,
}
