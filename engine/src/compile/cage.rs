//! Running one compiler process: a scratch directory, a cleared environment, its own process
//! group, data and file-size limits, a wall-clock timeout, inside the jail of [`crate::jail`].

use std::io::Read;
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use super::limits::CompileLimits;
use crate::error::{Diagnostic, LimitResource, RewardError};
use crate::jail::{self, JailMode, JailPolicy};
use crate::toolchain;

/// A scratch directory removed on drop.
pub(crate) struct Scratch(PathBuf);

impl Scratch {
    pub(crate) fn new() -> Result<Self, RewardError> {
        toolchain::tempfile_dir().map(Scratch).map_err(|e| RewardError::io("creating a scratch directory", e))
    }

    pub(crate) fn path(&self) -> &Path {
        &self.0
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// How one compiler run ended.
pub(crate) struct CagedOutput {
    pub success: bool,
    pub stderr: String,
    pub timed_out: bool,
    pub signal: Option<i32>,
}

impl CagedOutput {
    pub(crate) fn limit_hit(&self, limits: &CompileLimits, diagnostics: &[Diagnostic]) -> Option<RewardError> {
        if self.timed_out {
            return Some(RewardError::CompilerLimit {
                resource: LimitResource::Time,
                detail: format!("killed after {:.1} s", limits.timeout.as_secs_f64()),
            });
        }
        if self.signal == Some(libc::SIGXFSZ) {
            return Some(RewardError::CompilerLimit {
                resource: LimitResource::OutputSize,
                detail: format!("the compiler tried to write a file above {} MiB", limits.output_file_bytes >> 20),
            });
        }
        let oom = self.stderr.contains("memory allocation of")
            || self.stderr.contains("out of memory")
            || self.stderr.contains("JavaScript heap out of memory")
            || self.stderr.contains("Cannot allocate memory")
            || self.stderr.contains("more memory than available to compiler");
        if oom {
            return Some(RewardError::CompilerLimit {
                resource: LimitResource::Memory,
                detail: format!("compiler stopped at the {} MiB limit", limits.memory_bytes >> 20),
            });
        }
        if self.stderr.contains("has overflowed its stack") {
            return Some(RewardError::CompilerLimit {
                resource: LimitResource::Stack,
                detail: "the compiler overflowed its stack (nesting too deep)".into(),
            });
        }
        let signal = self.signal.filter(|_| !diagnostics.iter().any(|d| d.level == crate::Level::Error))?;
        let detail: Vec<&str> = self.stderr.lines().filter(|l| !l.trim().is_empty()).take(4).collect();
        Some(RewardError::CompilerCrash {
            signal: Some(signal),
            name: signal_name(signal).into(),
            detail: detail.join(" | "),
        })
    }
}

fn signal_name(signal: i32) -> &'static str {
    match signal {
        libc::SIGSEGV => "SIGSEGV",
        libc::SIGABRT => "SIGABRT",
        libc::SIGKILL => "SIGKILL",
        libc::SIGBUS => "SIGBUS",
        libc::SIGILL => "SIGILL",
        libc::SIGFPE => "SIGFPE",
        libc::SIGTERM => "SIGTERM",
        libc::SIGSYS => "SIGSYS",
        libc::SIGTRAP => "SIGTRAP",
        libc::SIGXCPU => "SIGXCPU",
        _ => "signal",
    }
}

/// Runs `cmd` in `dir` with a cleared environment, its own process group, data and file-size
/// limits and a wall-clock timeout, inside the jail of `policy` (unless `mode` says otherwise).
pub(crate) fn caged(
    cmd: Command,
    dir: &Path,
    limits: CompileLimits,
    policy: &JailPolicy,
    mode: JailMode,
) -> Result<CagedOutput, RewardError> {
    let mut child = spawn_caged(cmd, dir, limits, policy, mode, false)?;
    let pid = child.id() as i32;
    let drain = |mut r: Box<dyn Read + Send>| {
        std::thread::spawn(move || {
            let mut buf = Vec::new();
            let _ = r.by_ref().take(4 << 20).read_to_end(&mut buf);
            let _ = std::io::copy(&mut r, &mut std::io::sink());
            buf
        })
    };
    let out_t = drain(Box::new(child.stdout.take().expect("piped")));
    let err_t = drain(Box::new(child.stderr.take().expect("piped")));
    let deadline = Instant::now() + limits.timeout;
    let mut timed_out = false;
    let status = loop {
        match child.try_wait() {
            Ok(Some(s)) => break s,
            Ok(None) if Instant::now() >= deadline => {
                timed_out = true;
                // SAFETY: signalling our own child's process group.
                unsafe { libc::kill(-pid, libc::SIGKILL) };
                break child.wait().map_err(|e| RewardError::io("waiting for the compiler", e))?;
            }
            Ok(None) => std::thread::sleep(Duration::from_millis(3)),
            Err(e) => return Err(RewardError::io("waiting for the compiler", e)),
        }
    };
    // Leftover helpers (linker, node workers) go with the group.
    // SAFETY: signalling our own child's process group.
    unsafe { libc::kill(-pid, libc::SIGKILL) };
    let _ = out_t.join();
    let stderr = String::from_utf8_lossy(&err_t.join().unwrap_or_default()).into_owned();
    use std::os::unix::process::ExitStatusExt;
    Ok(CagedOutput { success: status.success() && !timed_out, stderr, timed_out, signal: status.signal() })
}

/// Starts `cmd` in `dir` with a cleared environment, its own process group, data and
/// file-size limits, inside the jail of `policy` (unless `mode` says otherwise); stdout and
/// stderr are piped, and stdin too when `stdin` is set.
pub(crate) fn spawn_caged(
    mut cmd: Command,
    dir: &Path,
    limits: CompileLimits,
    policy: &JailPolicy,
    mode: JailMode,
    stdin: bool,
) -> Result<std::process::Child, RewardError> {
    let mem = limits.memory_bytes;
    let fsize = limits.output_file_bytes;
    cmd.current_dir(dir)
        .env_clear()
        .env("PATH", "/usr/bin:/bin")
        .env("HOME", dir)
        .env("TMPDIR", dir)
        .env("LANG", "C")
        // node would read /etc/ssl/openssl.cnf, which the jail does not allow.
        .env("OPENSSL_CONF", "/dev/null")
        .stdin(if stdin { Stdio::piped() } else { Stdio::null() })
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    // SAFETY: only async-signal-safe calls (setpgid, setrlimit) between fork and exec.
    unsafe {
        cmd.pre_exec(move || {
            libc::setpgid(0, 0);
            let lim = libc::rlimit { rlim_cur: mem, rlim_max: mem };
            libc::setrlimit(libc::RLIMIT_DATA, &lim);
            let no_core = libc::rlimit { rlim_cur: 0, rlim_max: 0 };
            libc::setrlimit(libc::RLIMIT_CORE, &no_core);
            let file = libc::rlimit { rlim_cur: fsize, rlim_max: fsize };
            libc::setrlimit(libc::RLIMIT_FSIZE, &file);
            Ok(())
        });
    }
    // The jail's hooks run after the limits above, right before exec.
    jail::confine(&mut cmd, policy, mode)?;
    cmd.spawn().map_err(|e| match mode {
        JailMode::Required => RewardError::Jail { detail: format!("cannot start the compiler in the jail: {e}") },
        JailMode::Unjailed => RewardError::Toolchain { detail: format!("cannot start the compiler: {e}") },
    })
}
