//! Compiling snippets to wasm: scan, assemble, run the compiler in a cage, cache the result.
//!
//! The compiler runs in a fresh scratch directory with a cleared environment, a wall-clock
//! timeout and a data-segment memory limit; its whole process group is killed on timeout.
//! Compiled modules are cached on disk by the SHA-256 of everything that determines the
//! output (compiler version, flags, assembled source), so a hit runs no compiler.

use std::io::Read;
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::Arc;
use std::time::{Duration, Instant};

use dycot_envs::EnvDescriptor;
use sha2::{Digest, Sha256};

use crate::error::{Diagnostic, RewardError};
use crate::scan::{scan_assemblyscript, scan_rust, SnippetInfo};
use crate::snippet::{assemble_assemblyscript, assemble_rust, Assembled, Lang, LineMap, Snippet};
use crate::toolchain;

/// Resource limits for one compiler run.
#[derive(Debug, Clone, Copy)]
pub struct CompileLimits {
    /// Wall-clock limit for the compiler process.
    pub timeout: Duration,
    /// Limit on the compiler's data memory (`RLIMIT_DATA`), bytes.
    pub memory_bytes: u64,
}

impl Default for CompileLimits {
    fn default() -> Self {
        CompileLimits { timeout: Duration::from_secs(60), memory_bytes: 1536 << 20 }
    }
}

/// A snippet compiled to a wasm module, with what the host needs to run and explain it.
#[derive(Debug, Clone)]
pub struct CompiledReward {
    /// Source language.
    pub lang: Lang,
    /// Env id the module was built for.
    pub env: &'static str,
    /// The wasm bytes.
    pub wasm: Arc<Vec<u8>>,
    /// Hex SHA-256 cache key.
    pub hash: String,
    /// Component names in snippet order.
    pub components: Vec<String>,
    /// Whether the snippet keeps per-env state.
    pub has_state: bool,
    /// Where the snippet sits in the assembled program.
    pub line_map: LineMap,
    /// The module came from the cache (no compiler ran).
    pub cache_hit: bool,
    /// Seconds spent compiling (0 on a cache hit).
    pub compile_seconds: f64,
}

/// Compiles snippets, caching results.
#[derive(Debug, Clone)]
pub struct Compiler {
    cache_dir: Option<PathBuf>,
    limits: CompileLimits,
}

/// The default cache directory: `$DYCOT_CACHE_DIR/wasm`, else `~/.cache/dycot/wasm`.
pub fn default_cache_dir() -> PathBuf {
    if let Some(d) = std::env::var_os("DYCOT_CACHE_DIR") {
        return PathBuf::from(d).join("wasm");
    }
    let home = std::env::var_os("HOME").map(PathBuf::from).unwrap_or_else(std::env::temp_dir);
    home.join(".cache/dycot/wasm")
}

const RUST_FLAGS: &[&str] = &[
    "--edition=2021",
    "--crate-type=cdylib",
    "--crate-name=reward",
    "--target=wasm32-unknown-unknown",
    "-Copt-level=2",
    "-Cpanic=abort",
    "-Cdebuginfo=0",
    "-Cstrip=debuginfo",
    "-Ccodegen-units=1",
    "-Ctarget-feature=+bulk-memory,+nontrapping-fptoint,+sign-ext,+mutable-globals,+simd128",
    "-Clink-arg=-zstack-size=262144",
    "-Awarnings",
    "--error-format=json",
];

const ASC_FLAGS: &[&str] = &["-O3", "--runtime", "incremental", "--use", "abort=reward/__dycot_abort", "--noColors"];

impl Default for Compiler {
    fn default() -> Self {
        Compiler::new(Some(default_cache_dir()), CompileLimits::default())
    }
}

impl Compiler {
    /// A compiler caching in `cache_dir` (`None`: no cache) under `limits`.
    pub fn new(cache_dir: Option<PathBuf>, limits: CompileLimits) -> Self {
        Compiler { cache_dir, limits }
    }

    /// Scans a snippet without compiling it.
    pub fn scan(snippet: &Snippet) -> Result<SnippetInfo, RewardError> {
        let info = match snippet.lang {
            Lang::Rust => scan_rust(&snippet.source)?,
            Lang::AssemblyScript => scan_assemblyscript(&snippet.source)?,
        };
        Ok(info)
    }

    /// Scans, assembles and compiles `snippet` for env `env`.
    pub fn compile(&self, snippet: &Snippet, env: &'static EnvDescriptor) -> Result<CompiledReward, RewardError> {
        if snippet.source.len() > 256 * 1024 {
            return Err(RewardError::Rejected {
                construct: "snippet size".into(),
                line: 1,
                why: format!("{} bytes; at most 256 KiB", snippet.source.len()),
            });
        }
        let info = Self::scan(snippet)?;
        let (assembled, tool_id) = match snippet.lang {
            Lang::Rust => {
                let tc = toolchain::rust().map_err(|detail| RewardError::Toolchain { detail })?;
                (assemble_rust(env, &info, &snippet.source), format!("{}|{}", tc.version, RUST_FLAGS.join(" ")))
            }
            Lang::AssemblyScript => {
                let tc = toolchain::asc().map_err(|detail| RewardError::Toolchain { detail })?;
                (
                    assemble_assemblyscript(env, &info, &snippet.source),
                    format!("asc {}|{}", tc.version, ASC_FLAGS.join(" ")),
                )
            }
        };
        let hash = {
            let mut h = Sha256::new();
            h.update(b"dycot-wasm-cache-v1\0");
            h.update(snippet.lang.as_str());
            h.update(b"\0");
            h.update(tool_id.as_bytes());
            h.update(b"\0");
            h.update(assembled.source.as_bytes());
            hex::encode(h.finalize())
        };
        let done = |wasm: Vec<u8>, cache_hit: bool, secs: f64| CompiledReward {
            lang: snippet.lang,
            env: env.id,
            wasm: Arc::new(wasm),
            hash: hash.clone(),
            components: info.components.clone(),
            has_state: info.has_state,
            line_map: assembled.line_map,
            cache_hit,
            compile_seconds: secs,
        };
        if let Some(dir) = &self.cache_dir {
            if let Ok(wasm) = std::fs::read(dir.join(format!("{hash}.wasm"))) {
                if wasm.starts_with(b"\0asm") {
                    return Ok(done(wasm, true, 0.0));
                }
            }
        }
        let start = Instant::now();
        let wasm = match snippet.lang {
            Lang::Rust => self.run_rustc(&assembled)?,
            Lang::AssemblyScript => self.run_asc(&assembled)?,
        };
        let secs = start.elapsed().as_secs_f64();
        if let Some(dir) = &self.cache_dir {
            store_atomically(dir, &format!("{hash}.wasm"), &wasm);
        }
        Ok(done(wasm, false, secs))
    }

    fn run_rustc(&self, a: &Assembled) -> Result<Vec<u8>, RewardError> {
        let tc = toolchain::rust().map_err(|detail| RewardError::Toolchain { detail })?;
        let dir = Scratch::new()?;
        let src = dir.0.join("reward.rs");
        std::fs::write(&src, &a.source).map_err(|e| RewardError::io("writing the snippet", e))?;
        let mut cmd = Command::new(&tc.rustc);
        cmd.args(RUST_FLAGS).arg("-o").arg(dir.0.join("reward.wasm")).arg("reward.rs");
        let out = caged(cmd, &dir.0, self.limits)?;
        let diagnostics = parse_rustc_json(&out.stderr, &a.line_map);
        if out.success {
            return std::fs::read(dir.0.join("reward.wasm")).map_err(|e| RewardError::io("reading the module", e));
        }
        if let Some(limit) = out.limit_hit(&self.limits, &diagnostics) {
            return Err(limit);
        }
        Err(RewardError::Compile { diagnostics: with_fallback(diagnostics, &out.stderr) })
    }

    fn run_asc(&self, a: &Assembled) -> Result<Vec<u8>, RewardError> {
        let tc = toolchain::asc().map_err(|detail| RewardError::Toolchain { detail })?;
        let dir = Scratch::new()?;
        std::fs::write(dir.0.join("reward.ts"), &a.source).map_err(|e| RewardError::io("writing the snippet", e))?;
        let heap_mb = (self.limits.memory_bytes >> 20).clamp(64, 4096) / 2;
        let mut cmd = Command::new(&tc.node);
        cmd.arg(format!("--max-old-space-size={heap_mb}"))
            .arg(&tc.asc_js)
            .arg("reward.ts")
            .args(ASC_FLAGS)
            .arg("-o")
            .arg("reward.wasm");
        let out = caged(cmd, &dir.0, self.limits)?;
        let diagnostics = parse_asc(&out.stderr, &a.line_map);
        if out.success && dir.0.join("reward.wasm").exists() {
            return std::fs::read(dir.0.join("reward.wasm")).map_err(|e| RewardError::io("reading the module", e));
        }
        if let Some(limit) = out.limit_hit(&self.limits, &diagnostics) {
            return Err(limit);
        }
        Err(RewardError::Compile { diagnostics: with_fallback(diagnostics, &out.stderr) })
    }
}

/// A scratch directory removed on drop.
struct Scratch(PathBuf);

impl Scratch {
    fn new() -> Result<Self, RewardError> {
        toolchain::tempfile_dir().map(Scratch).map_err(|e| RewardError::io("creating a scratch directory", e))
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn store_atomically(dir: &Path, name: &str, bytes: &[u8]) {
    // The cache is an optimisation: failing to write it is not an error.
    if std::fs::create_dir_all(dir).is_err() {
        return;
    }
    let tmp = dir.join(format!(".{name}.{}.tmp", std::process::id()));
    if std::fs::write(&tmp, bytes).is_ok() {
        let _ = std::fs::rename(&tmp, dir.join(name));
    }
}

struct CagedOutput {
    success: bool,
    stderr: String,
    timed_out: bool,
    signal: Option<i32>,
}

impl CagedOutput {
    fn limit_hit(&self, limits: &CompileLimits, diagnostics: &[Diagnostic]) -> Option<RewardError> {
        if self.timed_out {
            return Some(RewardError::CompilerLimit {
                resource: "time".into(),
                detail: format!("killed after {:.1} s", limits.timeout.as_secs_f64()),
            });
        }
        let oom = self.stderr.contains("memory allocation of")
            || self.stderr.contains("out of memory")
            || self.stderr.contains("JavaScript heap out of memory")
            || self.stderr.contains("Cannot allocate memory");
        let crashed = self.signal.is_some() && !diagnostics.iter().any(|d| d.level == "error");
        (oom || crashed).then(|| RewardError::CompilerLimit {
            resource: "memory".into(),
            detail: format!("compiler stopped at the {} MiB limit", limits.memory_bytes >> 20),
        })
    }
}

/// Runs `cmd` in `dir` with a cleared environment, its own process group, a data limit and a
/// wall-clock timeout.
fn caged(mut cmd: Command, dir: &Path, limits: CompileLimits) -> Result<CagedOutput, RewardError> {
    let mem = limits.memory_bytes;
    cmd.current_dir(dir)
        .env_clear()
        .env("PATH", "/usr/bin:/bin")
        .env("HOME", dir)
        .env("TMPDIR", dir)
        .env("LANG", "C")
        .stdin(Stdio::null())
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
            Ok(())
        });
    }
    let mut child = cmd.spawn().map_err(|e| RewardError::Toolchain { detail: format!("cannot start the compiler: {e}") })?;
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
    unsafe { libc::kill(-pid, libc::SIGKILL) };
    let _ = out_t.join();
    let stderr = String::from_utf8_lossy(&err_t.join().unwrap_or_default()).into_owned();
    use std::os::unix::process::ExitStatusExt;
    Ok(CagedOutput { success: status.success() && !timed_out, stderr, timed_out, signal: status.signal() })
}

fn with_fallback(mut diagnostics: Vec<Diagnostic>, stderr: &str) -> Vec<Diagnostic> {
    if !diagnostics.iter().any(|d| d.level == "error") {
        let text: String = stderr.lines().filter(|l| !l.trim().is_empty()).take(8).collect::<Vec<_>>().join("\n");
        diagnostics.push(Diagnostic {
            level: "error".into(),
            code: None,
            message: if text.is_empty() { "the compiler failed without a message".into() } else { text },
            line: None,
            column: None,
        });
    }
    diagnostics
}

/// Parses rustc's `--error-format=json` lines into snippet-relative diagnostics.
fn parse_rustc_json(stderr: &str, map: &LineMap) -> Vec<Diagnostic> {
    let mut out = Vec::new();
    for line in stderr.lines() {
        let Ok(v) = serde_json::from_str::<serde_json::Value>(line) else { continue };
        let level = v["level"].as_str().unwrap_or("error");
        if !matches!(level, "error" | "warning") {
            continue;
        }
        let message = v["message"].as_str().unwrap_or("").to_string();
        if message.starts_with("aborting due to") || message.contains("previous error") {
            continue;
        }
        let code = v["code"]["code"].as_str().map(str::to_string);
        let spans = v["spans"].as_array().cloned().unwrap_or_default();
        // Prefer a span in the assembled file over one inside the standard library.
        let ours: Vec<&serde_json::Value> = spans.iter().filter(|s| s["file_name"].as_str() == Some("reward.rs")).collect();
        let primary = ours
            .iter()
            .find(|s| s["is_primary"].as_bool() == Some(true))
            .or(ours.first())
            .copied()
            .or_else(|| spans.iter().find(|s| s["is_primary"].as_bool() == Some(true)));
        let (mut sline, mut scol, mut label) = (None, None, None);
        if let Some(s) = primary {
            let l = s["line_start"].as_u64().unwrap_or(0) as u32;
            sline = map.to_snippet(l);
            if sline.is_some() {
                scol = s["column_start"].as_u64().map(|c| c as u32);
            }
            label = s["label"].as_str().map(str::to_string);
        }
        // Notes and help ("help: consider ...") are what a repair needs most.
        let mut extra: Vec<String> = Vec::new();
        if let Some(l) = label.filter(|l| !l.is_empty()) {
            extra.push(l);
        }
        for child in v["children"].as_array().into_iter().flatten() {
            if let Some(m) = child["message"].as_str() {
                extra.push(format!("{}: {m}", child["level"].as_str().unwrap_or("note")));
            }
        }
        let message = if extra.is_empty() { message } else { format!("{message} ({})", extra.join("; ")) };
        let message = crate::scan::rust_unroute_names(&relocate_mentions(&message, "reward.rs:", map));
        out.push(Diagnostic { level: level.to_string(), code, message, line: sline, column: scol });
    }
    out
}

/// Parses asc's diagnostics (`ERROR TS2304: Cannot find name 'x'.` … `reward.ts(12,5)`).
fn parse_asc(stderr: &str, map: &LineMap) -> Vec<Diagnostic> {
    let mut out: Vec<Diagnostic> = Vec::new();
    for line in stderr.lines() {
        let t = line.trim();
        let head = ["ERROR", "WARNING"].iter().find(|h| t.starts_with(*h));
        if let Some(h) = head {
            let rest = t[h.len()..].trim();
            let (code, message) = match rest.split_once(':') {
                Some((c, m)) if !c.contains(' ') => (Some(c.trim().to_string()), m.trim().to_string()),
                _ => (None, rest.to_string()),
            };
            out.push(Diagnostic {
                level: if *h == "ERROR" { "error".into() } else { "warning".into() },
                code,
                message,
                line: None,
                column: None,
            });
        } else if let Some(pos) = t.find("reward.ts(") {
            let inner = &t[pos + "reward.ts(".len()..];
            if let (Some(d), Some((l, c))) = (out.last_mut(), inner.split_once(')').and_then(|(lc, _)| lc.split_once(','))) {
                if d.line.is_none() {
                    let l: u32 = l.parse().unwrap_or(0);
                    d.line = map.to_snippet(l);
                    d.column = d.line.and(c.parse().ok());
                }
            }
        }
    }
    out
}

/// Rewrites `reward.rs:LINE:COL` mentions in compiler text into snippet lines.
fn relocate_mentions(text: &str, file: &str, map: &LineMap) -> String {
    let mut out = String::with_capacity(text.len());
    let mut rest = text;
    while let Some(pos) = rest.find(file) {
        out.push_str(&rest[..pos]);
        let after = &rest[pos + file.len()..];
        let digits = after.chars().take_while(|c| c.is_ascii_digit()).count();
        let line: Option<u32> = after[..digits].parse().ok();
        let mut tail = &after[digits..];
        if let Some(t) = tail.strip_prefix(':') {
            let d = t.chars().take_while(|c| c.is_ascii_digit()).count();
            tail = &t[d..];
        }
        match line.and_then(|l| map.to_snippet(l)) {
            Some(l) => out.push_str(&format!("line {l}")),
            None => out.push_str("generated code"),
        }
        rest = tail;
    }
    out.push_str(rest);
    out
}
