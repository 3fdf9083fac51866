//! Why a run's config, directory or state cannot be used.

use dycot_interface::untrusted::FileError;
use dycot_interface::InvalidSettings;

/// Why a run's config, directory or persisted state cannot be used, for a person: every
/// variant says which file or setting and what to do.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    /// A setting is out of range or names something unknown.
    #[error(transparent)]
    Settings(#[from] InvalidSettings),
    /// A file of the run (or a config a person named) cannot be read or does not parse.
    #[error(transparent)]
    File(#[from] FileError),
    /// The persisted state contradicts itself (an edited or planted `state.json`).
    #[error("{0}")]
    State(String),
    /// The directory is not what the command needs (not a run, a link where a subdirectory
    /// belongs).
    #[error("{0}")]
    Directory(String),
    /// Creating or writing a file of the run failed.
    #[error("{what}: {error}")]
    Io {
        /// What was being done, with the path.
        what: String,
        /// The operating system's reason.
        error: std::io::Error,
    },
}

impl RunError {
    /// An I/O failure while doing `what`.
    pub fn io(what: impl std::fmt::Display, error: std::io::Error) -> Self {
        RunError::Io { what: what.to_string(), error }
    }
}
