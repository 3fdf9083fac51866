//! `dycot`: the host of DyCoT-RE, the closed loop that writes and improves reward functions.
//!
//! This crate owns the search and what it persists: the DyCoT-RE loop with its baselines
//! ([`search`]; the caller writes the report), the run model — config, run directory,
//! persisted state and scoring ([`run`]) — the two dynamic controllers and the model selector
//! ([`controllers`]), prompt templates filled from the env descriptors ([`prompts`]), HTML
//! reports and run comparisons ([`report`]), where trainings run — this process or a Ray
//! cluster — and the cluster worker ([`executor`]), fuzzing of reward modules ([`fuzz`]), the
//! `reward check` command's input and report ([`check`]), toolchain probes ([`doctor`]),
//! output directories never overwritten unasked ([`outdir`]), TensorBoard event logs of
//! trainings and searches ([`tensorboard`]), the live dashboard of runs ([`dashboard`]) and the
//! channel of a person's notes between iterations ([`human`]); the command line is the binary's
//! (`src/main.rs`, `src/cli/`).
//!
//! What it does not own lives in crates below it, which never depend on it:
//! `dycot-interface` (env descriptors, transition flags, bounded reads of untrusted files),
//! `dycot-engine` (the sandbox: scan, jail, compile, run under limits), `dycot-envs` (the
//! environments), `dycot-ppo` (training, reward sources, checkpoints, the smoke check),
//! `dycot-llm` (LLM backends, transcripts, replay), `dycot-serve` (the HTTP service) and
//! `dycot-ray` (the client of Ray's Jobs REST API).

#![warn(missing_docs)]
// `!(x > 0.0)` is how settings refuse NaN along with non-positive values.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

pub mod check;
pub mod controllers;
pub mod dashboard;
pub mod doctor;
pub mod executor;
pub mod experiment;
pub mod fuzz;
pub mod gym;
pub mod human;
pub mod outdir;
pub mod prompts;
pub mod report;
pub mod run;
pub mod search;
pub mod tensorboard;
