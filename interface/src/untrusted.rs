//! Reading and parsing the files nobody vouches for: configs, transcripts, run directories,
//! answers saved by earlier runs. Reads are bounded and refuse links where none is expected
//! ([`crate::files`]); parse errors name the file, line and column and what was
//! expected, never the file's bytes ([`ParseError`]).

use std::path::Path;

use crate::files::{self, line_column, ParseError, ReadError};
use serde::de::DeserializeOwned;

/// Why a file nobody vouches for could not be used.
#[derive(Debug, thiserror::Error)]
pub enum FileError {
    /// It could not be read (missing, a link, not a regular file, over its cap, not UTF-8).
    #[error("{file}: {error}")]
    Read {
        /// The file, as named in messages.
        file: String,
        /// Why.
        error: ReadError,
    },
    /// It was read but does not parse.
    #[error(transparent)]
    Parse(#[from] ParseError),
}

impl FileError {
    /// Whether the file does not exist.
    pub fn is_not_found(&self) -> bool {
        matches!(self, FileError::Read { error, .. } if error.is_not_found())
    }
}

/// Parses TOML text of `file` (a name for messages).
pub fn toml<T: DeserializeOwned>(file: &str, text: &str) -> Result<T, ParseError> {
    toml::from_str(text).map_err(|e| {
        let position = e.span().map(|s| line_column(text, s.start));
        ParseError::new(file, position, e.message())
    })
}

/// Parses JSON text of `file` (a name for messages).
pub fn json<T: DeserializeOwned>(file: &str, text: &str) -> Result<T, ParseError> {
    serde_json::from_str(text).map_err(|e| ParseError::json(file, &e))
}

/// Reads `path`, a file a person named, as UTF-8 text of at most `cap` bytes.
pub fn read_text(path: &Path, cap: u64) -> Result<String, FileError> {
    files::read_file_text(path, cap).map_err(|error| FileError::Read { file: path.display().to_string(), error })
}

/// Reads and parses `path`, a TOML file a person named, of at most `cap` bytes.
pub fn read_toml<T: DeserializeOwned>(path: &Path, cap: u64) -> Result<T, FileError> {
    let text = read_text(path, cap)?;
    Ok(toml(&path.display().to_string(), &text)?)
}

/// The cap on a config file a person writes (run, PPO, serve and tenants configs).
pub const MAX_CONFIG_BYTES: u64 = 1 << 20;

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, serde::Deserialize)]
    #[serde(deny_unknown_fields)]
    #[allow(dead_code)]
    struct Cfg {
        seed: u64,
    }

    #[test]
    fn toml_errors_give_the_position_and_never_the_value() {
        let e = toml::<Cfg>("c.toml", "seed = \"hunter2-secret\"\n").unwrap_err();
        let s = e.to_string();
        assert!(s.starts_with("c.toml: line 1, column 8: "), "{s}");
        assert!(!s.contains("hunter2"), "{s}");
        let e = toml::<Cfg>("c.toml", "\n\nsede = 3\n").unwrap_err().to_string();
        assert!(e.contains("line 3") && e.contains("`sede`") && e.contains("`seed`"), "{e}");
        // A line of a secret file is never echoed, whatever the parser thought of it.
        let e = toml::<Cfg>("c.toml", "AWS_SECRET_ACCESS_KEY=wJalrXUtnFEMI/K7MDENG\n").unwrap_err().to_string();
        assert!(!e.contains("wJalr") && !e.contains("AWS_SECRET"), "{e}");
    }
}
