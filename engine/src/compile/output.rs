//! What the host takes from a compiler: the module file it left, read without trusting it,
//! validated and bounded, and the on-disk module cache.

use std::path::{Path, PathBuf};
use std::time::SystemTime;

use super::limits::CompileLimits;
use crate::error::{LimitResource, RewardError};

pub(crate) fn module_too_large(len: u64, limits: &CompileLimits) -> RewardError {
    RewardError::CompilerLimit {
        resource: LimitResource::ModuleSize,
        detail: format!("the module is {} KiB; at most {} KiB", len >> 10, limits.max_module_bytes >> 10),
    }
}

/// Refuses a module above the size cap or declaring more linear memory than the run-time
/// limit allows (it would be refused at instantiation after costing host memory).
pub(crate) fn check_module(wasm: &[u8], limits: &CompileLimits) -> Result<(), RewardError> {
    if wasm.len() as u64 > limits.max_module_bytes {
        return Err(module_too_large(wasm.len() as u64, limits));
    }
    // A compiler that wrote something other than a valid module misbehaved; nothing of it is
    // cached or loaded.
    if let Err(e) = wasmparser::Validator::new().validate_all(wasm) {
        return Err(RewardError::CompilerCrash {
            signal: None,
            name: "bad_output".into(),
            detail: format!("the compiler's output is not a valid wasm module (at byte {})", e.offset()),
        });
    }
    for payload in wasmparser::Parser::new(0).parse_all(wasm) {
        let Ok(wasmparser::Payload::MemorySection(reader)) = payload else { continue };
        for memory in reader.into_iter().flatten() {
            let bytes = memory.initial.saturating_mul(65536);
            if bytes > limits.max_memory_bytes {
                return Err(RewardError::CompilerLimit {
                    resource: LimitResource::DeclaredMemory,
                    detail: format!(
                        "the module declares {} MiB of linear memory; the run-time limit is {} MiB",
                        bytes >> 20,
                        limits.max_memory_bytes >> 20
                    ),
                });
            }
        }
    }
    Ok(())
}

/// Whether the compiler left something at `path` (a link counts: it is refused when read).
pub(crate) fn left(path: &Path) -> bool {
    std::fs::symlink_metadata(path).is_ok()
}

/// Reads a compiler's output file (see `Compiler::read_module`): `bad_output` crashes for
/// anything but a plain file of the compiler's own, `compiler_limit` above the module cap.
pub(crate) fn read_compiler_output(path: &Path, uid: u32, limits: &CompileLimits) -> Result<Vec<u8>, RewardError> {
    use dycot_interface::files::{self, Expect, ReadError};
    let dir = path.parent().unwrap_or(Path::new("."));
    let name = path.file_name().unwrap_or_default();
    let expect = Expect { owner: Some(uid), single_link: true, settled: true };
    files::read_in_expecting(dir, Path::new(name), limits.max_module_bytes, expect).map_err(|e| match e {
        ReadError::TooLarge { len, .. } => module_too_large(len, limits),
        ReadError::Grew { .. } => RewardError::CompilerLimit {
            resource: LimitResource::ModuleSize,
            detail: format!("the module grew past {} bytes while it was read", limits.max_module_bytes),
        },
        ReadError::Io(e) => RewardError::io("reading the module", e),
        e => RewardError::CompilerCrash {
            signal: None,
            name: "bad_output".into(),
            detail: format!("the compiler left {} as {e}; nothing of it was read", name.to_string_lossy()),
        },
    })
}

/// Stores a module in the cache, readable by this user only (a cache may hold modules of
/// snippets other users must not learn).
pub(crate) fn store_atomically(dir: &Path, name: &str, bytes: &[u8]) {
    use std::os::unix::fs::DirBuilderExt;
    // The cache is an optimisation: failing to write it is not an error.
    use std::os::unix::fs::PermissionsExt;
    if std::fs::DirBuilder::new().recursive(true).mode(0o700).create(dir).is_err() {
        return;
    }
    // A cache directory an earlier version made world-readable is closed too.
    let _ = std::fs::set_permissions(dir, std::fs::Permissions::from_mode(0o700));
    let _ = dycot_interface::files::write_replacing(&dir.join(name), bytes, 0o600);
}

/// Removes the least recently used modules until the cache holds at most 3/4 of `cap`
/// bytes, once it holds more than `cap`.
pub(crate) fn evict(dir: &Path, cap: u64) {
    let Ok(rd) = std::fs::read_dir(dir) else { return };
    let mut files: Vec<(SystemTime, u64, PathBuf)> = rd
        .flatten()
        .filter(|e| e.path().extension().is_some_and(|x| x == "wasm"))
        .filter_map(|e| {
            let m = e.metadata().ok()?;
            Some((m.modified().unwrap_or(SystemTime::UNIX_EPOCH), m.len(), e.path()))
        })
        .collect();
    let mut total: u64 = files.iter().map(|f| f.1).sum();
    if total <= cap {
        return;
    }
    files.sort();
    for (_, len, path) in files {
        if total <= cap / 4 * 3 {
            break;
        }
        if std::fs::remove_file(&path).is_ok() {
            total -= len;
        }
    }
}
