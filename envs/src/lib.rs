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

/// Descriptors of every environment, in a stable order.
pub fn all() -> &'static [&'static EnvDescriptor] {
    static ALL: [&EnvDescriptor; 4] = [&cartpole::DESCRIPTOR, &spacemining::DESCRIPTOR, &bipedal::DESCRIPTOR, &ant::DESCRIPTOR];
    &ALL
}

/// The descriptor of env `id`, if there is one.
pub fn descriptor(id: &str) -> Option<&'static EnvDescriptor> {
    all().iter().copied().find(|d| d.id == id)
}

/// A fresh instance of env `id`, if there is one.
pub fn make(id: &str) -> Option<Box<dyn Env>> {
    match id {
        "cartpole" => Some(Box::new(cartpole::CartPole::new())),
        "spacemining" => Some(Box::new(spacemining::SpaceMining::new())),
        "bipedal_walker" => Some(Box::new(bipedal::BipedalWalker::new())),
        "ant" => Some(Box::new(ant::Ant::new())),
        _ => None,
    }
}

/// Names of all envs, for error messages.
pub fn ids() -> Vec<&'static str> {
    all().iter().map(|d| d.id).collect()
}
