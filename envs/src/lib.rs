//! `dycot-envs`: the environments DyCoT-RE trains on, and their interface descriptors.
//!
//! This crate owns the [`Env`] trait, the vectorised runner [`VecEnv`], each environment's
//! dynamics and its [`EnvDescriptor`] (the type lives in `dycot-interface`; each env builds its
//! own, and [`BUILT_IN`](all) lists them once), replay of reference trajectories ([`golden`]) and rendering
//! to PNG frames and GIF animations ([`render`]), scripted reference policies ([`policies`]). It knows
//! nothing about WebAssembly, PPO or LLMs.

#![warn(missing_docs)]

use std::sync::LazyLock;

pub mod ant;
pub mod bipedal;
pub mod cartpole;
pub mod env;
pub mod golden;
pub mod policies;
pub mod render;
pub mod spacemining;
pub mod worker;

pub use dycot_interface::{
    blocks, ActionSpace, Block, EnvDescriptor, Field, SpecError, SuccessCriterion, TransitionFlags,
};
pub use env::{Env, StepOutcome, VecEnv};
pub use worker::{EnvError, GymEnv};

/// A built-in env: its descriptor and how to make one.
struct BuiltIn {
    descriptor: &'static LazyLock<EnvDescriptor>,
    make: fn() -> Box<dyn Env>,
    /// Other names it answers to: the reference's id (gymnasium's `CartPole-v1`), matched
    /// without regard to case.
    aliases: &'static [&'static str],
}

/// The built-in envs, in a stable order: the one table [`all`], [`descriptor`] and [`make`] read.
const BUILT_IN: [BuiltIn; 4] = [
    BuiltIn {
        descriptor: &cartpole::DESCRIPTOR,
        make: || Box::new(cartpole::CartPole::new()),
        aliases: &["CartPole-v1", "CartPole"],
    },
    BuiltIn {
        descriptor: &spacemining::DESCRIPTOR,
        make: || Box::new(spacemining::SpaceMining::new()),
        aliases: &["SpaceMining", "SpaceMining-v0"],
    },
    BuiltIn {
        descriptor: &bipedal::DESCRIPTOR,
        make: || Box::new(bipedal::BipedalWalker::new()),
        aliases: &["BipedalWalker-v3", "BipedalWalker"],
    },
    BuiltIn { descriptor: &ant::DESCRIPTOR, make: || Box::new(ant::Ant::new()), aliases: &["Ant-v5", "Ant"] },
];

fn find(id: &str) -> Option<&'static BuiltIn> {
    BUILT_IN
        .iter()
        .find(|b| b.descriptor.id == id)
        .or_else(|| BUILT_IN.iter().find(|b| b.aliases.iter().any(|a| a.eq_ignore_ascii_case(id))))
}

/// Descriptors of every environment, in a stable order.
pub fn all() -> &'static [&'static EnvDescriptor] {
    static ALL: LazyLock<Vec<&'static EnvDescriptor>> =
        LazyLock::new(|| BUILT_IN.iter().map(|b| &**b.descriptor).collect());
    &ALL
}

/// The descriptor of env `id` (or of its reference name, such as `CartPole-v1`), if there is
/// one; its `id` is the canonical name. A `gym:<id>` finds the gymnasium env registered under
/// it ([`worker::register`]).
pub fn descriptor(id: &str) -> Option<&'static EnvDescriptor> {
    if id.starts_with(worker::GYM_PREFIX) {
        return worker::lookup(id);
    }
    find(id).map(|b| &**b.descriptor)
}

/// `n` envs of `d`, env `i` reset with seed `seed + i`: the built-in dynamics in this process,
/// or a worker process for a registered gymnasium env.
pub fn vec_env(d: &'static EnvDescriptor, n: usize, seed: u64) -> Result<VecEnv, EnvError> {
    if let Some(b) = built_in(d) {
        return Ok(VecEnv::new(n, seed, || instantiate(b)));
    }
    match worker::registered(d) {
        Some(gym) => VecEnv::worker(worker::Worker::start(d, &gym, n)?, seed),
        None => Err(EnvError::NoDynamics { id: shown_id(&d.id) }),
    }
}

/// The name env `d` goes by in configs, reports and checkpoints: a built-in env's id, or a
/// registered gymnasium env's `gym:<id>` (what [`descriptor`] finds it by again).
pub fn name_of(d: &EnvDescriptor) -> String {
    worker::key_of(d).unwrap_or_else(|| d.id.clone())
}

/// Whether `d` can be stepped: a built-in env, or a registered gymnasium env.
pub fn has_dynamics(d: &EnvDescriptor) -> bool {
    is_built_in(d) || worker::registered(d).is_some()
}

/// A fresh instance of env `id` (or its reference name), if there is one.
pub fn make(id: &str) -> Option<Box<dyn Env>> {
    find(id).map(|b| (b.make)())
}

/// The other names env `id` answers to (gymnasium's ids).
pub fn aliases(id: &str) -> &'static [&'static str] {
    find(id).map_or(&[], |b| b.aliases)
}

/// A fresh instance of the env `d` describes.
///
/// # Panics
/// If `d` is not a built-in env's descriptor: a descriptor read from a file describes an
/// interface, not dynamics, and has no env to make ([`is_built_in`] tells).
pub fn instantiate(d: &EnvDescriptor) -> Box<dyn Env> {
    assert!(is_built_in(d), "`{}` is not a built-in env's descriptor", d.id);
    make(&d.id).expect("a built-in env")
}

/// The built-in env's descriptor when `d` is exactly one (a descriptor that lives as long as
/// the process, and whose env [`instantiate`] can make); `None` for an interface known only by
/// its descriptor.
pub fn built_in(d: &EnvDescriptor) -> Option<&'static EnvDescriptor> {
    descriptor(&d.id).filter(|b| std::ptr::eq(*b, d) || *b == d)
}

/// Whether `d` is exactly the descriptor of a built-in env (so [`instantiate`] can make it).
pub fn is_built_in(d: &EnvDescriptor) -> bool {
    built_in(d).is_some()
}

/// An env id someone typed or a file named, as a message may show it: control characters as
/// `?` and at most 64 characters (an id from a hostile file is neither a terminal escape nor a
/// megabyte of text in an error).
pub fn shown_id(id: &str) -> String {
    const MAX: usize = 64;
    let mut s: String = id.chars().take(MAX).map(|c| if c.is_control() { '?' } else { c }).collect();
    if id.chars().nth(MAX).is_some() {
        s.push('…');
    }
    s
}

/// Names of all envs, for error messages.
pub fn ids() -> Vec<&'static str> {
    all().iter().map(|d| d.id.as_str()).collect()
}
