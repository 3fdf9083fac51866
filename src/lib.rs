//! `dycot`: the host of DyCoT-RE.
//!
//! The host owns what runs around the sandbox: smoke-checking reward snippets ([`smoke`]) and the `reward check` command's input and report ([`check`]), probing
//! the toolchains ([`doctor`]), fuzzing reward modules ([`fuzz`]), where rewards come from during training ([`reward`]), the two
//! dynamic controllers of the search ([`controllers`]), PPO training judged by the env's true
//! fitness ([`ppo`], [`train_cli`]), the LLM backends with transcripts ([`llm`]), prompt
//! templates filled from the env descriptors ([`prompts`]), the run model: config, run
//! directory, persisted state and scoring ([`run`]), the DyCoT-RE search with its baselines
//! that writes it ([`search`]; the caller writes the report), output directories
//! that are never overwritten unasked ([`outdir`]), HTML reports and run comparisons
//! ([`report`]), the multi-tenant evaluation service ([`serve`]), statistics ([`stats`]), text for terminals ([`terminal`]), bounded reads and safe parse errors for files nobody vouches for
//! ([`untrusted`]) and the command line (`src/main.rs`, thin glue over
//! these modules and the `dycot-interface` / `dycot-engine` / `dycot-envs` crates).

#![warn(missing_docs)]
// `!(x > 0.0)` is how settings refuse NaN along with non-positive values.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

pub mod check;
pub mod controllers;
pub mod doctor;
pub mod fuzz;
pub mod llm;
pub mod outdir;
pub mod ppo;
pub mod prompts;
pub mod report;
pub mod reward;
pub mod run;
pub mod search;
pub mod serve;
pub mod smoke;
pub mod stats;
pub mod terminal;
pub mod train_cli;
pub mod untrusted;
