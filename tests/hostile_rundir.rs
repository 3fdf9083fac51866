//! A run directory is hostile input when it is read back. Each file `report`, `compare` and
//! `run --resume` read is replaced in turn by a symbolic link to a secret file, to
//! `/proc/self/environ` and to `/dev/zero`, by a FIFO and by a 2 GiB sparse file: each command
//! ends within seconds with a typed error naming the file (or, for what a run can do without,
//! goes on without it), never shows the secret, and stays within a bounded memory.

use std::os::unix::process::ExitStatusExt;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

const SECRET: &str = "HOSTILE-RUNDIR-SECRET-2b1c";

/// What a file is replaced by.
#[derive(Debug, Clone, Copy)]
enum Plant {
    SecretLink,
    Environ,
    DevZero,
    Fifo,
    Sparse,
}

const PLANTS: [Plant; 5] = [Plant::SecretLink, Plant::Environ, Plant::DevZero, Plant::Fifo, Plant::Sparse];

fn plant(path: &Path, how: Plant, secret: &Path) {
    let _ = std::fs::remove_file(path);
    match how {
        Plant::SecretLink => std::os::unix::fs::symlink(secret, path).unwrap(),
        Plant::Environ => std::os::unix::fs::symlink("/proc/self/environ", path).unwrap(),
        Plant::DevZero => std::os::unix::fs::symlink("/dev/zero", path).unwrap(),
        Plant::Fifo => {
            use std::os::unix::ffi::OsStrExt;
            let c = std::ffi::CString::new(path.as_os_str().as_bytes()).unwrap();
            // SAFETY: a valid path.
            assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o644) }, 0);
        }
        Plant::Sparse => std::fs::File::create(path).unwrap().set_len(2 << 30).unwrap(),
    }
}

struct Ran {
    code: Option<i32>,
    out: String,
    max_rss_kib: i64,
    took: Duration,
}

/// Runs `dycot args…` with the secret in its environment; kills it after 20 s (a hang).
fn dycot(args: &[&str]) -> Ran {
    let start = Instant::now();
    let child = Command::new(env!("CARGO_BIN_EXE_dycot"))
        .args(args)
        .env("DYCOT_TEST_SECRET", SECRET)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let pid = child.id() as libc::pid_t;
    let killer = std::thread::spawn(move || {
        for _ in 0..200 {
            std::thread::sleep(Duration::from_millis(100));
            // SAFETY: probing (signal 0) and killing our own child.
            if unsafe { libc::kill(pid, 0) } != 0 {
                return;
            }
        }
        unsafe { libc::kill(pid, libc::SIGKILL) };
    });
    let mut child = child;
    let (mut so, mut se) = (child.stdout.take().unwrap(), child.stderr.take().unwrap());
    let err_reader = std::thread::spawn(move || {
        let mut s = String::new();
        std::io::Read::read_to_string(&mut se, &mut s).ok();
        s
    });
    let mut out = String::new();
    std::io::Read::read_to_string(&mut so, &mut out).ok();
    let mut status = 0;
    // SAFETY: an all-zero rusage is a valid value to be filled in.
    let mut usage: libc::rusage = unsafe { std::mem::zeroed() };
    // SAFETY: waiting for our own child, with valid out-pointers.
    let waited = unsafe { libc::wait4(pid, &mut status, 0, &mut usage) };
    assert_eq!(waited, pid);
    let _ = killer.join();
    out.push_str(&err_reader.join().unwrap());
    let st = std::process::ExitStatus::from_raw(status);
    Ran { code: st.code(), out, max_rss_kib: usage.ru_maxrss, took: start.elapsed() }
}

fn copy_dir(from: &Path, to: &Path) {
    let _ = std::fs::remove_dir_all(to);
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap().flatten() {
        let t = to.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            copy_dir(&e.path(), &t);
        } else {
            std::fs::copy(e.path(), &t).unwrap();
        }
    }
}

/// A finished run of the built-in reward (no LLM): one iteration, one small training.
fn finished_run(root: &Path) -> PathBuf {
    let dir = root.join("run");
    let r = dycot(&[
        "run",
        "--env",
        "cartpole",
        "--method",
        "human",
        "--candidates",
        "1",
        "--train-steps",
        "512",
        "--out",
        dir.to_str().unwrap(),
        "--quiet",
    ]);
    assert_eq!(r.code, Some(0), "{}", r.out);
    for f in ["config.toml", "state.json", "iter-00/candidates.json", "iter-00/train-00.json", "best/summary.json"] {
        assert!(dir.join(f).is_file(), "the run wrote {f}");
    }
    dir
}

/// Checks one hostile command: it ended in time, within memory, without the secret; with
/// `must_fail`, as an error that names `file`.
fn judge(what: &str, r: &Ran, file: &str, must_fail: bool) {
    assert!(r.code.is_some(), "{what}: killed (a hang?) after {:?}: {}", r.took, r.out);
    assert!(r.took < Duration::from_secs(10), "{what}: took {:?}", r.took);
    assert!(!r.out.contains(SECRET), "{what}: the secret was shown: {}", r.out);
    assert!(!r.out.contains("PATH=") && !r.out.contains("HOME="), "{what}: the environment was shown: {}", r.out);
    assert!(r.max_rss_kib < 512 * 1024, "{what}: {} MiB resident", r.max_rss_kib / 1024);
    if must_fail {
        assert_eq!(r.code, Some(2), "{what}: {}", r.out);
        let name = Path::new(file).file_name().unwrap().to_str().unwrap();
        assert!(r.out.contains(name), "{what}: the error does not name {name}: {}", r.out);
    }
}

#[test]
fn report_and_compare_refuse_every_planted_file_quickly_and_show_no_secret() {
    let root = tempfile::tempdir().unwrap();
    let secret = root.path().join("secret.txt");
    std::fs::write(&secret, SECRET).unwrap();
    let run = finished_run(root.path());
    let subject = root.path().join("subject");
    for file in ["config.toml", "state.json", "best/episode.gif"] {
        for how in PLANTS {
            copy_dir(&run, &subject);
            plant(&subject.join(file), how, &secret);
            let s = subject.to_str().unwrap();
            // The episode GIF is optional: the report is written without it.
            let must_fail = file != "best/episode.gif";
            judge(&format!("report, {file} as {how:?}"), &dycot(&["report", s]), file, must_fail);
            judge(&format!("compare, {file} as {how:?}"), &dycot(&["compare", s]), file, must_fail);
        }
    }
}

#[test]
fn resume_refuses_every_planted_file_quickly_and_shows_no_secret() {
    let root = tempfile::tempdir().unwrap();
    let secret = root.path().join("secret.txt");
    std::fs::write(&secret, SECRET).unwrap();
    let run = finished_run(root.path());
    // Without state.json the run is back inside iteration 0: resuming reads the candidate
    // checkpoint and the training result again.
    let subject = root.path().join("subject");
    for file in ["config.toml", "iter-00/candidates.json", "iter-00/train-00.json", "events.jsonl", "state.json"] {
        for how in PLANTS {
            copy_dir(&run, &subject);
            if file != "state.json" {
                std::fs::remove_file(subject.join("state.json")).unwrap();
            }
            plant(&subject.join(file), how, &secret);
            let r = dycot(&["run", "--resume", subject.to_str().unwrap(), "--quiet"]);
            // The event log is only appended to: a large file there is no harm to it.
            let must_fail = !(file == "events.jsonl" && matches!(how, Plant::Sparse));
            judge(&format!("resume, {file} as {how:?}"), &r, file, must_fail);
            assert_eq!(std::fs::read_to_string(&secret).unwrap(), SECRET, "nothing was written through a link");
        }
    }
    // The control: the same run, unplanted, resumes to its end.
    copy_dir(&run, &subject);
    std::fs::remove_file(subject.join("state.json")).unwrap();
    let r = dycot(&["run", "--resume", subject.to_str().unwrap(), "--quiet"]);
    assert_eq!(r.code, Some(0), "{}", r.out);
}

#[test]
fn a_replay_transcript_that_is_not_a_regular_file_is_refused_at_once() {
    let root = tempfile::tempdir().unwrap();
    let secret = root.path().join("secret.txt");
    std::fs::write(&secret, SECRET).unwrap();
    for how in PLANTS {
        let t = root.path().join(format!("transcript-{how:?}.jsonl"));
        plant(&t, how, &secret);
        let out = root.path().join(format!("out-{how:?}"));
        let r = dycot(&[
            "run",
            "--env",
            "cartpole",
            "--llm",
            "replay",
            "--replay",
            t.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--quiet",
        ]);
        judge(&format!("replay transcript as {how:?}"), &r, t.to_str().unwrap(), true);
    }
}
