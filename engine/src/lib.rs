//! `dycot-engine`: the sandbox for untrusted, LLM-written reward code.
//!
//! This crate owns everything between a snippet's source text and the numbers it produces:
//! token-level rejection of dangerous constructs ([`scan`]), assembly of the snippet with a
//! prelude generated from the env's descriptor plus the inline math of
//! `guest-sdk/rust/math.rs` ([`snippet`]), the compiler run in an OS jail ([`jail`]) and the
//! bounded module cache ([`compile`]), toolchain discovery ([`toolchain`]), the guest ABI ([`abi`]) and the JSON form of a transition
//! with its limits ([`transition`]),
//! execution under fuel, memory, stack and deadline limits ([`runtime`]), and coverage
//! instrumentation for fuzzing ([`coverage`]). Every failure
//! is a [`RewardError`]. It does not know about PPO, LLMs or the search loop.

#![warn(missing_docs)]

pub mod abi;
pub mod compile;
pub mod coverage;
pub mod error;
pub mod jail;
pub mod runtime;
pub mod scan;
pub mod snippet;
pub mod toolchain;
pub mod transition;

pub use compile::{CompileLimits, CompiledReward, Compiler};
pub use error::{Diagnostic, ErrorKind, InvalidKind, Level, LimitResource, RewardError, TrapKind};
pub use jail::JailMode;
pub use runtime::{InputRecords, Limits, Outputs, RewardInstance, RewardModule, Sandbox, TransitionBatch};
pub use snippet::{Lang, Snippet};
