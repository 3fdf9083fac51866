//! Compiling snippets to wasm: scan, assemble, run the compiler in the jail, bound and cache
//! the result.
//!
//! The compiler runs in a fresh scratch directory inside the OS jail of [`crate::jail`]
//! (Landlock, no network, `nobody` when root), with a cleared environment, a wall-clock
//! timeout, data-memory and output-file limits; its whole process group is killed on timeout.
//! Its output is refused above [`CompileLimits::max_module_bytes`] or when it declares more
//! linear memory than [`CompileLimits::max_memory_bytes`], before anything is cached.
//! Compiled modules are cached on disk by the SHA-256 of everything that determines the
//! output (compiler version, flags, assembled source), in a directory bounded by
//! [`CompileLimits::cache_bytes`] (oldest modules evicted first), so a hit runs no compiler.

use std::io::Read;
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::Arc;
use std::time::{Duration, Instant, SystemTime};

use dycot_spec::EnvDescriptor;
use sha2::{Digest, Sha256};

use crate::asc_worker;
use crate::error::{Diagnostic, RewardError};
use crate::jail::{self, JailMode, JailPolicy};
use crate::scan::{scan_assemblyscript, scan_rust, SnippetInfo};
use crate::snippet::{assemble_assemblyscript, assemble_rust, Assembled, Lang, LineMap, Snippet};
use crate::toolchain;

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
            max_memory_bytes: crate::runtime::Limits::default().memory_bytes as u64,
            cache_bytes: 512 << 20,
        }
    }
}

/// A snippet compiled to a wasm module, with what the host needs to run and explain it.
#[derive(Debug, Clone)]
pub struct CompiledReward {
    /// Source language.
    pub lang: Lang,
    /// Env id the module was built for.
    pub env: String,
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
    jail: JailMode,
    scan: bool,
    /// Warm AssemblyScript workers shared by this compiler's clones; `None`: a cold `asc`
    /// process per snippet.
    asc_workers: Option<Arc<asc_worker::Pool>>,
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
    /// A compiler caching in `cache_dir` (`None`: no cache) under `limits`, jailed unless
    /// [`jail::set_process_default`] chose otherwise.
    pub fn new(cache_dir: Option<PathBuf>, limits: CompileLimits) -> Self {
        Compiler { cache_dir, limits, jail: jail::process_default(), scan: true, asc_workers: Some(Arc::default()) }
    }

    /// Compiles AssemblyScript with a fresh `asc` process per snippet instead of warm workers
    /// (slower: node and the compiler start every time).
    pub fn cold_asc(mut self) -> Self {
        self.asc_workers = None;
        self
    }

    /// Sets whether compilers run jailed ([`JailMode::Required`], the default) or not.
    pub fn with_jail(mut self, mode: JailMode) -> Self {
        self.jail = mode;
        self
    }

    /// Compiles without the token scanner: a security-testing switch that shows the jail holds
    /// on its own. [`Compiler::compile`] refuses it unless the jail is required and available.
    /// Modules built this way are never cached.
    pub fn skip_scan(mut self) -> Self {
        self.scan = false;
        self
    }

    /// How many warm AssemblyScript workers this compiler (and its clones) started; each
    /// compiles up to [`asc_worker::MAX_JOBS`] snippets and is replaced after a compiler
    /// exception or a limit.
    pub fn asc_workers_started(&self) -> u64 {
        self.asc_workers.as_ref().map_or(0, |p| p.started())
    }

    /// The limits this compiler runs under.
    pub fn limits(&self) -> &CompileLimits {
        &self.limits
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
    pub fn compile(&self, snippet: &Snippet, env: &EnvDescriptor) -> Result<CompiledReward, RewardError> {
        env.validate().map_err(|e| RewardError::Descriptor { detail: e.to_string() })?;
        if snippet.source.len() > MAX_SNIPPET_BYTES {
            return Err(RewardError::Rejected {
                construct: "snippet size".into(),
                line: 1,
                why: format!("{} bytes; at most 256 KiB", snippet.source.len()),
            });
        }
        let info = if self.scan {
            Self::scan(snippet)?
        } else {
            if self.jail != JailMode::Required || !jail::status().available {
                return Err(RewardError::Jail {
                    detail: "skipping the scanner is allowed only with the compiler jail active".into(),
                });
            }
            unscanned_info(&snippet.source)
        };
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
            env: env.id.clone(),
            wasm: Arc::new(wasm),
            hash: hash.clone(),
            components: info.components.clone(),
            has_state: info.has_state,
            line_map: assembled.line_map,
            cache_hit,
            compile_seconds: secs,
        };
        let cache = self.cache_dir.as_deref().filter(|_| self.scan);
        if let Some(wasm) = cache.and_then(|dir| self.cached(dir, &hash)) {
            return Ok(done(wasm, true, 0.0));
        }
        let start = Instant::now();
        let wasm = match snippet.lang {
            Lang::Rust => self.run_rustc(&assembled)?,
            Lang::AssemblyScript => self.run_asc(&assembled)?,
        };
        let secs = start.elapsed().as_secs_f64();
        check_module(&wasm, &self.limits)?;
        if let Some(dir) = cache {
            store_atomically(dir, &format!("{hash}.wasm"), &wasm);
            evict(dir, self.limits.cache_bytes);
        }
        Ok(done(wasm, false, secs))
    }

    fn run_rustc(&self, a: &Assembled) -> Result<Vec<u8>, RewardError> {
        let tc = toolchain::rust().map_err(|detail| RewardError::Toolchain { detail })?;
        let dir = Scratch::new()?;
        let src = dir.0.join("reward.rs");
        std::fs::write(&src, &a.source).map_err(|e| RewardError::io("writing the snippet", e))?;
        let mut cmd = Command::new(&tc.rustc);
        cmd.args(RUST_FLAGS).arg("-o").arg("reward.wasm").arg("reward.rs");
        let policy = tc.jail_policy(&dir.0);
        let out = self.caged(cmd, &dir.0, &policy)?;
        let redact = Redactions::new(&[(&dir.0, "."), (&tc.sysroot, "<sysroot>")]);
        let diagnostics = redact.diagnostics(parse_rustc_json(&out.stderr, &a.line_map));
        if out.success {
            return self.read_module(&dir.0.join("reward.wasm"));
        }
        if let Some(limit) = out.limit_hit(&self.limits, &diagnostics) {
            return Err(limit);
        }
        Err(RewardError::Compile { diagnostics: with_fallback(diagnostics, &redact.text(&out.stderr)) })
    }

    fn run_asc(&self, a: &Assembled) -> Result<Vec<u8>, RewardError> {
        let tc = toolchain::asc().map_err(|detail| RewardError::Toolchain { detail })?;
        let tc = if self.jail == JailMode::Required && jail::status().drops_to_nobody {
            tc.for_jail().map_err(|detail| RewardError::Jail { detail })?
        } else {
            tc
        };
        if let Some(pool) = &self.asc_workers {
            let done = pool.compile(&tc, ASC_FLAGS, self.limits, self.jail, &a.source, |p| self.read_module(p))?;
            if let Some(wasm) = done.wasm {
                return wasm;
            }
            return Err(self.asc_failure(&tc, &done.root, done.out, a));
        }
        let dir = Scratch::new()?;
        std::fs::write(dir.0.join("reward.ts"), &a.source).map_err(|e| RewardError::io("writing the snippet", e))?;
        let heap_mb = (self.limits.memory_bytes >> 20).clamp(64, 4096) / 2;
        let mut cmd = Command::new(&tc.node);
        // With source maps on, asc.js runs in this process instead of starting a second node.
        cmd.arg(format!("--max-old-space-size={heap_mb}"))
            .arg("--enable-source-maps")
            .arg(&tc.asc_js)
            .arg("reward.ts")
            .args(ASC_FLAGS)
            .arg("-o")
            .arg("reward.wasm");
        let policy = tc.jail_policy(&dir.0);
        let out = self.caged(cmd, &dir.0, &policy)?;
        if out.success && dir.0.join("reward.wasm").exists() {
            return self.read_module(&dir.0.join("reward.wasm"));
        }
        Err(self.asc_failure(&tc, &dir.0, out, a))
    }

    /// The error for an asc run that produced no module, with host paths redacted.
    fn asc_failure(&self, tc: &toolchain::AscToolchain, dir: &Path, out: CagedOutput, a: &Assembled) -> RewardError {
        let package = tc.package_root();
        let redact = Redactions::new(&[(dir, "."), (&package, "<assemblyscript>"), (&tc.node, "node")]);
        let diagnostics = redact.diagnostics(parse_asc(&out.stderr, &a.line_map));
        if let Some(limit) = out.limit_hit(&self.limits, &diagnostics) {
            return limit;
        }
        RewardError::Compile { diagnostics: with_fallback(diagnostics, &redact.text(&out.stderr)) }
    }

    /// Reads a compiled module, refusing one above the size cap before reading it.
    fn read_module(&self, path: &Path) -> Result<Vec<u8>, RewardError> {
        let len = std::fs::metadata(path).map_err(|e| RewardError::io("reading the module", e))?.len();
        if len > self.limits.max_module_bytes {
            return Err(module_too_large(len, &self.limits));
        }
        std::fs::read(path).map_err(|e| RewardError::io("reading the module", e))
    }

    /// A cached module for `hash`, if present and still within the limits; a hit is marked
    /// recently used.
    fn cached(&self, dir: &Path, hash: &str) -> Option<Vec<u8>> {
        let path = dir.join(format!("{hash}.wasm"));
        let len = std::fs::metadata(&path).ok()?.len();
        if len > self.limits.max_module_bytes {
            return None;
        }
        let wasm = std::fs::read(&path).ok()?;
        if !wasm.starts_with(b"\0asm") || check_module(&wasm, &self.limits).is_err() {
            return None;
        }
        if let Ok(f) = std::fs::File::options().append(true).open(&path) {
            let _ = f.set_modified(SystemTime::now());
        }
        Some(wasm)
    }

    /// Runs `cmd` in `dir` jailed by `policy`, with a cleared environment, its own process
    /// group, data and file-size limits and a wall-clock timeout.
    fn caged(&self, cmd: Command, dir: &Path, policy: &JailPolicy) -> Result<CagedOutput, RewardError> {
        caged(cmd, dir, self.limits, policy, self.jail)
    }
}

/// What the host needs from a snippet compiled with the scanner off: the component names of
/// `c.add("name", …)` calls and whether it declares `State`, found on plain text.
fn unscanned_info(source: &str) -> SnippetInfo {
    let mut info = SnippetInfo::default();
    let mut rest = source;
    while let Some(pos) = rest.find(".add(\"") {
        rest = &rest[pos + 6..];
        let name: String = rest.chars().take_while(|c| c.is_ascii_alphanumeric() || *c == '_').collect();
        if rest[name.len()..].starts_with('"')
            && crate::scan::valid_component_name(&name)
            && !info.components.contains(&name)
        {
            info.components.push(name);
        }
    }
    info.has_state = source.contains("struct State") || source.contains("class State");
    info
}

fn module_too_large(len: u64, limits: &CompileLimits) -> RewardError {
    RewardError::CompilerLimit {
        resource: "module size".into(),
        detail: format!("the module is {} KiB; at most {} KiB", len >> 10, limits.max_module_bytes >> 10),
    }
}

/// Refuses a module above the size cap or declaring more linear memory than the run-time
/// limit allows (it would be refused at instantiation after costing host memory).
fn check_module(wasm: &[u8], limits: &CompileLimits) -> Result<(), RewardError> {
    if wasm.len() as u64 > limits.max_module_bytes {
        return Err(module_too_large(wasm.len() as u64, limits));
    }
    for payload in wasmparser::Parser::new(0).parse_all(wasm) {
        let Ok(wasmparser::Payload::MemorySection(reader)) = payload else { continue };
        for memory in reader.into_iter().flatten() {
            let bytes = memory.initial.saturating_mul(65536);
            if bytes > limits.max_memory_bytes {
                return Err(RewardError::CompilerLimit {
                    resource: "declared memory".into(),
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

/// Host paths replaced in compiler output, so diagnostics never show the host's layout.
struct Redactions(Vec<(String, &'static str)>);

impl Redactions {
    fn new(pairs: &[(&Path, &'static str)]) -> Self {
        let mut v: Vec<(String, &'static str)> = Vec::new();
        for (p, with) in pairs {
            let s = p.to_string_lossy().into_owned();
            if s.len() > 1 {
                if let Ok(real) = std::fs::canonicalize(p) {
                    let r = real.to_string_lossy().into_owned();
                    if r != s {
                        v.push((r, with));
                    }
                }
                v.push((s, with));
            }
        }
        // Longest first, so a path is never cut inside a longer one.
        v.sort_by_key(|(p, _)| std::cmp::Reverse(p.len()));
        Redactions(v)
    }

    fn text(&self, t: &str) -> String {
        let mut out = t.to_string();
        for (p, with) in &self.0 {
            out = out.replace(&format!("file://{p}"), with).replace(p.as_str(), with);
        }
        out
    }

    fn diagnostics(&self, mut d: Vec<Diagnostic>) -> Vec<Diagnostic> {
        for x in &mut d {
            x.message = self.text(&x.message);
        }
        d
    }
}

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

/// Removes the least recently used modules until the cache holds at most 3/4 of `cap`
/// bytes, once it holds more than `cap`.
fn evict(dir: &Path, cap: u64) {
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

/// How one compiler run ended.
pub(crate) struct CagedOutput {
    pub success: bool,
    pub stderr: String,
    pub timed_out: bool,
    pub signal: Option<i32>,
}

impl CagedOutput {
    fn limit_hit(&self, limits: &CompileLimits, diagnostics: &[Diagnostic]) -> Option<RewardError> {
        if self.timed_out {
            return Some(RewardError::CompilerLimit {
                resource: "time".into(),
                detail: format!("killed after {:.1} s", limits.timeout.as_secs_f64()),
            });
        }
        if self.signal == Some(libc::SIGXFSZ) {
            return Some(RewardError::CompilerLimit {
                resource: "output size".into(),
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
                resource: "memory".into(),
                detail: format!("compiler stopped at the {} MiB limit", limits.memory_bytes >> 20),
            });
        }
        if self.stderr.contains("has overflowed its stack") {
            return Some(RewardError::CompilerLimit {
                resource: "stack".into(),
                detail: "the compiler overflowed its stack (nesting too deep)".into(),
            });
        }
        let signal = self.signal.filter(|_| !diagnostics.iter().any(|d| d.level == "error"))?;
        let detail: Vec<&str> = self.stderr.lines().filter(|l| !l.trim().is_empty()).take(4).collect();
        Some(RewardError::CompilerCrash { signal, name: signal_name(signal).into(), detail: detail.join(" | ") })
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
fn caged(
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
        let ours: Vec<&serde_json::Value> =
            spans.iter().filter(|s| s["file_name"].as_str() == Some("reward.rs")).collect();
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
            if let (Some(d), Some((l, c))) =
                (out.last_mut(), inner.split_once(')').and_then(|(lc, _)| lc.split_once(',')))
            {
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
