//! `dycot-envs`: the environments DyCoT-RE trains on, and their interface descriptors.
//!
//! This crate owns the [`Env`] trait, the vectorised runner [`VecEnv`], each environment's
//! dynamics, its [`EnvDescriptor`] (the single source of truth that reward accessors, prompts
//! and tools are generated from), replay of reference trajectories ([`golden`]) and rendering
//! to PNG frames and GIF animations ([`render`]). It knows
//! nothing about WebAssembly, PPO or LLMs.

#![warn(missing_docs)]

pub mod ant;
pub mod bipedal;
pub mod cartpole;
pub mod descriptor;
pub mod env;
pub mod golden;
pub mod render;
pub mod spacemining;

pub use descriptor::{blocks, ActionSpace, Block, EnvDescriptor, Field, SuccessCriterion};
pub use env::{Env, StepOutcome, TransitionFlags, VecEnv};

/// A built-in env: its descriptor and how to make one.
struct BuiltIn {
    descriptor: &'static EnvDescriptor,
    make: fn() -> Box<dyn Env>,
}

/// The built-in envs, in a stable order: the one table [`all`], [`descriptor`] and [`make`] read.
const BUILT_IN: [BuiltIn; 4] = [
    BuiltIn { descriptor: &cartpole::DESCRIPTOR, make: || Box::new(cartpole::CartPole::new()) },
    BuiltIn { descriptor: &spacemining::DESCRIPTOR, make: || Box::new(spacemining::SpaceMining::new()) },
    BuiltIn { descriptor: &bipedal::DESCRIPTOR, make: || Box::new(bipedal::BipedalWalker::new()) },
    BuiltIn { descriptor: &ant::DESCRIPTOR, make: || Box::new(ant::Ant::new()) },
];

/// Descriptors of every environment, in a stable order.
pub fn all() -> &'static [&'static EnvDescriptor] {
    static ALL: [&EnvDescriptor; BUILT_IN.len()] = {
        let mut out = [BUILT_IN[0].descriptor; BUILT_IN.len()];
        let mut i = 0;
        while i < out.len() {
            out[i] = BUILT_IN[i].descriptor;
            i += 1;
        }
        out
    };
    &ALL
}

/// The descriptor of env `id`, if there is one.
pub fn descriptor(id: &str) -> Option<&'static EnvDescriptor> {
    BUILT_IN.iter().find(|b| b.descriptor.id == id).map(|b| b.descriptor)
}

/// A fresh instance of env `id`, if there is one.
pub fn make(id: &str) -> Option<Box<dyn Env>> {
    BUILT_IN.iter().find(|b| b.descriptor.id == id).map(|b| (b.make)())
}

/// A fresh instance of the env `d` describes.
///
/// # Panics
/// If `d` is not a built-in env's descriptor (every descriptor is one: they are `'static`
/// items of this crate).
pub fn instantiate(d: &EnvDescriptor) -> Box<dyn Env> {
    make(d.id).unwrap_or_else(|| panic!("`{}` is not a built-in env", d.id))
}

/// Names of all envs, for error messages.
pub fn ids() -> Vec<&'static str> {
    all().iter().map(|d| d.id).collect()
}
