//! The OS jail around every compiler process: the security boundary of the compile stage.
//!
//! The scanner ([`crate::scan`]) gives good diagnostics; this module is what must hold when
//! the scanner misses something (or is switched off with `--skip-scan`). Each compiler run
//! gets, between `fork` and `exec`:
//!
//! - **Landlock** filesystem rules: read + execute of exactly the toolchain's files (the
//!   compiler and linker executables, their sysroot, the shared libraries the dynamic loader
//!   resolves for them, node's AssemblyScript package), read + write of the run's scratch
//!   directory and `/dev/null`, nothing else: no home, no `/proc`, no `/etc`, no run
//!   directories, no caches;
//! - **no network**: a new, empty network namespace — made directly where the host may
//!   (root with `CAP_SYS_ADMIN`), else inside a new user namespace after the uid change
//!   (a container's root, or an unprivileged host, where the kernel allows user namespaces) —
//!   and Landlock's TCP bind/connect rules (ABI 4+) with no port allowed; Landlock scoping
//!   (ABI 6+) cuts abstract unix sockets and signals to processes outside the jail;
//! - an **unprivileged identity** when the host runs as root (`nobody`/`nogroup`, supplementary
//!   groups dropped), `PR_SET_NO_NEW_PRIVS`, a parent-death signal;
//! - every inherited file descriptor above stderr closed on `exec`.
//!
//! The ruleset is built in the parent (opening the allowed paths) and enforced in the child
//! with async-signal-safe system calls only. [`status`] tries each layer once in a throw-away
//! child ([`probe`]) and says what is enforced and, for what is not, which capability or
//! setting is missing; `dycot doctor` prints it.

mod probe;

pub use probe::NetworkCut;

use std::ffi::CString;
use std::os::unix::ffi::OsStrExt;
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

use landlock::{
    path_beneath_rules, Access, AccessFs, AccessNet, CompatLevel, Compatible, RestrictionStatus, Ruleset, RulesetAttr,
    RulesetCreated, RulesetCreatedAttr, RulesetStatus, Scope, ABI,
};
use serde::Serialize;

use crate::error::RewardError;

/// The uid/gid a jailed compiler runs as when the host is root (`nobody` / `nogroup`).
pub const JAIL_ID: u32 = 65534;

/// The Landlock ABI the rules are written for; older kernels enforce the subset they know.
const RULES_ABI: ABI = ABI::V7;

/// Whether untrusted code may be compiled without the jail.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum JailMode {
    /// Every compiler runs jailed; if the kernel cannot jail, compiling is refused.
    #[default]
    Required,
    /// Compile without the jail (an explicit, loudly logged choice for old kernels).
    Unjailed,
}

static UNJAILED_BY_DEFAULT: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

/// Whether a compiler confined under `mode` runs as the jail's user [`JAIL_ID`]: jailed, with
/// this process root (then its toolchain, scratch directory and output are the jail user's).
pub fn runs_as_jail_user(mode: JailMode) -> bool {
    mode == JailMode::Required && status().drops_to_nobody
}

/// Sets the mode that [`crate::Compiler::new`] starts with in this process (the CLI's
/// `--unjailed` sets [`JailMode::Unjailed`] once, at start-up).
pub fn set_process_default(mode: JailMode) {
    UNJAILED_BY_DEFAULT.store(mode == JailMode::Unjailed, std::sync::atomic::Ordering::Relaxed);
}

/// The mode new compilers start with in this process ([`JailMode::Required`] unless
/// [`set_process_default`] said otherwise).
pub fn process_default() -> JailMode {
    if UNJAILED_BY_DEFAULT.load(std::sync::atomic::Ordering::Relaxed) {
        JailMode::Unjailed
    } else {
        JailMode::Required
    }
}

/// What the jail enforces on this machine, probed once per process.
#[derive(Debug, Clone, Serialize)]
pub struct JailStatus {
    /// The kernel's Landlock ABI version (0: none).
    pub landlock_abi: u32,
    /// The jail can run: filesystem rules are enforced and the network is cut.
    pub available: bool,
    /// The host runs as root and may change uid, so compilers drop to [`JAIL_ID`].
    pub drops_to_nobody: bool,
    /// How compilers are cut from the network.
    pub network: NetworkCut,
    /// What is enforced, one line each.
    pub enforces: Vec<String>,
    /// What is not enforced here, and why.
    pub missing: Vec<String>,
}

impl JailStatus {
    /// The one-line reason the jail cannot run, with the way forward.
    pub fn unavailable_reason(&self) -> String {
        format!(
            "the compiler jail is not available on this machine ({}); compiling untrusted code is refused. \
             Use a Linux kernel with Landlock enabled (5.13+; TCP rules need 6.7+ when not running as root), \
             or pass --unjailed to accept compiling without it",
            self.missing.join("; ")
        )
    }
}

fn landlock_abi() -> u32 {
    // landlock_create_ruleset(NULL, 0, LANDLOCK_CREATE_RULESET_VERSION) returns the ABI version.
    // SAFETY: a query syscall with no pointers.
    let v = unsafe { libc::syscall(libc::SYS_landlock_create_ruleset, std::ptr::null::<u8>(), 0usize, 1u32) };
    if v < 0 {
        0
    } else {
        v as u32
    }
}

fn is_root() -> bool {
    // SAFETY: geteuid has no preconditions.
    unsafe { libc::geteuid() == 0 }
}

/// What the jail enforces here: each layer tried once in a throw-away child.
pub fn status() -> &'static JailStatus {
    static STATUS: OnceLock<JailStatus> = OnceLock::new();
    STATUS.get_or_init(|| {
        let abi = landlock_abi();
        let root = is_root();
        let p = probe::probe(root);
        let mut enforces = Vec::new();
        let mut missing = Vec::new();
        let fs = abi >= 1 && p.landlock.is_ok();
        match p.landlock {
            Ok(()) if abi >= 1 => enforces.push(format!(
                "Landlock ABI {abi}: read/execute of the toolchain's files only, read/write of the scratch directory"
            )),
            Err(e) if abi >= 1 => missing.push(format!(
                "Landlock ABI {abi} is there but a child could not enforce it: {}",
                probe::explain("landlock", e)
            )),
            _ => missing.push("the kernel has no Landlock (filesystem rules)".into()),
        }
        let drops = root && p.drop_uid.is_ok();
        if let (true, Err(e)) = (root, p.drop_uid) {
            missing.push(format!("cannot drop to nobody: {}", probe::explain("drop_uid", e)));
        }
        let network = match (root && p.netns.is_ok(), p.userns.is_ok()) {
            (true, _) => NetworkCut::Namespace,
            (false, true) => NetworkCut::UserNamespace,
            (false, false) if abi >= 4 => NetworkCut::LandlockTcp,
            _ => NetworkCut::None,
        };
        let netns_why = p.netns.err().map(|e| probe::explain("netns", e)).unwrap_or_default();
        let userns_why = p.userns.err().map(|e| probe::explain("userns", e)).unwrap_or_default();
        match network {
            NetworkCut::Namespace => enforces.push("no network: a new, empty network namespace".into()),
            NetworkCut::UserNamespace => {
                enforces.push("no network: a new, empty network namespace inside a user namespace".into());
                if root {
                    missing.push(format!("a network namespace made directly ({netns_why}); a user namespace is used"));
                }
            }
            NetworkCut::LandlockTcp => missing.push(format!(
                "no network namespace: {}{userns_why}; only TCP is cut",
                if root { format!("{netns_why}; ") } else { String::new() }
            )),
            NetworkCut::None => missing.push(format!(
                "no way to cut the network: no namespace ({userns_why}) and Landlock ABI {abi} < 4 has no TCP rules"
            )),
        }
        if abi >= 4 && fs {
            enforces.push("no TCP bind/connect (Landlock network rules)".into());
        }
        if abi >= 6 {
            enforces.push("no abstract unix sockets or signals outside the jail (Landlock scopes)".into());
        } else {
            missing.push("abstract unix sockets and signals are not scoped (Landlock ABI < 6)".into());
        }
        if drops {
            enforces.push(format!("runs as uid/gid {JAIL_ID} (nobody) with no supplementary groups"));
        } else {
            // SAFETY: getuid has no preconditions.
            let uid = unsafe { libc::getuid() };
            enforces.push(format!("runs as the host's uid {uid}"));
        }
        enforces.push("no_new_privs, inherited descriptors closed, killed with the host".into());
        JailStatus {
            landlock_abi: abi,
            available: fs && network != NetworkCut::None,
            drops_to_nobody: drops,
            network,
            enforces,
            missing,
        }
    })
}

/// The paths one jailed compiler may use.
#[derive(Debug, Clone, Default)]
pub struct JailPolicy {
    /// Files and directories readable and executable (the toolchain).
    pub read_exec: Vec<PathBuf>,
    /// The scratch directory: read, write, create, remove beneath it.
    pub scratch: PathBuf,
}

impl JailPolicy {
    /// A policy for running `executables` (plus what they load) in `scratch`, with the extra
    /// toolchain directories `trees` readable.
    pub fn for_programs(executables: &[PathBuf], trees: &[PathBuf], scratch: &Path) -> JailPolicy {
        let mut read_exec: Vec<PathBuf> = Vec::new();
        let mut push = |p: PathBuf| {
            if !read_exec.contains(&p) {
                read_exec.push(p);
            }
        };
        for exe in executables {
            push(exe.clone());
            if let Ok(real) = std::fs::canonicalize(exe) {
                for lib in shared_libraries(&real) {
                    push(lib);
                }
                push(real);
            }
        }
        for t in trees {
            push(std::fs::canonicalize(t).unwrap_or_else(|_| t.clone()));
        }
        // The dynamic loader's cache; without it every library is searched for by name.
        push(PathBuf::from("/etc/ld.so.cache"));
        JailPolicy { read_exec, scratch: scratch.to_path_buf() }
    }
}

/// The shared libraries (and loader) that the dynamic loader resolves for `exe`, as `ldd`
/// lists them. Empty for static executables or when `ldd` is missing.
fn shared_libraries(exe: &Path) -> Vec<PathBuf> {
    type Resolved = Vec<(PathBuf, Vec<PathBuf>)>;
    static CACHE: OnceLock<std::sync::Mutex<Resolved>> = OnceLock::new();
    let cache = CACHE.get_or_init(Default::default);
    if let Some((_, libs)) = cache.lock().unwrap_or_else(|e| e.into_inner()).iter().find(|(p, _)| p == exe) {
        return libs.clone();
    }
    let mut libs = Vec::new();
    if let Ok(out) = Command::new("ldd").arg(exe).env_clear().output() {
        for line in String::from_utf8_lossy(&out.stdout).lines() {
            // `libm.so.6 => /lib/x86_64-linux-gnu/libm.so.6 (0x...)` or `/lib64/ld-linux-x86-64.so.2 (0x...)`.
            let path = match line.split_once("=>") {
                Some((_, rhs)) => rhs.split_whitespace().next(),
                None => line.split_whitespace().next(),
            };
            if let Some(p) = path.filter(|p| p.starts_with('/')) {
                let p = PathBuf::from(p);
                if let Ok(real) = std::fs::canonicalize(&p) {
                    if real != p {
                        libs.push(real);
                    }
                }
                libs.push(p);
            }
        }
    }
    cache.lock().unwrap_or_else(|e| e.into_inner()).push((exe.to_path_buf(), libs.clone()));
    libs
}

fn jail_error(what: &str, e: impl std::fmt::Display) -> RewardError {
    RewardError::Jail { detail: format!("{what}: {e}") }
}

fn ruleset(policy: &JailPolicy) -> Result<RulesetCreated, RewardError> {
    let read = AccessFs::from_read(RULES_ABI);
    let all = AccessFs::from_all(RULES_ABI);
    let mut rs = Ruleset::default()
        .set_compatibility(CompatLevel::BestEffort)
        .handle_access(all)
        .map_err(|e| jail_error("Landlock filesystem rules", e))?
        .handle_access(AccessNet::from_all(RULES_ABI))
        .map_err(|e| jail_error("Landlock network rules", e))?;
    if status().landlock_abi >= 6 {
        rs = rs.scope(Scope::from_all(RULES_ABI)).map_err(|e| jail_error("Landlock scopes", e))?;
    }
    let created = rs
        .create()
        .map_err(|e| jail_error("creating the Landlock ruleset", e))?
        .add_rules(path_beneath_rules(&policy.read_exec, read))
        .map_err(|e| jail_error("allowing the toolchain", e))?
        .add_rules(path_beneath_rules([&policy.scratch], all))
        .map_err(|e| jail_error("allowing the scratch directory", e))?
        .add_rules(path_beneath_rules(["/dev/null"], AccessFs::ReadFile | AccessFs::WriteFile))
        .map_err(|e| jail_error("allowing /dev/null", e))?
        .add_rules(path_beneath_rules(["/dev/urandom"], AccessFs::ReadFile))
        .map_err(|e| jail_error("allowing /dev/urandom", e))?
        .no_new_privs(true);
    Ok(created)
}

/// Confines `cmd` (about to be spawned) to `policy`: after its own `pre_exec` hooks, the child
/// gets a network namespace as [`status`] found possible and drops to [`JAIL_ID`] when root,
/// then enforces the Landlock rules and closes inherited descriptors. With [`JailMode::Unjailed`] nothing is added.
pub fn confine(cmd: &mut Command, policy: &JailPolicy, mode: JailMode) -> Result<(), RewardError> {
    if mode == JailMode::Unjailed {
        warn_unjailed();
        return Ok(());
    }
    let st = status();
    if !st.available {
        return Err(RewardError::Jail { detail: st.unavailable_reason() });
    }
    let root = st.drops_to_nobody;
    let (netns, userns) = (st.network == NetworkCut::Namespace, st.network == NetworkCut::UserNamespace);
    if root {
        hand_over(&policy.scratch)?;
    }
    let mut ruleset = Some(ruleset(policy)?);
    let host = std::process::id() as libc::pid_t;
    // SAFETY: between fork and exec the closure makes only async-signal-safe system calls
    // (unshare, setgroups, setresgid, setresuid, prctl, getppid, landlock_restrict_self,
    // close_range);
    // nothing is allocated on the success path.
    unsafe {
        cmd.pre_exec(move || {
            if netns && libc::unshare(libc::CLONE_NEWNET) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            if root
                && (libc::setgroups(0, std::ptr::null()) != 0
                    || libc::setresgid(JAIL_ID, JAIL_ID, JAIL_ID) != 0
                    || libc::setresuid(JAIL_ID, JAIL_ID, JAIL_ID) != 0)
            {
                return Err(std::io::Error::last_os_error());
            }
            // Without the capability for a network namespace: one inside a user namespace
            // owned by the (now unprivileged) compiler; its capabilities there end at exec.
            if userns && libc::unshare(libc::CLONE_NEWUSER | libc::CLONE_NEWNET) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            // After the uid change, which clears the parent-death signal; a host that died
            // before this point is caught by the parent check.
            if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL as libc::c_ulong, 0, 0, 0) != 0
                || libc::getppid() != host
            {
                return Err(std::io::Error::from_raw_os_error(libc::ESRCH));
            }
            let Some(rs) = ruleset.take() else {
                return Err(std::io::Error::from_raw_os_error(libc::EINVAL));
            };
            match rs.restrict_self() {
                Ok(RestrictionStatus { ruleset: RulesetStatus::NotEnforced, .. }) => {
                    return Err(std::io::Error::from_raw_os_error(libc::ENOSYS))
                }
                Ok(RestrictionStatus { no_new_privs: false, .. }) => {
                    return Err(std::io::Error::from_raw_os_error(libc::EPERM))
                }
                Ok(_) => {}
                Err(_) => return Err(std::io::Error::from_raw_os_error(libc::EPERM)),
            }
            // close_range(3, ~0, CLOSE_RANGE_CLOEXEC): every inherited descriptor closes on exec.
            if libc::syscall(libc::SYS_close_range, 3u32, u32::MAX, 4u32) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            Ok(())
        });
    }
    Ok(())
}

/// Gives a directory this process created to the jail's user ([`JAIL_ID`]), so a compiler
/// dropped to it can write there.
pub fn hand_over(dir: &Path) -> Result<(), RewardError> {
    let c = CString::new(dir.as_os_str().as_bytes()).map_err(|e| jail_error("scratch path", e))?;
    // SAFETY: a valid C string; the directory was created by this process.
    if unsafe { libc::chown(c.as_ptr(), JAIL_ID, JAIL_ID) } != 0 {
        return Err(jail_error("handing the scratch directory to nobody", std::io::Error::last_os_error()));
    }
    Ok(())
}

fn warn_unjailed() {
    static WARNED: std::sync::Once = std::sync::Once::new();
    WARNED.call_once(|| {
        eprintln!(
            "WARNING: compiling untrusted reward code WITHOUT the compiler jail (--unjailed): \
             a compiler bug or a missed construct can read host files and the network"
        );
    });
}
