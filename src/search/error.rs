//! Why a search stopped or could not start.

use dycot_engine::RewardError;
use dycot_interface::untrusted::FileError;
use dycot_interface::InvalidSettings;
use dycot_llm::LlmError;

use crate::run::RunError;

/// Why a search stopped or could not start, for a person: each says what to do next (resume,
/// another `--out`, start the server, fix or delete a file).
#[derive(Debug, thiserror::Error)]
pub enum SearchError {
    /// The run cannot start or go on as asked (a directory holding a run, finished
    /// iterations that `--iterations` would undo, a `--fixed-model` the backend lacks).
    #[error("{0}")]
    Refused(String),
    /// The LLM cannot serve the run: a server that does not answer, a model it does not have,
    /// a transcript with no answer left. The run stopped before saving the stage.
    #[error("{0}")]
    Llm(String),
    /// The backend failed outside a stage (loading the model, listing models).
    #[error(transparent)]
    Backend(#[from] LlmError),
    /// The run's config, directory or persisted state.
    #[error(transparent)]
    Run(#[from] RunError),
    /// The sandbox could not start, or a candidate checked earlier no longer compiles or loads.
    #[error("{what}: {error}")]
    Sandbox {
        /// What was being done.
        what: &'static str,
        /// The sandbox's error.
        error: RewardError,
    },
    /// The Ray cluster of the `ray` executor cannot be reached or refused a request; the run
    /// stopped resumable.
    #[error("{0}")]
    Cluster(String),
    /// A host task failed (a worker panicked).
    #[error("{0}")]
    Host(String),
}

impl From<FileError> for SearchError {
    fn from(e: FileError) -> Self {
        SearchError::Run(RunError::File(e))
    }
}

impl From<InvalidSettings> for SearchError {
    fn from(e: InvalidSettings) -> Self {
        SearchError::Run(RunError::Settings(e))
    }
}

/// A search's result.
pub type Result<T, E = SearchError> = std::result::Result<T, E>;
