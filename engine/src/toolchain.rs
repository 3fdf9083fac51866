//! Finding the compilers that turn snippets into WebAssembly.
//!
//! Rust: a `rustc` whose sysroot has the `wasm32-unknown-unknown` standard library, probed in
//! order: `$DYCOT_WASM_RUSTC`, rustup's `rustc`, every `rustc` on `PATH`, Debian's. A
//! candidate counts only if it really compiles a tiny cdylib to wasm.
//! AssemblyScript: `$DYCOT_ASC`, the project-local `asc` under
//! `guest-sdk/assemblyscript/node_modules`, then `asc` on `PATH`; it needs `node`.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

use serde::Serialize;

/// The apt command that installs a wasm-capable Rust compiler on Debian.
pub const RUST_INSTALL_HINT: &str = "apt-get install -y rustc libstd-rust-dev-wasm32";
/// The command that installs the project-local AssemblyScript compiler.
pub const ASC_INSTALL_HINT: &str = "npm ci --prefix guest-sdk/assemblyscript";

/// One probed compiler.
#[derive(Debug, Clone, Serialize)]
pub struct Probe {
    /// Where the candidate came from (`$DYCOT_WASM_RUSTC`, `rustup`, `PATH`, `debian`, ...).
    pub source: String,
    /// Path of the executable (or script).
    pub path: PathBuf,
    /// Version string, when it ran.
    pub version: Option<String>,
    /// Targets it can build for that matter here.
    pub targets: Vec<String>,
    /// Whether it compiled a wasm test module.
    pub usable: bool,
    /// Why it is not usable.
    pub problem: Option<String>,
}

/// A Rust compiler that can build `wasm32-unknown-unknown` cdylibs.
#[derive(Debug, Clone, Serialize)]
pub struct RustToolchain {
    /// The `rustc` executable.
    pub rustc: PathBuf,
    /// `rustc --version` output.
    pub version: String,
    /// `rustc --print sysroot`.
    pub sysroot: PathBuf,
}

impl RustToolchain {
    /// The linkers rustc may run for wasm32 (`rust-lld` in the sysroot or on the jail's
    /// `PATH`), as found on disk.
    pub fn linkers(&self) -> Vec<PathBuf> {
        let mut v = Vec::new();
        if let Ok(rd) = std::fs::read_dir(self.sysroot.join("lib/rustlib")) {
            for e in rd.flatten() {
                for name in ["bin/rust-lld", "bin/gcc-ld/wasm-ld", "bin/gcc-ld/ld.lld"] {
                    let p = e.path().join(name);
                    if p.is_file() {
                        v.push(p);
                    }
                }
            }
        }
        for dir in ["/usr/bin", "/bin"] {
            for name in ["rust-lld", "wasm-ld"] {
                let p = Path::new(dir).join(name);
                if p.exists() {
                    v.push(p);
                }
            }
        }
        v
    }

    /// This toolchain as the jail's `nobody` can run it: itself when rustc and its sysroot are
    /// readable by others, else (rustup's toolchains under a private home, say) a root-owned
    /// mirror of what a wasm32 compile needs under `/var/cache/dycot/` — `bin/rustc`, the
    /// compiler's shared libraries, the wasm32 standard library and the linkers — made once
    /// (hard links where the file system allows, else copies) and reused.
    pub fn for_jail(&self) -> Result<RustToolchain, String> {
        let rustlib = self.sysroot.join("lib/rustlib");
        if readable_by_others(&self.rustc) && readable_by_others(&rustlib) {
            return Ok(self.clone());
        }
        type Mirrors = std::sync::Mutex<std::collections::HashMap<(PathBuf, PathBuf), Result<RustToolchain, String>>>;
        static MIRRORS: OnceLock<Mirrors> = OnceLock::new();
        let mut made = MIRRORS.get_or_init(Default::default).lock().unwrap_or_else(|p| p.into_inner());
        made.entry((self.rustc.clone(), self.sysroot.clone()))
            .or_insert_with(|| self.mirror(Path::new("/var/cache/dycot")))
            .clone()
    }

    fn mirror(&self, base: &Path) -> Result<RustToolchain, String> {
        use std::os::unix::fs::PermissionsExt;
        let key = path_key(Path::new(&format!("{}\0{}", self.rustc.display(), self.sysroot.display())));
        let dest = base.join(format!("rustc-{}-{key}", file_tag(&self.version)));
        // The compiler keeps its file name (a wrapper may act on its own name).
        let name = self.rustc.file_name().map_or_else(|| "rustc".into(), |n| n.to_os_string());
        let rustc = Path::new("bin").join(&name);
        let done = dest.join(".complete");
        if !done.is_file() {
            let tmp = base.join(format!(".rustc-{key}.{}", std::process::id()));
            let _ = std::fs::remove_dir_all(&tmp);
            let host = self.linkers().into_iter().find_map(|l| {
                l.strip_prefix(self.sysroot.join("lib/rustlib"))
                    .ok()
                    .and_then(|r| r.components().next())
                    .map(|c| c.as_os_str().to_owned())
            });
            let mut parts: Vec<PathBuf> = vec!["lib/rustlib/wasm32-unknown-unknown".into()];
            if let Some(host) = host {
                parts.push(Path::new("lib/rustlib").join(host).join("bin"));
            }
            let made = (|| -> std::io::Result<()> {
                std::fs::create_dir_all(base)?;
                std::fs::set_permissions(base, std::fs::Permissions::from_mode(0o755))?;
                std::fs::create_dir_all(tmp.join("lib"))?;
                std::fs::create_dir_all(tmp.join("bin"))?;
                link_or_copy(&self.rustc, &tmp.join(&rustc))?;
                for e in std::fs::read_dir(self.sysroot.join("lib"))? {
                    let e = e?;
                    if e.file_type()?.is_file() && e.file_name().to_string_lossy().contains(".so") {
                        link_or_copy(&e.path(), &tmp.join("lib").join(e.file_name()))?;
                    }
                }
                for part in &parts {
                    let src = self.sysroot.join(part);
                    if src.is_dir() {
                        copy_tree(&src, &tmp.join(part))?;
                    } else {
                        std::fs::create_dir_all(tmp.join(part).parent().unwrap_or(&tmp))?;
                        link_or_copy(&src, &tmp.join(part))?;
                    }
                }
                for d in [tmp.join("bin"), tmp.join("lib"), tmp.join("lib/rustlib"), tmp.clone()] {
                    std::fs::set_permissions(&d, std::fs::Permissions::from_mode(0o755))?;
                }
                std::fs::write(tmp.join(".complete"), b"")?;
                match std::fs::rename(&tmp, &dest) {
                    Err(_) if done.is_file() => std::fs::remove_dir_all(&tmp),
                    other => other,
                }
            })();
            made.map_err(|e| {
                let _ = std::fs::remove_dir_all(&tmp);
                format!(
                    "the Rust toolchain at {} is not readable by the jail's user, and mirroring it to {} failed: {e}",
                    self.sysroot.display(),
                    dest.display()
                )
            })?;
        }
        Ok(RustToolchain { rustc: dest.join(rustc), version: self.version.clone(), sysroot: dest })
    }

    /// The jail policy for one rustc run in `scratch`: rustc, its linkers and the libraries
    /// both load, and the sysroot's `lib/rustlib`.
    pub fn jail_policy(&self, scratch: &Path) -> crate::jail::JailPolicy {
        let mut exes = vec![self.rustc.clone()];
        exes.extend(self.linkers());
        crate::jail::JailPolicy::for_programs(&exes, &[self.sysroot.join("lib/rustlib")], scratch)
    }
}

/// Whether `path` can be reached and read by other users (so by the jail's `nobody`): every
/// ancestor directory searchable by others and the path itself readable by others.
pub fn readable_by_others(path: &Path) -> bool {
    use std::os::unix::fs::MetadataExt;
    let Ok(real) = std::fs::canonicalize(path) else { return false };
    real.ancestors().skip(1).all(|a| std::fs::metadata(a).is_ok_and(|m| m.mode() & 0o001 != 0))
        && std::fs::metadata(&real).is_ok_and(|m| m.mode() & 0o004 != 0)
}

/// Copies the regular files and directories of `from` into `to` (symlinks are skipped; files
/// as by [`link_or_copy`]), readable by everyone, without recursion.
fn copy_tree(from: &Path, to: &Path) -> std::io::Result<()> {
    use std::os::unix::fs::PermissionsExt;
    let mut stack = vec![(from.to_path_buf(), to.to_path_buf())];
    while let Some((src, dst)) = stack.pop() {
        std::fs::create_dir_all(&dst)?;
        std::fs::set_permissions(&dst, std::fs::Permissions::from_mode(0o755))?;
        for e in std::fs::read_dir(&src)? {
            let e = e?;
            let kind = e.file_type()?;
            let target = dst.join(e.file_name());
            if kind.is_dir() {
                stack.push((e.path(), target));
            } else if kind.is_file() {
                link_or_copy(&e.path(), &target)?;
            }
        }
    }
    Ok(())
}

/// `to` as a hard link to the regular file `from` when both lie on one file system and
/// `from` is readable by others, else a copy readable by everyone (executable if `from` is).
fn link_or_copy(from: &Path, to: &Path) -> std::io::Result<()> {
    use std::os::unix::fs::PermissionsExt;
    let mode = std::fs::metadata(from)?.permissions().mode();
    if mode & 0o004 != 0 && std::fs::hard_link(from, to).is_ok() {
        return Ok(());
    }
    std::fs::copy(from, to)?;
    std::fs::set_permissions(to, std::fs::Permissions::from_mode(if mode & 0o100 != 0 { 0o755 } else { 0o644 }))
}

/// `version` reduced to characters safe in a file name.
fn file_tag(version: &str) -> String {
    version.chars().take(64).map(|c| if c.is_ascii_alphanumeric() || c == '.' { c } else { '_' }).collect()
}

/// A short key naming the toolchain at `path` (its mirror differs per source location).
fn path_key(path: &Path) -> String {
    use sha2::Digest as _;
    hex::encode(&sha2::Sha256::digest(path.to_string_lossy().as_bytes())[..6])
}

impl AscToolchain {
    /// This toolchain as the jail's `nobody` can read it: itself when its package is readable
    /// by others, else (a checkout under a private home, say) a root-owned copy of the package
    /// under `/var/cache/dycot/`, made once and reused.
    pub fn for_jail(&self) -> Result<AscToolchain, String> {
        let root = self.package_root();
        if readable_by_others(&self.asc_js) && readable_by_others(&root) {
            return Ok(self.clone());
        }
        type Mirrors = std::sync::Mutex<std::collections::HashMap<PathBuf, Result<AscToolchain, String>>>;
        static MIRRORS: OnceLock<Mirrors> = OnceLock::new();
        let mut made = MIRRORS.get_or_init(Default::default).lock().unwrap_or_else(|p| p.into_inner());
        made.entry(self.asc_js.clone())
            .or_insert_with(|| {
                let asc = std::fs::canonicalize(&self.asc_js).map_err(|e| format!("{}: {e}", self.asc_js.display()))?;
                let rel = asc.strip_prefix(&root).map_err(|_| format!("{} is not inside {}", asc.display(), root.display()))?.to_path_buf();
                let (tag, key) = (file_tag(&self.version), path_key(&root));
                let base = Path::new("/var/cache/dycot");
                let dest = base.join(format!("asc-{tag}-{key}"));
                let done = dest.join(".complete");
                if !done.is_file() {
                    let tmp = base.join(format!(".asc-{tag}-{key}.{}", std::process::id()));
                    let made = copy_tree(&root, &tmp.join("node_modules"))
                        .and_then(|_| std::fs::write(tmp.join(".complete"), b""))
                        .and_then(|_| {
                            use std::os::unix::fs::PermissionsExt;
                            std::fs::set_permissions(base, std::fs::Permissions::from_mode(0o755))?;
                            std::fs::set_permissions(&tmp, std::fs::Permissions::from_mode(0o755))?;
                            match std::fs::rename(&tmp, &dest) {
                                Err(_) if done.is_file() => std::fs::remove_dir_all(&tmp),
                                other => other,
                            }
                        });
                    made.map_err(|e| {
                        format!(
                            "the AssemblyScript package at {} is not readable by the jail's user, and copying it to {} failed: {e}",
                            root.display(),
                            dest.display()
                        )
                    })?;
                }
                Ok(AscToolchain { node: self.node.clone(), asc_js: dest.join("node_modules").join(rel), version: self.version.clone() })
            })
            .clone()
    }

    /// The `node_modules` directory holding the `assemblyscript` package and its
    /// dependencies (binaryen), which the jail lets the compiler read; for a script that is
    /// not inside such a package, only the script's own directory.
    pub fn package_root(&self) -> PathBuf {
        let asc = std::fs::canonicalize(&self.asc_js).unwrap_or_else(|_| self.asc_js.clone());
        // .../node_modules/assemblyscript/bin/asc.js
        match asc.ancestors().nth(3) {
            Some(root) if root.file_name().is_some_and(|n| n == "node_modules") => root.to_path_buf(),
            _ => asc.parent().map_or_else(|| asc.clone(), Path::to_path_buf),
        }
    }

    /// The module a warm worker imports: the package's library entry (`dist/asc.js`), or for
    /// a script outside a package the script itself.
    pub fn library(&self) -> PathBuf {
        let root = self.package_root();
        if root.file_name().is_some_and(|n| n == "node_modules") {
            root.join("assemblyscript/dist/asc.js")
        } else {
            self.asc_js.clone()
        }
    }

    /// The jail policy for one asc run in `scratch`: node, the libraries it loads, and the
    /// AssemblyScript package with its dependencies.
    pub fn jail_policy(&self, scratch: &Path) -> crate::jail::JailPolicy {
        crate::jail::JailPolicy::for_programs(std::slice::from_ref(&self.node), &[self.package_root()], scratch)
    }
}

/// The AssemblyScript compiler.
#[derive(Debug, Clone, Serialize)]
pub struct AscToolchain {
    /// `node` executable.
    pub node: PathBuf,
    /// `asc.js` entry script.
    pub asc_js: PathBuf,
    /// `asc --version` output.
    pub version: String,
}

fn run(cmd: &mut Command) -> Option<String> {
    let out = cmd.output().ok()?;
    out.status.success().then(|| String::from_utf8_lossy(&out.stdout).trim().to_string())
}

fn which_all(name: &str) -> Vec<PathBuf> {
    let Some(path) = std::env::var_os("PATH") else { return Vec::new() };
    std::env::split_paths(&path).map(|d| d.join(name)).filter(|p| p.is_file()).collect()
}

/// Candidate `rustc` executables in probe order, without duplicates.
fn rustc_candidates() -> Vec<(String, PathBuf)> {
    let mut c = Vec::new();
    if let Some(p) = std::env::var_os("DYCOT_WASM_RUSTC") {
        c.push(("$DYCOT_WASM_RUSTC".to_string(), PathBuf::from(p)));
    }
    if let Some(p) = run(Command::new("rustup").args(["which", "rustc"])) {
        c.push(("rustup".into(), PathBuf::from(p)));
    }
    for p in which_all("rustc") {
        c.push(("PATH".into(), p));
    }
    // Debian's package installs here; it is probed like any other candidate.
    c.push(("debian".into(), PathBuf::from("/usr/bin/rustc")));
    let mut seen = Vec::<PathBuf>::new();
    c.retain(|(_, p)| {
        let key = std::fs::canonicalize(p).unwrap_or_else(|_| p.clone());
        let fresh = !seen.contains(&key) && p.exists();
        seen.push(key);
        fresh
    });
    c
}

fn probe_rustc(source: String, rustc: PathBuf) -> Probe {
    let version = run(Command::new(&rustc).arg("--version"));
    let mut probe =
        Probe { source, path: rustc.clone(), version: version.clone(), targets: vec![], usable: false, problem: None };
    if version.is_none() {
        probe.problem = Some("does not run".into());
        return probe;
    }
    let sysroot = run(Command::new(&rustc).args(["--print", "sysroot"])).unwrap_or_default();
    let rustlib = Path::new(&sysroot).join("lib/rustlib");
    probe.targets = std::fs::read_dir(&rustlib)
        .map(|rd| {
            let mut t: Vec<String> = rd
                .filter_map(|e| e.ok())
                .filter(|e| e.path().join("lib").is_dir())
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .collect();
            t.sort();
            t
        })
        .unwrap_or_default();
    if !probe.targets.iter().any(|t| t == "wasm32-unknown-unknown") {
        probe.problem = Some("no wasm32-unknown-unknown standard library in its sysroot".into());
        return probe;
    }
    match compile_test_module(&rustc) {
        Ok(()) => probe.usable = true,
        Err(e) => probe.problem = Some(e),
    }
    probe
}

fn compile_test_module(rustc: &Path) -> Result<(), String> {
    let dir = tempfile_dir().map_err(|e| format!("scratch dir: {e}"))?;
    let src = dir.join("probe.rs");
    std::fs::write(&src, "#[no_mangle] pub extern \"C\" fn f(x: f32) -> f32 { x.exp() }\n")
        .map_err(|e| e.to_string())?;
    let out = Command::new(rustc)
        .args(["--target", "wasm32-unknown-unknown", "--crate-type", "cdylib", "-C", "opt-level=1", "-o"])
        .arg(dir.join("probe.wasm"))
        .arg(&src)
        .output()
        .map_err(|e| e.to_string());
    let _ = std::fs::remove_dir_all(&dir);
    let out = out?;
    if out.status.success() {
        Ok(())
    } else {
        Err(format!("test compile failed: {}", String::from_utf8_lossy(&out.stderr).lines().next().unwrap_or("")))
    }
}

/// A fresh scratch directory, `$TMPDIR/dycot-<pid>-<nanos>-<n>`. The first call of a process
/// also removes what processes that are gone left there ([`sweep_stale_scratch`]).
pub(crate) fn tempfile_dir() -> std::io::Result<PathBuf> {
    static COUNTER: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    static SWEPT: std::sync::Once = std::sync::Once::new();
    let tmp = std::env::temp_dir();
    SWEPT.call_once(|| sweep_stale_scratch(&tmp, STALE_AFTER));
    let n = COUNTER.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let dir = tmp.join(format!("dycot-{}-{}-{n}", std::process::id(), nanos()));
    std::fs::create_dir_all(&dir)?;
    Ok(dir)
}

/// How long a dead process's scratch directory is left alone before a sweep removes it.
const STALE_AFTER: std::time::Duration = std::time::Duration::from_secs(3600);
/// At most this many entries of the temp directory are looked at by one sweep.
const SWEEP_MAX_ENTRIES: usize = 100_000;

/// The pid in a scratch directory's name, `dycot-<pid>-<nanos>-<n>` (all three decimal).
fn scratch_pid(name: &str) -> Option<u32> {
    let mut parts = name.strip_prefix("dycot-")?.split('-');
    let (pid, nanos, n) = (parts.next()?, parts.next()?, parts.next()?);
    let decimal = |p: &str| !p.is_empty() && p.len() <= 40 && p.bytes().all(|b| b.is_ascii_digit());
    if parts.next().is_some() || !decimal(nanos) || !decimal(n) || !decimal(pid) {
        return None;
    }
    pid.parse().ok()
}

/// Removes from `tmp` the scratch directories of processes that no longer run (killed, or
/// exited without dropping what owned them) and that nothing modified for `stale_after`. Only
/// real directories named like [`tempfile_dir`]'s are touched, never a link; where `/proc`
/// cannot tell which processes run, nothing is removed. Errors are ignored: a directory
/// another user owns stays.
fn sweep_stale_scratch(tmp: &Path, stale_after: std::time::Duration) {
    if !Path::new("/proc/self").exists() {
        return;
    }
    let Ok(entries) = std::fs::read_dir(tmp) else { return };
    let now = std::time::SystemTime::now();
    for entry in entries.take(SWEEP_MAX_ENTRIES).flatten() {
        let Some(pid) = entry.file_name().to_str().and_then(scratch_pid) else { continue };
        if Path::new("/proc").join(pid.to_string()).exists() {
            continue;
        }
        let path = entry.path();
        let Ok(meta) = std::fs::symlink_metadata(&path) else { continue };
        let old = meta.modified().ok().and_then(|m| now.duration_since(m).ok()).is_some_and(|age| age >= stale_after);
        if meta.is_dir() && old {
            let _ = std::fs::remove_dir_all(&path);
        }
    }
}

fn nanos() -> u128 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_nanos()).unwrap_or(0)
}

/// Probes every Rust candidate (for `dycot doctor`).
pub fn probe_rust_all() -> Vec<Probe> {
    rustc_candidates().into_iter().map(|(s, p)| probe_rustc(s, p)).collect()
}

/// The first usable Rust toolchain, probed once per process.
pub fn rust() -> Result<RustToolchain, String> {
    static FOUND: OnceLock<Result<RustToolchain, String>> = OnceLock::new();
    FOUND
        .get_or_init(|| {
            let mut tried = Vec::new();
            for (source, path) in rustc_candidates() {
                let p = probe_rustc(source, path);
                if p.usable {
                    let sysroot = run(Command::new(&p.path).args(["--print", "sysroot"])).unwrap_or_default();
                    return Ok(RustToolchain { rustc: p.path, version: p.version.unwrap_or_default(), sysroot: sysroot.into() });
                }
                tried.push(format!("{} ({}): {}", p.path.display(), p.source, p.problem.unwrap_or_default()));
            }
            Err(format!(
                "no Rust compiler with the wasm32-unknown-unknown standard library was found (tried: {}); install one with `{RUST_INSTALL_HINT}` or set DYCOT_WASM_RUSTC",
                if tried.is_empty() { "none".to_string() } else { tried.join("; ") }
            ))
        })
        .clone()
}

/// The guest SDK directory: `$DYCOT_GUEST_SDK`, else `guest-sdk/` in the current directory or
/// one of its parents (a checkout), else the source tree this crate was built from.
pub fn guest_sdk_dir() -> PathBuf {
    if let Some(p) = std::env::var_os("DYCOT_GUEST_SDK") {
        return PathBuf::from(p);
    }
    let from_cwd = std::env::current_dir()
        .ok()
        .and_then(|d| d.ancestors().map(|a| a.join("guest-sdk")).find(|g| g.join("ABI.md").is_file()));
    from_cwd.unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../guest-sdk"))
}

fn asc_candidates() -> Vec<(String, PathBuf)> {
    let mut c = Vec::new();
    if let Some(p) = std::env::var_os("DYCOT_ASC") {
        c.push(("$DYCOT_ASC".to_string(), PathBuf::from(p)));
    }
    c.push(("project-local".into(), guest_sdk_dir().join("assemblyscript/node_modules/assemblyscript/bin/asc.js")));
    for p in which_all("asc") {
        c.push(("PATH".into(), p));
    }
    c
}

fn probe_asc(source: String, asc: PathBuf) -> Probe {
    let mut probe = Probe { source, path: asc.clone(), version: None, targets: vec![], usable: false, problem: None };
    if !asc.exists() {
        probe.problem = Some("not installed".into());
        return probe;
    }
    let Some(node) = which_all("node").into_iter().next() else {
        probe.problem = Some("`node` is not on PATH (apt-get install -y nodejs)".into());
        return probe;
    };
    // `asc` on PATH is a shell shim; resolve it to the script node runs.
    let script = std::fs::canonicalize(&asc).unwrap_or(asc);
    match run(Command::new(&node).arg(&script).arg("--version")) {
        Some(v) => {
            probe.version = Some(v);
            probe.targets = vec!["wasm32".into()];
            probe.usable = true;
            probe.path = script;
        }
        None => probe.problem = Some("does not run under node".into()),
    }
    probe
}

/// Probes every AssemblyScript candidate (for `dycot doctor`).
pub fn probe_asc_all() -> Vec<Probe> {
    asc_candidates().into_iter().map(|(s, p)| probe_asc(s, p)).collect()
}

/// For tests that need the AssemblyScript compiler: the toolchain, or `None` after printing
/// why `test` is skipped; in CI (`$CI` set) a missing compiler is a failure, not a skip.
pub fn require_asc(test: &str) -> Option<AscToolchain> {
    match asc() {
        Ok(tc) => Some(tc),
        Err(why) if std::env::var_os("CI").is_some() => {
            panic!("{test}: the AssemblyScript compiler must be installed in CI ({why})")
        }
        Err(why) => {
            eprintln!(
                "skipped {test}: the AssemblyScript compiler is not installed ({why}; bash scripts/bootstrap.sh)"
            );
            None
        }
    }
}

/// The first usable AssemblyScript compiler, probed once per process.
pub fn asc() -> Result<AscToolchain, String> {
    static FOUND: OnceLock<Result<AscToolchain, String>> = OnceLock::new();
    FOUND
        .get_or_init(|| {
            for (source, path) in asc_candidates() {
                let p = probe_asc(source, path);
                if p.usable {
                    let node = which_all("node").into_iter().next().expect("probed");
                    return Ok(AscToolchain { node, asc_js: p.path, version: p.version.unwrap_or_default() });
                }
            }
            Err(format!("the AssemblyScript compiler is not installed; run `{ASC_INSTALL_HINT}` (or set DYCOT_ASC)"))
        })
        .clone()
}

#[cfg(test)]
mod tests {
    #[test]
    fn scratch_names_parse_only_in_their_exact_form() {
        assert_eq!(super::scratch_pid("dycot-123-456-7"), Some(123));
        for name in
            ["dycot-123-456", "dycot-123-456-7-8", "dycot-x-456-7", "dycot--456-7", "dycot-run-dir-ab", "other-1-2-3"]
        {
            assert_eq!(super::scratch_pid(name), None, "{name}");
        }
    }

    #[test]
    fn the_sweep_removes_only_old_directories_of_dead_processes() {
        use std::time::{Duration, SystemTime};
        let tmp = tempfile::tempdir().unwrap();
        let pid_max: u64 = std::fs::read_to_string("/proc/sys/kernel/pid_max").unwrap().trim().parse().unwrap();
        let dead = pid_max + 1;
        let make = |name: &str, age: Duration| {
            let dir = tmp.path().join(name);
            std::fs::create_dir(&dir).unwrap();
            std::fs::write(dir.join("f"), "x").unwrap();
            std::fs::File::open(&dir).unwrap().set_modified(SystemTime::now() - age).unwrap();
            dir
        };
        let hour = Duration::from_secs(3600);
        let stale = make(&format!("dycot-{dead}-1-1"), 2 * hour);
        let fresh = make(&format!("dycot-{dead}-1-2"), Duration::ZERO);
        let ours = make(&format!("dycot-{}-1-3", std::process::id()), 2 * hour);
        let other = make("dycot-run-dir-xyz", 2 * hour);
        // A link named like a dead process's scratch, to a directory outside: neither it nor
        // what it points at is removed.
        let target = tempfile::tempdir().unwrap();
        std::fs::write(target.path().join("keep"), "x").unwrap();
        let link = tmp.path().join(format!("dycot-{dead}-1-4"));
        std::os::unix::fs::symlink(target.path(), &link).unwrap();
        super::sweep_stale_scratch(tmp.path(), hour);
        assert!(!stale.exists());
        assert!(fresh.exists() && ours.exists() && other.exists());
        assert!(link.symlink_metadata().is_ok() && target.path().join("keep").exists());
    }

    use super::*;
    use std::os::unix::fs::PermissionsExt;

    /// A toolchain under a private directory is mirrored with what a wasm32 compile needs,
    /// readable by others, executables still executable, and the mirror is reused.
    #[test]
    fn a_private_rust_toolchain_is_mirrored_for_the_jail() {
        let home = tempfile::tempdir().unwrap();
        std::fs::set_permissions(home.path(), std::fs::Permissions::from_mode(0o700)).unwrap();
        let sysroot = home.path().join("toolchain");
        let file = |rel: &str, mode: u32| {
            let p = sysroot.join(rel);
            std::fs::create_dir_all(p.parent().unwrap()).unwrap();
            std::fs::write(&p, rel).unwrap();
            std::fs::set_permissions(&p, std::fs::Permissions::from_mode(mode)).unwrap();
        };
        file("bin/rustc", 0o755);
        file("bin/cargo", 0o755);
        file("lib/librustc_driver-1.so", 0o644);
        file("lib/libLLVM.so.22.1", 0o644);
        file("lib/rustlib/wasm32-unknown-unknown/lib/libstd-1.rlib", 0o644);
        file("lib/rustlib/x86_64-unknown-linux-gnu/bin/rust-lld", 0o755);
        file("lib/rustlib/x86_64-unknown-linux-gnu/bin/gcc-ld/wasm-ld", 0o755);
        file("lib/rustlib/x86_64-unknown-linux-gnu/lib/libstd-host.rlib", 0o644);
        let tc = RustToolchain { rustc: sysroot.join("bin/rustc"), version: "rustc 9.9.9 (test)".into(), sysroot };
        let base = tempfile::tempdir().unwrap();
        let m = tc.mirror(base.path()).unwrap();
        assert_eq!(m.rustc, m.sysroot.join("bin/rustc"));
        assert_eq!(m.version, tc.version);
        let mode = |rel: &str| std::fs::metadata(m.sysroot.join(rel)).map(|md| md.permissions().mode() & 0o777);
        for (rel, want) in [
            ("bin/rustc", 0o755),
            ("lib/librustc_driver-1.so", 0o644),
            ("lib/libLLVM.so.22.1", 0o644),
            ("lib/rustlib/wasm32-unknown-unknown/lib/libstd-1.rlib", 0o644),
            ("lib/rustlib/x86_64-unknown-linux-gnu/bin/rust-lld", 0o755),
            ("lib/rustlib/x86_64-unknown-linux-gnu/bin/gcc-ld/wasm-ld", 0o755),
        ] {
            assert_eq!(mode(rel).unwrap_or_else(|e| panic!("{rel}: {e}")), want, "{rel}");
            assert_eq!(std::fs::read_to_string(m.sysroot.join(rel)).unwrap(), rel);
        }
        // Only what a wasm32 compile needs: no other tools, no host standard library.
        assert!(mode("bin/cargo").is_err());
        assert!(mode("lib/rustlib/x86_64-unknown-linux-gnu/lib/libstd-host.rlib").is_err());
        for dir in ["", "bin", "lib", "lib/rustlib"] {
            assert_eq!(mode(dir).unwrap(), 0o755, "{dir:?}");
        }
        // Made once: a second call finds the completed mirror.
        std::fs::remove_file(tc.sysroot.join("bin/rustc")).unwrap();
        assert_eq!(tc.mirror(base.path()).unwrap().rustc, m.rustc);
    }
}
