//! Trying each layer of the jail in a throw-away child process, instead of inferring it from
//! who the host runs as: a container may deny a network namespace to root, a kernel may deny
//! user namespaces, a seccomp profile may deny Landlock.

use serde::Serialize;

use super::JAIL_ID;

/// How a jailed compiler is cut from the network.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum NetworkCut {
    /// A new, empty network namespace (needs `CAP_SYS_ADMIN`: root outside a container).
    Namespace,
    /// A new user namespace holding a new network namespace, made after the uid change (needs
    /// no capability; the kernel must allow user namespaces).
    UserNamespace,
    /// No namespace could be made: Landlock's TCP rules only (ABI 4+).
    LandlockTcp,
    /// Nothing cuts it.
    None,
}

/// What a throw-away child could do, each as the `errno` of its failure.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Probed {
    /// `prctl(NO_NEW_PRIVS)`, a Landlock ruleset and `landlock_restrict_self`.
    pub landlock: Result<(), i32>,
    /// `unshare(CLONE_NEWNET)`.
    pub netns: Result<(), i32>,
    /// (As root, after dropping to [`JAIL_ID`]) `unshare(CLONE_NEWUSER | CLONE_NEWNET)`.
    pub userns: Result<(), i32>,
    /// (As root) dropping to [`JAIL_ID`].
    pub drop_uid: Result<(), i32>,
}

/// Runs `f` in a forked child and returns what it returned: 0 for success or an `errno`.
///
/// # Safety
/// `f` runs in the child of a fork of a possibly multi-threaded process: it may make only
/// async-signal-safe system calls (no allocation, no locks).
unsafe fn in_child(f: impl FnOnce() -> i32) -> Result<(), i32> {
    // SAFETY: the caller's contract; the child only runs `f` and `_exit`s.
    let pid = unsafe { libc::fork() };
    if pid < 0 {
        return Err(std::io::Error::last_os_error().raw_os_error().unwrap_or(libc::EAGAIN));
    }
    if pid == 0 {
        let code = f();
        // SAFETY: ends the child without running the parent's destructors or atexit hooks.
        unsafe { libc::_exit(code.clamp(0, 255)) };
    }
    let mut status = 0;
    // SAFETY: waiting for our own child.
    while unsafe { libc::waitpid(pid, &mut status, 0) } < 0 {
        if std::io::Error::last_os_error().raw_os_error() != Some(libc::EINTR) {
            return Err(libc::ECHILD);
        }
    }
    match (libc::WIFEXITED(status), libc::WEXITSTATUS(status)) {
        (true, 0) => Ok(()),
        (true, errno) => Err(errno),
        _ => Err(libc::EINTR),
    }
}

fn errno() -> i32 {
    std::io::Error::last_os_error().raw_os_error().unwrap_or(libc::EINVAL)
}

/// Drops to [`JAIL_ID`] as the jail does; 0 or an errno. Async-signal-safe.
fn drop_to_nobody() -> i32 {
    // SAFETY: plain system calls with valid arguments.
    unsafe {
        if libc::setgroups(0, std::ptr::null()) != 0
            || libc::setresgid(JAIL_ID, JAIL_ID, JAIL_ID) != 0
            || libc::setresuid(JAIL_ID, JAIL_ID, JAIL_ID) != 0
        {
            return errno();
        }
    }
    0
}

/// `struct landlock_ruleset_attr` of ABI 1.
#[repr(C)]
struct RulesetAttr {
    handled_access_fs: u64,
}

/// Tries every layer, each in its own child.
pub(crate) fn probe(root: bool) -> Probed {
    // SAFETY (each closure): raw system calls only, no allocation.
    let landlock = unsafe {
        in_child(|| {
            let attr = RulesetAttr { handled_access_fs: 1 << 2 }; // LANDLOCK_ACCESS_FS_READ_FILE
            let fd = libc::syscall(
                libc::SYS_landlock_create_ruleset,
                &attr as *const RulesetAttr,
                std::mem::size_of::<RulesetAttr>(),
                0u32,
            );
            if fd < 0 {
                return errno();
            }
            if libc::prctl(libc::PR_SET_NO_NEW_PRIVS, 1, 0, 0, 0) != 0 {
                return errno();
            }
            if libc::syscall(libc::SYS_landlock_restrict_self, fd as libc::c_int, 0u32) != 0 {
                return errno();
            }
            0
        })
    };
    let netns = unsafe { in_child(|| if libc::unshare(libc::CLONE_NEWNET) == 0 { 0 } else { errno() }) };
    let drop_uid = if root { unsafe { in_child(drop_to_nobody) } } else { Err(libc::EPERM) };
    let userns = unsafe {
        in_child(|| {
            if root {
                let e = drop_to_nobody();
                if e != 0 {
                    return e;
                }
            }
            if libc::unshare(libc::CLONE_NEWUSER | libc::CLONE_NEWNET) == 0 {
                0
            } else {
                errno()
            }
        })
    };
    Probed { landlock, netns, userns, drop_uid }
}

/// An errno's name and what it usually means for the step that failed.
pub(crate) fn explain(step: &str, errno: i32) -> String {
    let name = match errno {
        libc::EPERM => "EPERM",
        libc::EACCES => "EACCES",
        libc::ENOSYS => "ENOSYS",
        libc::EINVAL => "EINVAL",
        libc::ENOSPC => "ENOSPC",
        libc::EOPNOTSUPP => "EOPNOTSUPP",
        _ => "error",
    };
    let why = match (step, errno) {
        ("netns", libc::EPERM) => {
            "a network namespace needs CAP_SYS_ADMIN, which this process does not have (a container's default)"
        }
        ("userns", libc::EPERM | libc::EACCES) => {
            "user namespaces are not allowed here (kernel.unprivileged_userns_clone=0, an AppArmor or seccomp policy, or a container without them)"
        }
        ("userns", libc::ENOSPC) => "user namespaces are disabled (user.max_user_namespaces = 0)",
        ("landlock", libc::ENOSYS) => "the kernel has no Landlock (Linux 5.13+ with landlock in the lsm= list)",
        ("landlock", libc::EOPNOTSUPP) => "Landlock is built in but disabled (add landlock to the lsm= boot parameter)",
        ("landlock", libc::EPERM) => "a seccomp profile or policy forbids Landlock's system calls",
        ("drop_uid", _) => "setresuid to nobody failed (CAP_SETUID missing)",
        _ => "",
    };
    if why.is_empty() {
        format!("{name} ({errno})")
    } else {
        format!("{name}: {why}")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_child_reports_its_errno_and_the_parent_is_untouched() {
        // SAFETY: the closures make no system call at all.
        assert_eq!(unsafe { in_child(|| 0) }, Ok(()));
        assert_eq!(unsafe { in_child(|| libc::EPERM) }, Err(libc::EPERM));
        let p = probe(false);
        // Whatever the child could do, this process is still unconfined and has its network.
        assert!(std::net::TcpListener::bind("127.0.0.1:0").is_ok(), "{p:?}");
        assert!(std::fs::read_to_string("/proc/self/status").is_ok());
    }
}
