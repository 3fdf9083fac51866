//! The limits one compiler run and its output are held to.

use std::time::Duration;

/// The run-time memory limit modules are held to by default, bytes (also the largest initial
/// memory a compiled module may declare).
pub const DEFAULT_MEMORY_BYTES: usize = 64 << 20;

/// The largest snippet accepted, bytes.
pub const MAX_SNIPPET_BYTES: usize = 256 * 1024;

/// Resource limits for one compiler run and for what it produces.
#[derive(Debug, Clone, Copy)]
pub struct CompileLimits {
    /// Wall-clock limit for the compiler process.
    pub timeout: Duration,
    /// Limit on the compiler's data memory (`RLIMIT_DATA`), bytes.
    pub memory_bytes: u64,
    /// Largest file the compiler may write (`RLIMIT_FSIZE`), bytes.
    pub output_file_bytes: u64,
    /// Largest compiled module accepted, bytes.
    pub max_module_bytes: u64,
    /// Largest initial linear memory a module may declare, bytes (the run-time limit).
    pub max_memory_bytes: u64,
    /// Bound on the module cache directory, bytes; the oldest modules are evicted past it.
    pub cache_bytes: u64,
}

impl Default for CompileLimits {
    fn default() -> Self {
        CompileLimits {
            timeout: Duration::from_secs(60),
            memory_bytes: 1536 << 20,
            output_file_bytes: 256 << 20,
            max_module_bytes: 8 << 20,
            max_memory_bytes: DEFAULT_MEMORY_BYTES as u64,
            cache_bytes: 512 << 20,
        }
    }
}
