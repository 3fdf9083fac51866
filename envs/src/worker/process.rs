//! One env worker process: started, spoken to frame by frame with a deadline on every
//! reply, and stopped (asked to quit, killed if it does not) when dropped.

use std::collections::VecDeque;
use std::io::{Read, Write};
use std::os::fd::AsRawFd;
use std::os::unix::process::CommandExt;
use std::process::{Child, ChildStdin, ChildStdout, Command, ExitStatus, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use dycot_interface::EnvDescriptor;

use super::protocol::{self, Shape, Stepped, MAX_ERROR_BYTES};
use super::{shown, EnvError, GymEnv};

/// How much of a worker's stderr an error shows (its end).
const STDERR_TAIL_BYTES: usize = 4096;

/// A running env worker stepping `n` copies of one gymnasium env.
pub struct Worker {
    child: Child,
    stdin: ChildStdin,
    stdout: ChildStdout,
    stderr: Arc<Mutex<VecDeque<u8>>>,
    descriptor: &'static EnvDescriptor,
    shape: Shape,
    step_timeout: Duration,
    request: Vec<u8>,
    reply: Vec<u8>,
    /// Set once the worker failed: every later call returns this error.
    failed: Option<EnvError>,
    /// The worker was waited for (its process group id is no longer its own).
    reaped: bool,
    /// Steps of each env's current episode, counted here: an env that runs past the
    /// descriptor's `max_episode_steps` without ending its episode is an error, so that no
    /// episode (an evaluation waits for its end) lasts for ever.
    elapsed: Vec<u32>,
}

impl Worker {
    /// Starts a worker for `n` copies of the registered env whose descriptor is `d`, and waits
    /// for it to make them and report their spaces (checked against the descriptor).
    pub fn start(d: &'static EnvDescriptor, env: &GymEnv, n: usize) -> Result<Worker, EnvError> {
        assert!(n > 0, "a worker needs at least one env");
        let python = env.python.display().to_string();
        let mut child = Command::new(&env.python)
            .args(["-m", "dycot.envworker"])
            .env("PYTHONUNBUFFERED", "1")
            .env("PYTHONDONTWRITEBYTECODE", "1")
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            // Its own process group: a terminal's Ctrl-C reaches the host, which ends its
            // training in order, not the worker; and the group is what is killed at the end.
            .process_group(0)
            .spawn()
            .map_err(|e| EnvError::Spawn { python: python.clone(), message: e.to_string() })?;
        let (stdin, stdout, err) = (
            child.stdin.take().expect("piped stdin"),
            child.stdout.take().expect("piped stdout"),
            child.stderr.take().expect("piped stderr"),
        );
        // Writes wait under the same deadline as reads: a worker that stops reading cannot
        // block the host on a full pipe.
        set_nonblocking(&stdin);
        let stderr = Arc::new(Mutex::new(VecDeque::with_capacity(STDERR_TAIL_BYTES)));
        spawn_stderr_tail(err, stderr.clone());
        let shape = Shape { n, obs_dim: d.obs_dim(), action_dim: d.action_dim(), quantity_dim: d.quantity_dim() };
        let mut w = Worker {
            child,
            stdin,
            stdout,
            stderr,
            descriptor: d,
            shape,
            step_timeout: env.step_timeout,
            request: Vec::new(),
            reply: Vec::new(),
            failed: None,
            reaped: false,
            elapsed: vec![0; n],
        };
        let hello = serde_json::json!({
            "version": protocol::VERSION,
            "env": env.id,
            "n": n,
            "descriptor": d,
        });
        w.request = protocol::hello(&hello.to_string());
        w.call("starting", env.start_timeout, 20)?;
        let reply = std::mem::take(&mut w.reply);
        let checked = protocol::check_hello(&reply, shape);
        w.reply = reply;
        checked.map_err(|e| w.fail(e))?;
        Ok(w)
    }

    /// The descriptor of the env it steps.
    pub fn descriptor(&self) -> &'static EnvDescriptor {
        self.descriptor
    }

    /// Envs in its batch.
    pub fn len(&self) -> usize {
        self.shape.n
    }

    /// Always false: a worker steps at least one env.
    pub fn is_empty(&self) -> bool {
        false
    }

    /// Resets env `i` with seed `seed + i` for every env, writing the first observations.
    pub fn reset_all(&mut self, seed: u64, obs: &mut [f32]) -> Result<(), EnvError> {
        self.request = protocol::reset_all(seed);
        let len = 4 * obs.len();
        self.call("resetting", self.step_timeout, len)?;
        self.elapsed.iter_mut().for_each(|e| *e = 0);
        protocol::read_f32s(&self.reply, obs, "a reset observation").map_err(|e| self.fail(e))
    }

    /// Resets env `i` (reseeded when `seed` is given), writing its first observation.
    pub fn reset_one(&mut self, i: usize, seed: Option<u64>, obs: &mut [f32]) -> Result<(), EnvError> {
        assert!(i < self.shape.n, "env {i} of {}", self.shape.n);
        self.request = protocol::reset_one(i, seed);
        self.call("resetting", self.step_timeout, 4 * obs.len())?;
        self.elapsed[i] = 0;
        protocol::read_f32s(&self.reply, obs, "a reset observation").map_err(|e| self.fail(e))
    }

    /// Steps every env with its action; fills the batch's buffers and returns each env's
    /// reward, flags and finished-episode fitness.
    pub fn step(
        &mut self,
        actions: &[f32],
        next_obs: &mut [f32],
        obs: &mut [f32],
        quantities: &mut [f32],
    ) -> Result<Vec<Stepped>, EnvError> {
        protocol::step(actions, &mut self.request);
        self.call("stepping", self.step_timeout, self.shape.step_reply_len())?;
        let stepped =
            protocol::read_step(&self.reply, self.shape, next_obs, obs, quantities).map_err(|e| self.fail(e))?;
        let max = self.descriptor.max_episode_steps;
        for (i, (_, terminated, truncated, _)) in stepped.iter().enumerate() {
            self.elapsed[i] = if *terminated || *truncated { 0 } else { self.elapsed[i] + 1 };
            if self.elapsed[i] >= max {
                let e = EnvError::Protocol(format!(
                    "env {i} ran {max} steps without ending its episode (the descriptor's max_episode_steps is {max})"
                ));
                return Err(self.fail(e));
            }
        }
        Ok(stepped)
    }

    /// Sends the request and reads a reply of `len` payload bytes (or an error frame) into
    /// `self.reply`, all within `timeout`.
    fn call(&mut self, what: &'static str, timeout: Duration, len: usize) -> Result<(), EnvError> {
        if let Some(e) = &self.failed {
            return Err(e.clone());
        }
        let deadline = Instant::now() + timeout;
        self.write_request(deadline, what, timeout)?;
        let mut status = [0u8; 1];
        self.read_exact(&mut status, deadline, what, timeout)?;
        match status[0] {
            b'O' => {
                self.reply.resize(len, 0);
                let mut reply = std::mem::take(&mut self.reply);
                let read = self.read_exact(&mut reply, deadline, what, timeout);
                self.reply = reply;
                read
            }
            b'E' => {
                let mut head = [0u8; 5];
                self.read_exact(&mut head, deadline, what, timeout)?;
                let n = u32::from_le_bytes(head[1..].try_into().expect("4 bytes")) as usize;
                if n > MAX_ERROR_BYTES {
                    return Err(self.fail(EnvError::Protocol(format!("an error message of {n} bytes"))));
                }
                let mut msg = vec![0u8; n];
                self.read_exact(&mut msg, deadline, what, timeout)?;
                let message = shown(&msg, MAX_ERROR_BYTES, false);
                Err(self.fail(match head[0] {
                    protocol::ERROR_SHAPE => EnvError::Shape(message),
                    _ => EnvError::Worker { message },
                }))
            }
            other => Err(self.fail(EnvError::Protocol(format!("status byte {other:#04x}")))),
        }
    }

    /// Fills `buf` from the worker's stdout, waiting at most until `deadline`.
    fn read_exact(
        &mut self,
        buf: &mut [u8],
        deadline: Instant,
        what: &'static str,
        timeout: Duration,
    ) -> Result<(), EnvError> {
        let mut filled = 0;
        while filled < buf.len() {
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() || !ready(self.stdout.as_raw_fd(), libc::POLLIN, left) {
                return Err(self.timed_out(what, timeout));
            }
            match self.stdout.read(&mut buf[filled..]) {
                Ok(0) => {
                    let e = self.exited().unwrap_or_else(|| EnvError::Exited {
                        status: "closed its output".into(),
                        stderr: self.stderr_text(),
                    });
                    return Err(self.fail(e));
                }
                Ok(k) => filled += k,
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                Err(e) => return Err(self.fail(EnvError::Protocol(format!("reading its output: {e}")))),
            }
        }
        Ok(())
    }

    /// Writes the request, waiting for room in the pipe until `deadline`.
    fn write_request(&mut self, deadline: Instant, what: &'static str, timeout: Duration) -> Result<(), EnvError> {
        let mut written = 0;
        while written < self.request.len() {
            match self.stdin.write(&self.request[written..]) {
                Ok(0) => return Err(self.gone("closed its input")),
                Ok(k) => written += k,
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                    let left = deadline.saturating_duration_since(Instant::now());
                    if left.is_zero() || !ready(self.stdin.as_raw_fd(), libc::POLLOUT, left) {
                        return Err(self.timed_out(what, timeout));
                    }
                }
                Err(e) => return Err(self.gone(&e.to_string())),
            }
        }
        Ok(())
    }

    /// The worker went away mid-conversation: its exit as the error (or `why`).
    fn gone(&mut self, why: &str) -> EnvError {
        let e = self.exited().unwrap_or_else(|| EnvError::Exited { status: why.into(), stderr: self.stderr_text() });
        self.fail(e)
    }

    /// The deadline passed: the worker is stopped, and the error says so (or that it had
    /// exited, if it had: a process it left behind kept the pipe open).
    fn timed_out(&mut self, what: &'static str, timeout: Duration) -> EnvError {
        let e = match self.exited_now() {
            Some(e) => e,
            None => {
                self.kill_group();
                EnvError::Timeout { what, seconds: timeout.as_secs_f64(), stderr: self.stderr_text() }
            }
        };
        self.fail(e)
    }

    /// The worker's exit as an error, once it has exited (waiting a moment for it).
    fn exited(&mut self) -> Option<EnvError> {
        for _ in 0..50 {
            if let Some(e) = self.exited_now() {
                return Some(e);
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        None
    }

    /// The worker's exit as an error if it has exited; what it left in its group is killed.
    fn exited_now(&mut self) -> Option<EnvError> {
        if !self.has_exited() {
            return None;
        }
        let status = self.kill_group().map_or_else(|| "unknown status".into(), |s| s.to_string());
        // Let the stderr thread drain what the worker wrote last.
        std::thread::sleep(Duration::from_millis(20));
        Some(EnvError::Exited { status, stderr: self.stderr_text() })
    }

    /// Whether the worker has exited, without reaping it (so that its process group id stays
    /// its own until [`Self::kill_group`]).
    fn has_exited(&self) -> bool {
        // SAFETY: `info` is a valid, zeroed siginfo_t that waitid fills.
        let mut info: libc::siginfo_t = unsafe { std::mem::zeroed() };
        let flags = libc::WEXITED | libc::WNOHANG | libc::WNOWAIT;
        let r = unsafe { libc::waitid(libc::P_PID, self.child.id(), &mut info, flags) };
        // SAFETY: waitid succeeded and filled `info` (si_pid is 0 while the child runs).
        r == 0 && unsafe { info.si_pid() } != 0
    }

    /// Kills the worker's process group (the worker and what it started in it) and reaps
    /// the worker, returning how it ended.
    fn kill_group(&mut self) -> Option<ExitStatus> {
        if !self.reaped {
            // SAFETY: a plain syscall. The group is the worker's own (process_group(0)) and,
            // the worker not being reaped yet, its id cannot have been reused.
            unsafe { libc::kill(-(self.child.id() as libc::pid_t), libc::SIGKILL) };
            self.reaped = true;
        }
        self.child.wait().ok()
    }

    fn stderr_text(&self) -> String {
        let tail = self.stderr.lock().unwrap_or_else(|p| p.into_inner());
        let bytes: Vec<u8> = tail.iter().copied().collect();
        shown(&bytes, STDERR_TAIL_BYTES, true)
    }

    /// Records `e` as the worker's failure (it is not asked anything again) and returns it.
    fn fail(&mut self, e: EnvError) -> EnvError {
        self.failed = Some(e.clone());
        e
    }
}

impl Drop for Worker {
    fn drop(&mut self) {
        // Asked to quit (one non-blocking write), given a second, then its group is killed
        // either way: whatever the env started goes with it.
        if self.failed.is_none() && matches!(self.stdin.write(b"Q"), Ok(1)) {
            for _ in 0..100 {
                if self.has_exited() {
                    break;
                }
                std::thread::sleep(Duration::from_millis(10));
            }
        }
        self.kill_group();
    }
}

/// Whether `fd` is ready for `events` (or was closed) within `wait`.
fn ready(fd: std::os::fd::RawFd, events: libc::c_short, wait: Duration) -> bool {
    let mut p = libc::pollfd { fd, events, revents: 0 };
    let ms = wait.as_millis().clamp(1, i32::MAX as u128) as i32;
    loop {
        // SAFETY: one valid pollfd for the duration of the call.
        let r = unsafe { libc::poll(&mut p, 1, ms) };
        if r < 0 && std::io::Error::last_os_error().kind() == std::io::ErrorKind::Interrupted {
            continue;
        }
        return r > 0;
    }
}

/// Makes writes to the worker's stdin return `WouldBlock` instead of waiting.
fn set_nonblocking(stdin: &ChildStdin) {
    let fd = stdin.as_raw_fd();
    // SAFETY: fcntl on a descriptor this process owns.
    unsafe {
        let flags = libc::fcntl(fd, libc::F_GETFL);
        libc::fcntl(fd, libc::F_SETFL, flags | libc::O_NONBLOCK);
    }
}

/// Keeps the last [`STDERR_TAIL_BYTES`] the worker writes to stderr.
fn spawn_stderr_tail(mut err: std::process::ChildStderr, tail: Arc<Mutex<VecDeque<u8>>>) {
    std::thread::spawn(move || {
        let mut buf = [0u8; 4096];
        while let Ok(k) = err.read(&mut buf) {
            if k == 0 {
                break;
            }
            let mut t = tail.lock().unwrap_or_else(|p| p.into_inner());
            t.extend(&buf[..k]);
            let excess = t.len().saturating_sub(STDERR_TAIL_BYTES);
            t.drain(..excess);
        }
    });
}
