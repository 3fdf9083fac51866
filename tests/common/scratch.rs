//! Scratch directories for tests (shared with the browser test's crate, which includes this
//! file by path).

use std::path::{Path, PathBuf};

/// A test's scratch directory, `$TMPDIR/dycot-NAME-PID`, made empty: removed when dropped,
/// kept (its path printed) when dropped by a failing test, so what it left can be read.
#[allow(dead_code)]
pub struct Scratch(PathBuf);

#[allow(dead_code)]
impl Scratch {
    /// Creates (or empties) `dycot-NAME-PID` in the temp dir.
    pub fn new(name: &str) -> Scratch {
        let d = std::env::temp_dir().join(format!("dycot-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        Scratch(d)
    }
}

impl std::ops::Deref for Scratch {
    type Target = PathBuf;
    fn deref(&self) -> &PathBuf {
        &self.0
    }
}

impl AsRef<Path> for Scratch {
    fn as_ref(&self) -> &Path {
        &self.0
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        if std::thread::panicking() {
            eprintln!("kept the failing test's scratch directory {}", self.0.display());
        } else {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }
}
