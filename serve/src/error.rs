//! Why the service could not start or stopped.

use dycot_engine::RewardError;
use dycot_interface::untrusted::FileError;
use dycot_interface::InvalidSettings;

/// Why `dycot serve` could not start or stopped serving, for the operator.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    /// The service or tenants config cannot be used.
    #[error(transparent)]
    Settings(#[from] InvalidSettings),
    /// A config or tenants file cannot be read or does not parse.
    #[error(transparent)]
    File(#[from] FileError),
    /// The options contradict what the service guarantees (a non-loopback address without
    /// tenants, an address that is not one).
    #[error("{0}")]
    Refused(String),
    /// A sandbox could not start.
    #[error("sandbox: {0}")]
    Sandbox(#[from] RewardError),
    /// A socket or a data directory failed.
    #[error("{what}: {error}")]
    Io {
        /// What was being done.
        what: String,
        /// The operating system's reason.
        error: std::io::Error,
    },
}
