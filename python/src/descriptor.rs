//! Env descriptors from Python: the built-in envs' and a user's own, validated like a file.

use std::sync::Arc;

use dycot_envs::EnvDescriptor;
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;

use crate::errors::descriptor_error;

/// An env's interface (the JSON `dycot env describe` prints), validated.
#[pyclass(frozen, module = "dycot._native")]
pub(crate) struct Descriptor {
    pub(crate) inner: Arc<EnvDescriptor>,
}

#[pymethods]
impl Descriptor {
    /// Parses and validates descriptor JSON (at most 1 MiB, no unknown keys).
    #[staticmethod]
    fn from_json(py: Python<'_>, text: &str) -> PyResult<Self> {
        EnvDescriptor::from_json(text).map(|d| Descriptor { inner: Arc::new(d) }).map_err(|e| descriptor_error(py, &e))
    }

    /// Reads and validates a descriptor file.
    #[staticmethod]
    fn from_file(py: Python<'_>, path: std::path::PathBuf) -> PyResult<Self> {
        EnvDescriptor::load(&path).map(|d| Descriptor { inner: Arc::new(d) }).map_err(|e| descriptor_error(py, &e))
    }

    /// The descriptor of a built-in env (`cartpole`, or a gymnasium id such as `CartPole-v1`).
    #[staticmethod]
    fn builtin(id: &str) -> PyResult<Self> {
        builtin(id).map(|d| Descriptor { inner: Arc::new(d.clone()) })
    }

    /// The descriptor as JSON text.
    fn to_json(&self) -> String {
        self.inner.to_json()
    }

    /// The env id.
    #[getter]
    fn id(&self) -> &str {
        &self.inner.id
    }

    /// Observation length.
    #[getter]
    fn obs_dim(&self) -> usize {
        self.inner.obs_dim()
    }

    /// Words one action takes (1 for a discrete action).
    #[getter]
    fn action_dim(&self) -> usize {
        self.inner.action_dim()
    }

    /// Number of per-step quantities.
    #[getter]
    fn quantity_dim(&self) -> usize {
        self.inner.quantity_dim()
    }

    /// Whether the action is one discrete index.
    #[getter]
    fn discrete(&self) -> bool {
        matches!(self.inner.action, dycot_envs::ActionSpace::Discrete { .. })
    }

    /// Whether this is exactly a built-in env's descriptor (training and fuzzing need one).
    #[getter]
    fn built_in(&self) -> bool {
        dycot_envs::is_built_in(&self.inner)
    }

    fn __eq__(&self, other: &Self) -> bool {
        self.inner == other.inner
    }

    fn __repr__(&self) -> String {
        format!(
            "Descriptor(id={:?}, obs_dim={}, action_dim={}, quantities={})",
            self.inner.id,
            self.inner.obs_dim(),
            self.inner.action_dim(),
            self.inner.quantity_dim()
        )
    }
}

/// The built-in env `id`, or a `ValueError` listing the known ones.
pub(crate) fn builtin(id: &str) -> PyResult<&'static EnvDescriptor> {
    dycot_envs::descriptor(id).ok_or_else(|| {
        PyValueError::new_err(format!(
            "unknown env `{}`; known: {} (or pass descriptor=...)",
            dycot_envs::shown_id(id),
            dycot_envs::ids().join(", ")
        ))
    })
}

/// The ids of the built-in envs.
#[pyfunction]
pub(crate) fn envs() -> Vec<&'static str> {
    dycot_envs::ids()
}

/// The descriptor JSON of built-in env `env_id` (`dycot env describe --json`).
#[pyfunction]
pub(crate) fn describe_json(env_id: &str) -> PyResult<String> {
    builtin(env_id).map(|d| d.to_json())
}
