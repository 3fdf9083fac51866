//! `dycot._native`: the DyCoT-RE sandbox as a CPython extension (abi3, CPython >= 3.9).
//!
//! This crate owns the Python boundary only: arguments from Python (numpy arrays, dicts,
//! paths) into the engine's types with typed errors, and results back as numpy arrays and
//! dicts. Compiling, running, checking and fuzzing are the engine's, `dycot-ppo`'s and
//! `dycot`'s; the Python-facing classes and their documentation (`Reward`, `Descriptor`,
//! the error classes, the gymnasium wrapper, the service client) live in `python/dycot/`,
//! which wraps this module.

mod descriptor;
mod errors;
mod reward;

use pyo3::prelude::*;

/// The extension module.
#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<descriptor::Descriptor>()?;
    m.add_class::<reward::Reward>()?;
    m.add_function(wrap_pyfunction!(descriptor::envs, m)?)?;
    m.add_function(wrap_pyfunction!(descriptor::describe_json, m)?)?;
    m.add("ABI_VERSION", dycot_engine::abi::ABI_VERSION)?;
    m.add("MAX_ENV_INDEX", dycot_engine::abi::MAX_ENV_INDEX)?;
    Ok(())
}
