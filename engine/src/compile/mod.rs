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

mod asc_worker;
mod cage;
mod diagnostics;
mod limits;
mod output;

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::Arc;
use std::time::{Instant, SystemTime};

use dycot_interface::EnvDescriptor;
use sha2::{Digest, Sha256};

use cage::{caged, CagedOutput, Scratch};
use diagnostics::{parse_asc, parse_rustc_json, suggest_similar, with_fallback, Redactions};
pub use limits::{CompileLimits, DEFAULT_MEMORY_BYTES, MAX_SNIPPET_BYTES};
pub(crate) use output::left;
use output::{check_module, evict, read_compiler_output, store_atomically};

use crate::error::RewardError;
use crate::jail::{self, JailMode, JailPolicy};
use crate::scan::{scan_assemblyscript, scan_rust, SnippetInfo};
use crate::snippet::{assemble_assemblyscript, assemble_rust, Assembled, Lang, LineMap, Snippet};
use crate::toolchain;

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
    /// Toolchains chosen by the caller instead of the probed ones.
    rust: Option<toolchain::RustToolchain>,
    asc: Option<toolchain::AscToolchain>,
}

/// The default cache directory: `$DYCOT_CACHE_DIR/wasm`, else `~/.cache/dycot/wasm`.
pub fn default_cache_dir() -> PathBuf {
    if let Some(d) = std::env::var_os("DYCOT_CACHE_DIR") {
        return PathBuf::from(d).join("wasm");
    }
    let home = std::env::var_os("HOME").map(PathBuf::from).unwrap_or_else(std::env::temp_dir);
    home.join(".cache/dycot/wasm")
}

/// rustc's flags for a Rust snippet. `-disable-lsr`: LLVM's loop strength reduction rewrites
/// the glue's per-transition loads as `i32.add` of a running pointer and a constant, which
/// wasm cannot fold into a load's `offset=` (the add may wrap), so Cranelift computes every
/// address with an extra instruction; without it the loads read `offset=K` from the record's
/// base (the benchmark reward: 39.0 -> 34.9 ns per transition, README "The sandbox and the
/// fuzzer").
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
    "-Cllvm-args=-disable-lsr",
    "-Ctarget-feature=+bulk-memory,+nontrapping-fptoint,+sign-ext,+mutable-globals,+simd128",
    "-Clink-arg=-zstack-size=262144",
    "-Awarnings",
    "--error-format=json",
];

/// `--runtime minimal`: the TLSF heap and a mark-and-sweep collector with no shadow stack (the
/// incremental runtime's spills of every reference around every call: 98 -> 124 ns per
/// transition of the benchmark reward); the glue collects at the end of every batch, when no
/// guest frame holds a reference. `-O2` without `--converge`: since the prelude's classes are
/// views read at constant offsets, neither `-O3` nor rerunning binaryen's passes to a fixed
/// point speeds the benchmark reward up beyond the machine's noise (README, "The sandbox and
/// the fuzzer"), and on a warm worker they cost 0.26 s (`-O3`) and 0.48 s (`--converge`)
/// against 0.20 s.
const ASC_FLAGS: &[&str] = &["-O2", "--runtime", "minimal", "--use", "abort=reward/__dycot_abort", "--noColors"];

impl Default for Compiler {
    fn default() -> Self {
        Compiler::new(Some(default_cache_dir()), CompileLimits::default())
    }
}

impl Compiler {
    /// A compiler caching in `cache_dir` (`None`: no cache) under `limits`, jailed unless
    /// [`jail::set_process_default`] chose otherwise.
    pub fn new(cache_dir: Option<PathBuf>, limits: CompileLimits) -> Self {
        Compiler {
            cache_dir,
            limits,
            jail: jail::process_default(),
            scan: true,
            asc_workers: Some(Arc::default()),
            rust: None,
            asc: None,
        }
    }

    /// Compiles Rust with `tc` instead of the first toolchain [`toolchain::rust`] finds. It
    /// runs in the same jail, and its output is trusted no more than any compiler's.
    pub fn with_rust_toolchain(mut self, tc: toolchain::RustToolchain) -> Self {
        self.rust = Some(tc);
        self
    }

    /// Compiles AssemblyScript with `tc` instead of the one [`toolchain::asc`] finds.
    pub fn with_asc_toolchain(mut self, tc: toolchain::AscToolchain) -> Self {
        self.asc = Some(tc);
        self
    }

    fn rust_toolchain(&self) -> Result<toolchain::RustToolchain, RewardError> {
        match &self.rust {
            Some(tc) => Ok(tc.clone()),
            None => toolchain::rust().map_err(|detail| RewardError::Toolchain { detail }),
        }
    }

    fn asc_toolchain(&self) -> Result<toolchain::AscToolchain, RewardError> {
        match &self.asc {
            Some(tc) => Ok(tc.clone()),
            None => toolchain::asc().map_err(|detail| RewardError::Toolchain { detail }),
        }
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
                let tc = self.rust_toolchain()?;
                (assemble_rust(env, &info, &snippet.source), format!("{}|{}", tc.version, RUST_FLAGS.join(" ")))
            }
            Lang::AssemblyScript => {
                let tc = self.asc_toolchain()?;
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
            Lang::AssemblyScript => self.run_asc(&assembled).map_err(|e| with_suggestions(e, env))?,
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
        let tc = self.rust_toolchain()?;
        let tc = if jail::runs_as_jail_user(self.jail) {
            tc.for_jail().map_err(|detail| RewardError::Jail { detail })?
        } else {
            tc
        };
        let dir = Scratch::new()?;
        let src = dir.path().join("reward.rs");
        std::fs::write(&src, &a.source).map_err(|e| RewardError::io("writing the snippet", e))?;
        let mut cmd = Command::new(&tc.rustc);
        cmd.args(RUST_FLAGS).arg("-o").arg("reward.wasm").arg("reward.rs");
        let policy = tc.jail_policy(dir.path());
        let out = self.caged(cmd, dir.path(), &policy)?;
        let redact = Redactions::new(&[(dir.path(), "."), (&tc.sysroot, "<sysroot>")]);
        let diagnostics = redact.diagnostics(parse_rustc_json(&out.stderr, &a.line_map));
        if out.success {
            return self.read_module(&dir.path().join("reward.wasm"));
        }
        if let Some(limit) = out.limit_hit(&self.limits, &diagnostics) {
            return Err(limit);
        }
        Err(RewardError::Compile { diagnostics: with_fallback(diagnostics, &redact.text(&out.stderr)) })
    }

    fn run_asc(&self, a: &Assembled) -> Result<Vec<u8>, RewardError> {
        let tc = self.asc_toolchain()?;
        let tc = if jail::runs_as_jail_user(self.jail) {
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
        std::fs::write(dir.path().join("reward.ts"), &a.source)
            .map_err(|e| RewardError::io("writing the snippet", e))?;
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
        let policy = tc.jail_policy(dir.path());
        let out = self.caged(cmd, dir.path(), &policy)?;
        if out.success && left(&dir.path().join("reward.wasm")) {
            return self.read_module(&dir.path().join("reward.wasm"));
        }
        Err(self.asc_failure(&tc, dir.path(), out, a))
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

    /// Reads the module a compiler left at `path` in its scratch directory. The compiler is
    /// not trusted with it: the file must be a regular file with one name, owned by the user
    /// the compiler ran as, and within the module cap; no link is followed and at most the
    /// cap is read, whatever the file claims or however it grows.
    fn read_module(&self, path: &Path) -> Result<Vec<u8>, RewardError> {
        read_compiler_output(path, self.compiler_uid(), &self.limits)
    }

    /// The uid a compiler of this compiler runs as: the jail's when it drops to it, else ours.
    fn compiler_uid(&self) -> u32 {
        if jail::runs_as_jail_user(self.jail) {
            jail::JAIL_ID
        } else {
            // SAFETY: no preconditions.
            unsafe { libc::geteuid() }
        }
    }

    /// A cached module for `hash`, if present and still within the limits; a hit is marked
    /// recently used.
    fn cached(&self, dir: &Path, hash: &str) -> Option<Vec<u8>> {
        let path = dir.join(format!("{hash}.wasm"));
        let wasm = dycot_interface::files::read_in(dir, format!("{hash}.wasm"), self.limits.max_module_bytes).ok()?;
        if !wasm.starts_with(b"\0asm") || check_module(&wasm, &self.limits).is_err() {
            return None;
        }
        if let Ok(f) = dycot_interface::files::open_append(&path, 0o600) {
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

/// asc's compile errors about unknown names, with the env's accessor the snippet likely meant.
fn with_suggestions(e: RewardError, env: &EnvDescriptor) -> RewardError {
    let RewardError::Compile { mut diagnostics } = e else { return e };
    let mut names: Vec<&str> = env.observation.iter().chain(&env.quantities).map(|f| f.name.as_str()).collect();
    if let dycot_interface::ActionSpace::Continuous { dims } = &env.action {
        names.extend(dims.iter().map(|f| f.name.as_str()));
    }
    names.extend(["obs", "next", "action", "episode_start", "terminated", "truncated", "env_index"]);
    suggest_similar(&mut diagnostics, &names);
    RewardError::Compile { diagnostics }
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
