//! Why a descriptor was refused.

/// A descriptor that cannot be used: unreadable, not the JSON of a descriptor, or describing
/// something the sandbox or the prompts cannot take.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum SpecError {
    /// The file could not be read.
    Io {
        /// The file.
        path: String,
        /// The operating system's reason.
        message: String,
    },
    /// Larger than [`crate::MAX_DESCRIPTOR_BYTES`].
    TooLarge {
        /// Its size.
        bytes: usize,
        /// The limit.
        limit: usize,
    },
    /// Not valid JSON for a descriptor (syntax, a missing or unknown key, a wrong type).
    Json {
        /// The parser's message, with line and column.
        message: String,
    },
    /// Well-formed but unusable.
    Invalid {
        /// Which part, e.g. `observation.pole_angle.range`.
        field: String,
        /// What is wrong with it.
        problem: String,
    },
}

impl SpecError {
    pub(crate) fn invalid(field: &str, problem: &str) -> Self {
        SpecError::Invalid { field: field.to_string(), problem: problem.to_string() }
    }
}

impl std::fmt::Display for SpecError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            SpecError::Io { path, message } => write!(f, "cannot read descriptor {path}: {message}"),
            SpecError::TooLarge { bytes, limit } => write!(f, "descriptor is {bytes} bytes; at most {limit} are read"),
            SpecError::Json { message } => write!(f, "not a valid env descriptor: {message}"),
            SpecError::Invalid { field, problem } => write!(f, "invalid env descriptor: {field} {problem}"),
        }
    }
}

impl std::error::Error for SpecError {}
