//! A jailed compiler dies with the host: a snippet that makes rustc block forever (reading its
//! own jobserver pipe) leaves no process behind once `dycot` is killed.

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// Pids of the processes whose parent is `parent`.
fn children(parent: u32) -> Vec<u32> {
    let mut out = Vec::new();
    for e in std::fs::read_dir("/proc").unwrap().flatten() {
        let Ok(pid) = e.file_name().to_string_lossy().parse::<u32>() else { continue };
        let Ok(stat) = std::fs::read_to_string(format!("/proc/{pid}/stat")) else { continue };
        // pid (comm) state ppid ...; comm may hold spaces, so split after the last ')'.
        let Some(rest) = stat.rsplit_once(')').map(|(_, r)| r) else { continue };
        if rest.split_whitespace().nth(1).and_then(|p| p.parse::<u32>().ok()) == Some(parent) {
            out.push(pid);
        }
    }
    out
}

fn alive(pid: u32) -> bool {
    std::fs::read_to_string(format!("/proc/{pid}/stat"))
        .is_ok_and(|s| !s.rsplit_once(')').is_some_and(|(_, r)| r.trim_start().starts_with('Z')))
}

#[test]
fn a_blocked_jailed_compiler_is_killed_with_the_host() {
    if std::env::var_os("DYCOT_TEST_NO_JAIL").is_some() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let snippet = dir.path().join("hang.rs");
    std::fs::write(&snippet, "const S: &[u8] = include_bytes!(\"/dev/fd/3\");\nfn compute_reward(t: &Transition, c: &mut Components) -> f32 { S.len() as f32 }\n").unwrap();
    let mut host = Command::new(env!("CARGO_BIN_EXE_dycot"))
        .args([
            "reward",
            "check",
            snippet.to_str().unwrap(),
            "--env",
            "cartpole",
            "--json",
            "--skip-scan",
            "--transitions",
            "16",
        ])
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let started = Instant::now();
    let compiler = loop {
        if let Some(pid) = children(host.id())
            .into_iter()
            .find(|p| std::fs::read_to_string(format!("/proc/{p}/cmdline")).is_ok_and(|c| c.contains("reward.rs")))
        {
            break pid;
        }
        assert!(started.elapsed() < Duration::from_secs(30), "the compiler never started");
        if let Ok(Some(status)) = host.try_wait() {
            panic!("dycot ended before the compiler blocked: {status}");
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    // Give the compiler time to block on the pipe, then kill the host outright.
    std::thread::sleep(Duration::from_millis(500));
    host.kill().unwrap();
    host.wait().unwrap();
    let killed = Instant::now();
    while alive(compiler) {
        assert!(killed.elapsed() < Duration::from_secs(5), "the jailed compiler {compiler} outlived the host");
        std::thread::sleep(Duration::from_millis(20));
    }
}
