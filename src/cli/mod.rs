//! The binary's own modules: the command grammar and the commands whose glue is longer than a
//! few lines. What they do beyond arguments and output is library code.

pub(crate) mod args;
pub(crate) mod dashboard;
pub(crate) mod experiment;
pub(crate) mod fuzz;
pub(crate) mod search;
pub(crate) mod train;

/// Set by the SIGINT handler [`stop_on_first_interrupt`] installs.
static INTERRUPTED: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

extern "C" fn on_sigint(_: libc::c_int) {
    INTERRUPTED.store(true, std::sync::atomic::Ordering::Relaxed);
}

/// The first Ctrl-C sets the returned flag (for the command to stop and save); the handler then
/// resets itself (`SA_RESETHAND`), so a second one ends the process at once.
pub(crate) fn stop_on_first_interrupt() -> &'static std::sync::atomic::AtomicBool {
    INTERRUPTED.store(false, std::sync::atomic::Ordering::Relaxed);
    // SAFETY: a zeroed sigaction is valid; the handler only stores to an atomic, which is
    // async-signal-safe.
    unsafe {
        let mut sa: libc::sigaction = std::mem::zeroed();
        sa.sa_sigaction = on_sigint as *const () as libc::sighandler_t;
        sa.sa_flags = libc::SA_RESETHAND | libc::SA_RESTART;
        libc::sigemptyset(&mut sa.sa_mask);
        libc::sigaction(libc::SIGINT, &sa, std::ptr::null_mut());
    }
    &INTERRUPTED
}
