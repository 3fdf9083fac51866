//! Warm AssemblyScript compiler workers: long-lived node processes, each inside the same jail
//! and limits a cold `asc` run gets, fed one snippet at a time.
//!
//! A cold compile starts node, loads the compiler and binaryen and JIT-compiles them again
//! for every snippet (seconds); a warm worker pays that once. Each worker gets its own scratch
//! root (the only writable directory of its jail); every job gets a fresh `job-N` directory
//! beneath it, removed before the next job starts, so a worker never sees an earlier
//! snippet's files. A worker is retired after a compiler exception, a limit (time, memory,
//! crash) or [`MAX_JOBS`] jobs, and belongs to one [`Pool`], which belongs to one
//! [`crate::Compiler`] (one search run): code from another run never reaches it.

use std::io::{BufRead, BufReader, Read, Write};
use std::path::Path;
use std::process::{Child, ChildStdin, Command};
use std::sync::mpsc::{self, Receiver, RecvTimeoutError};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use serde::Deserialize;

use super::cage::{spawn_caged, CagedOutput, Scratch};
use super::limits::CompileLimits;
use crate::error::RewardError;
use crate::jail::{self, JailMode};
use crate::toolchain::AscToolchain;

/// Jobs a worker runs before it is replaced (bounds heap growth inside node).
pub const MAX_JOBS: u32 = 64;

/// Longest reply line read from a worker, bytes.
const MAX_REPLY_BYTES: u64 = 8 << 20;

/// Lines that are not replies (a stray `console.log`) tolerated per worker.
const MAX_STRAY_LINES: usize = 1024;

/// The worker program, written into each worker's scratch root.
const WORKER_JS: &str = r#"// DyCoT-RE AssemblyScript compile worker: one job per line on stdin.
import { createInterface } from "node:readline";
import { pathToFileURL } from "node:url";
const asc = await import(pathToFileURL(process.argv[2]).href);
const flags = JSON.parse(process.argv[3]);
const reply = (o) => process.stdout.write("@@dycot " + JSON.stringify(o) + "\n");
reply({ ready: true });
for await (const line of createInterface({ input: process.stdin, crlfDelay: Infinity })) {
  const job = JSON.parse(line);
  if (typeof job.dir !== "string" || !/^job-[0-9]+$/.test(job.dir)) throw new Error("bad job");
  const stdout = asc.createMemoryStream(), stderr = asc.createMemoryStream();
  let result;
  try {
    result = await asc.main(["reward.ts", ...flags, "-o", "reward.wasm", "--baseDir", job.dir], { stdout, stderr });
  } catch (e) {
    reply({ ok: false, fatal: true, stderr: stderr.toString() + "\n" + String((e && e.stack) || e) });
    continue;
  }
  const error = result.error ? String(result.error.message || result.error) : null;
  const fatal = error !== null && !/^\d+ (parse|compile) error/.test(error);
  reply({ ok: error === null, fatal, stderr: stderr.toString() + (fatal ? "\n" + error : "") });
}
"#;

#[derive(Debug, Deserialize)]
struct Reply {
    #[serde(default)]
    ready: bool,
    #[serde(default)]
    ok: bool,
    #[serde(default)]
    fatal: bool,
    #[serde(default)]
    stderr: String,
}

/// What the worker's process printed to its own stderr (node's crash reports), bounded.
type StderrTail = Arc<Mutex<Vec<u8>>>;

/// One running worker.
struct Worker {
    child: Child,
    stdin: ChildStdin,
    replies: Receiver<Reply>,
    stderr: StderrTail,
    root: Scratch,
    jobs: u32,
    /// Whether it ran jailed, so a pool never hands a jailed caller an unjailed worker.
    mode: JailMode,
}

impl Worker {
    fn start(tc: &AscToolchain, flags: &[&str], limits: CompileLimits, mode: JailMode) -> Result<Worker, RewardError> {
        let root = Scratch::new()?;
        std::fs::write(root.path().join("worker.mjs"), WORKER_JS)
            .map_err(|e| RewardError::io("writing the compile worker", e))?;
        let heap_mb = (limits.memory_bytes >> 20).clamp(64, 4096) / 2;
        let dist = tc.library();
        let flags_json = serde_json::to_string(flags).expect("strings serialise");
        let mut cmd = Command::new(&tc.node);
        cmd.arg(format!("--max-old-space-size={heap_mb}")).arg("worker.mjs").arg(&dist).arg(flags_json);
        let policy = tc.jail_policy(root.path());
        let dir = root.path().to_path_buf();
        let mut child = on_keeper_thread(move || spawn_caged(cmd, &dir, limits, &policy, mode, true))?;
        let stdin = child.stdin.take().expect("piped");
        let stdout = child.stdout.take().expect("piped");
        let stderr_pipe = child.stderr.take().expect("piped");
        let (tx, replies) = mpsc::channel();
        std::thread::spawn(move || read_replies(stdout, tx));
        let stderr: StderrTail = Arc::default();
        let tail = stderr.clone();
        std::thread::spawn(move || keep_tail(stderr_pipe, tail));
        let mut w = Worker { child, stdin, replies, stderr, root, jobs: 0, mode };
        match w.replies.recv_timeout(limits.timeout) {
            Ok(r) if r.ready => Ok(w),
            _ => {
                let out = w.finish(false);
                Err(RewardError::Toolchain {
                    detail: format!("the AssemblyScript compile worker did not start: {}", out.stderr.trim()),
                })
            }
        }
    }

    /// Compiles `source` in a fresh job directory ([`Worker::job_dir`] until the next job).
    /// Returns the outcome in the shape of a cold run and whether the worker can take another
    /// job.
    fn compile(&mut self, source: &str, limits: CompileLimits) -> Result<(CagedOutput, bool), RewardError> {
        self.jobs += 1;
        let name = format!("job-{}", self.jobs);
        let dir = self.root.path().join(&name);
        std::fs::create_dir(&dir).map_err(|e| RewardError::io("creating the job directory", e))?;
        std::fs::write(dir.join("reward.ts"), source).map_err(|e| RewardError::io("writing the snippet", e))?;
        if jail::runs_as_jail_user(self.mode) {
            jail::hand_over(&dir)?;
        }
        let request = format!("{{\"dir\":\"{name}\"}}\n");
        if self.stdin.write_all(request.as_bytes()).and_then(|_| self.stdin.flush()).is_err() {
            return Ok((self.finish(false), false));
        }
        let deadline = Instant::now() + limits.timeout;
        loop {
            match self.replies.recv_timeout(deadline.saturating_duration_since(Instant::now())) {
                Ok(r) if r.ready => continue,
                Ok(r) => {
                    let reusable = !r.fatal && self.jobs < MAX_JOBS;
                    let out = CagedOutput { success: r.ok, stderr: r.stderr, timed_out: false, signal: None };
                    return Ok((out, reusable));
                }
                Err(RecvTimeoutError::Timeout) => return Ok((self.finish(true), false)),
                Err(RecvTimeoutError::Disconnected) => return Ok((self.finish(false), false)),
            }
        }
    }

    /// The finished job's directory.
    fn job_dir(&self) -> std::path::PathBuf {
        self.root.path().join(format!("job-{}", self.jobs))
    }

    /// Kills the worker's process group and reports how it ended.
    fn finish(&mut self, timed_out: bool) -> CagedOutput {
        let pid = self.child.id() as i32;
        // SAFETY: signalling our own child's process group.
        unsafe { libc::kill(-pid, libc::SIGKILL) };
        let status = self.child.wait().ok();
        // The stderr reader ends at EOF, shortly after the kill.
        let until = Instant::now() + Duration::from_millis(200);
        while Arc::strong_count(&self.stderr) > 1 && Instant::now() < until {
            std::thread::sleep(Duration::from_millis(2));
        }
        let stderr = String::from_utf8_lossy(&self.stderr.lock().unwrap_or_else(|e| e.into_inner())).into_owned();
        use std::os::unix::process::ExitStatusExt;
        let signal = if timed_out { None } else { status.and_then(|s| s.signal()) };
        CagedOutput { success: false, stderr, timed_out, signal }
    }
}

impl Drop for Worker {
    fn drop(&mut self) {
        let pid = self.child.id() as i32;
        // SAFETY: signalling our own child's process group.
        unsafe { libc::kill(-pid, libc::SIGKILL) };
        let _ = self.child.wait();
    }
}

/// Runs `f` on one thread that lives as long as the process. The jail gives every compiler
/// the parent-death signal (`PR_SET_PDEATHSIG`), which fires when the *thread* that spawned it
/// exits; a warm worker outlives the caller's thread (tokio's blocking pool retires idle
/// threads, test threads end), so workers are spawned from here.
fn on_keeper_thread<T: Send + 'static>(f: impl FnOnce() -> T + Send + 'static) -> T {
    type Job = Box<dyn FnOnce() + Send>;
    static KEEPER: std::sync::OnceLock<mpsc::Sender<Job>> = std::sync::OnceLock::new();
    let keeper = KEEPER.get_or_init(|| {
        let (tx, rx) = mpsc::channel::<Job>();
        std::thread::Builder::new()
            .name("dycot-asc-keeper".into())
            .spawn(move || {
                for job in rx {
                    job();
                }
            })
            .expect("the keeper thread starts");
        tx
    });
    let (tx, rx) = mpsc::sync_channel(1);
    keeper
        .send(Box::new(move || {
            let _ = tx.send(std::panic::catch_unwind(std::panic::AssertUnwindSafe(f)));
        }))
        .expect("the keeper thread lives as long as the process");
    match rx.recv().expect("the keeper thread runs every job") {
        Ok(v) => v,
        Err(panic) => std::panic::resume_unwind(panic),
    }
}

fn read_replies(stdout: impl Read, tx: mpsc::Sender<Reply>) {
    let mut r = BufReader::new(stdout);
    let mut stray = 0;
    loop {
        let mut line = Vec::new();
        match r.by_ref().take(MAX_REPLY_BYTES).read_until(b'\n', &mut line) {
            Ok(0) | Err(_) => return,
            Ok(_) if !line.ends_with(b"\n") => return,
            Ok(_) => {}
        }
        let parsed = line.strip_prefix(b"@@dycot ").and_then(|l| serde_json::from_slice::<Reply>(l).ok());
        match parsed {
            Some(reply) => {
                if tx.send(reply).is_err() {
                    return;
                }
            }
            None => {
                stray += 1;
                if stray > MAX_STRAY_LINES {
                    return;
                }
            }
        }
    }
}

fn keep_tail(mut pipe: impl Read, tail: StderrTail) {
    let mut buf = [0u8; 8192];
    while let Ok(n) = pipe.read(&mut buf) {
        if n == 0 {
            break;
        }
        let mut t = tail.lock().unwrap_or_else(|e| e.into_inner());
        t.extend_from_slice(&buf[..n]);
        let len = t.len();
        if len > 64 << 10 {
            t.drain(..len - (64 << 10));
        }
    }
}

/// Idle warm workers of one compiler, started on demand.
#[derive(Default)]
pub(crate) struct Pool {
    idle: Mutex<Vec<Worker>>,
    started: std::sync::atomic::AtomicU64,
}

impl std::fmt::Debug for Pool {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let n = self.idle.lock().map(|v| v.len()).unwrap_or(0);
        f.debug_struct("Pool").field("idle", &n).finish()
    }
}

/// What one warm compile produced: the cold-run-shaped outcome and the module bytes when
/// the compiler succeeded.
pub(crate) struct Compiled {
    pub out: CagedOutput,
    pub wasm: Option<Result<Vec<u8>, RewardError>>,
    /// The scratch root, for redacting paths out of diagnostics.
    pub root: std::path::PathBuf,
}

impl Pool {
    /// Workers started so far.
    pub fn started(&self) -> u64 {
        self.started.load(std::sync::atomic::Ordering::Relaxed)
    }

    /// Compiles `source` on an idle worker (or a new one), reading the module with `read`.
    pub fn compile(
        &self,
        tc: &AscToolchain,
        flags: &[&str],
        limits: CompileLimits,
        mode: JailMode,
        source: &str,
        read: impl FnOnce(&Path) -> Result<Vec<u8>, RewardError>,
    ) -> Result<Compiled, RewardError> {
        let idle = {
            let mut v = self.idle.lock().unwrap_or_else(|e| e.into_inner());
            let at = v.iter().rposition(|w| w.mode == mode);
            at.map(|i| v.swap_remove(i))
        };
        // A worker that died while idle (killed from outside) is replaced, not reported as a
        // crash of the next snippet.
        let idle = idle.and_then(|mut w| matches!(w.child.try_wait(), Ok(None)).then_some(w));
        let mut worker = match idle {
            Some(w) => w,
            None => {
                self.started.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                Worker::start(tc, flags, limits, mode)?
            }
        };
        let (out, reusable) = worker.compile(source, limits)?;
        let dir = worker.job_dir();
        let wasm_path = dir.join("reward.wasm");
        let wasm = (out.success && super::output::left(&wasm_path)).then(|| read(&wasm_path));
        let root = worker.root.path().to_path_buf();
        let _ = std::fs::remove_dir_all(&dir);
        if reusable {
            let mut v = self.idle.lock().unwrap_or_else(|e| e.into_inner());
            v.push(worker);
        }
        Ok(Compiled { out, wasm, root })
    }
}
