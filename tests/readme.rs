//! The README's shell examples are run, the way rustdoc runs doc examples: every fenced
//! ```` ```console ```` block is a session. A line starting with `$ ` is a command (continued
//! on the next line after a trailing `\`, and through a heredoc to its terminator); the lines
//! after it are what it prints: each must appear, in order, in its output, where `…` stands
//! for any text. A command must exit 0 unless its expected lines end with `[exit N]`. A
//! command ending in `&` runs in the background (its expected lines are matched against what
//! it printed by the end of the block) and is stopped with the block.
//!
//! Each block runs with the built `dycot` first on `PATH`, in a fresh directory holding a
//! link to the repository's `examples/`; port 8080 in a block is replaced by a free port, so
//! the examples run beside whatever else listens here.

use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

/// One command of a block and what it must print.
#[derive(Debug)]
struct Step {
    command: String,
    expected: Vec<String>,
    exit: i32,
    background: bool,
}

/// The `console` blocks of `text`, as (first line number, steps).
fn blocks(text: &str) -> Vec<(usize, Vec<Step>)> {
    let mut out = Vec::new();
    let mut lines = text.lines().enumerate();
    while let Some((n, line)) = lines.next() {
        if line.trim() != "```console" {
            continue;
        }
        let mut body = Vec::new();
        for (_, l) in lines.by_ref() {
            if l.trim_start().starts_with("```") {
                break;
            }
            body.push(l.to_string());
        }
        out.push((n + 1, steps(&body)));
    }
    out
}

fn steps(body: &[String]) -> Vec<Step> {
    let mut steps: Vec<Step> = Vec::new();
    let mut i = 0;
    while i < body.len() {
        let line = &body[i];
        i += 1;
        let Some(first) = line.strip_prefix("$ ") else {
            let t = line.trim_end();
            if let Some(s) = steps.last_mut() {
                if let Some(code) = t.strip_prefix("[exit ").and_then(|c| c.strip_suffix(']')) {
                    s.exit = code.parse().expect("[exit N]");
                } else if !t.is_empty() {
                    s.expected.push(t.to_string());
                }
            }
            continue;
        };
        let mut command = first.to_string();
        // Continuations, then a heredoc begun on any of their lines.
        while command.ends_with('\\') && i < body.len() {
            command.push('\n');
            command.push_str(&body[i]);
            i += 1;
        }
        let heredoc = command
            .rsplit("<<")
            .next()
            .filter(|_| command.contains("<<"))
            .map(|t| t.split_whitespace().next().unwrap_or("").trim_matches('\'').trim_matches('"').to_string());
        if let Some(end) = heredoc.filter(|e| !e.is_empty()) {
            while i < body.len() {
                command.push('\n');
                command.push_str(&body[i]);
                i += 1;
                if body[i - 1].trim() == end {
                    break;
                }
            }
        }
        let background = command.trim_end().ends_with('&');
        steps.push(Step { command, expected: Vec::new(), exit: 0, background });
    }
    steps
}

/// Whether `pattern` (with `…` for any text) matches all of `line`.
fn matches(pattern: &str, line: &str) -> bool {
    let parts: Vec<&str> = pattern.split('…').collect();
    if parts.len() == 1 {
        return pattern == line;
    }
    let mut rest = line;
    for (k, p) in parts.iter().enumerate() {
        if k == 0 {
            let Some(r) = rest.strip_prefix(p) else { return false };
            rest = r;
        } else if k == parts.len() - 1 {
            return rest.ends_with(p);
        } else {
            let Some(at) = rest.find(p) else { return false };
            rest = &rest[at + p.len()..];
        }
    }
    true
}

/// Checks that every expected line matches a line of `output`, in order.
fn check(block: usize, step: &Step, output: &str) -> Result<(), String> {
    let lines: Vec<&str> = output.lines().map(str::trim_end).collect();
    let mut at = 0;
    for want in &step.expected {
        match lines[at..].iter().position(|l| matches(want, l)) {
            Some(k) => at += k + 1,
            None => {
                return Err(format!(
                    "README block at line {block}: `{}`\n  expected a line matching: {want}\n  output:\n{output}",
                    step.command
                ))
            }
        }
    }
    Ok(())
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

/// A process group stopped when dropped, also when the test fails.
struct Group(i32);

impl Drop for Group {
    fn drop(&mut self) {
        // SAFETY: signalling the process group this test started.
        unsafe { libc::kill(-self.0, libc::SIGKILL) };
    }
}

fn run_block(line: usize, steps: &[Step]) -> Result<(), String> {
    let dir = tempfile::tempdir().unwrap();
    let repo = Path::new(env!("CARGO_MANIFEST_DIR"));
    std::os::unix::fs::symlink(repo.join("examples"), dir.path().join("examples")).unwrap();
    let port = free_port().to_string();
    let bin = PathBuf::from(env!("CARGO_BIN_EXE_dycot"));
    let path = format!("{}:{}", bin.parent().unwrap().display(), std::env::var("PATH").unwrap_or_default());
    let mut script = String::from("set -u\n");
    for (k, s) in steps.iter().enumerate() {
        let cmd = s.command.replace("8080", &port);
        if s.background {
            let cmd = cmd.trim_end().trim_end_matches('&');
            script.push_str(&format!("{cmd} >.bg-{k}.log 2>&1 &\n"));
        } else {
            script.push_str(&format!("echo '@@begin {k}'\n{{\n{cmd}\n}} 2>&1\necho \"@@end {k} $?\"\n"));
        }
    }
    let mut child = Command::new("bash")
        .arg("-c")
        .arg(&script)
        .current_dir(dir.path())
        .env("PATH", path)
        .env("DYCOT_CACHE_DIR", std::env::var("DYCOT_CACHE_DIR").unwrap_or_else(|_| default_cache()))
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .process_group(0)
        .spawn()
        .unwrap();
    let _group = Group(child.id() as i32);
    let mut out = String::new();
    std::io::Read::read_to_string(child.stdout.as_mut().unwrap(), &mut out).unwrap();
    let _ = child.wait();
    for (k, s) in steps.iter().enumerate() {
        let s = Step {
            command: s.command.clone(),
            expected: s.expected.iter().map(|e| e.replace("8080", &port)).collect(),
            exit: s.exit,
            background: s.background,
        };
        let printed = if s.background {
            std::fs::read_to_string(dir.path().join(format!(".bg-{k}.log"))).unwrap_or_default()
        } else {
            let begin = format!("@@begin {k}\n");
            let from =
                out.find(&begin).ok_or_else(|| format!("block at {line}: `{}` did not run:\n{out}", s.command))?;
            let rest = &out[from + begin.len()..];
            let end_tag = format!("@@end {k} ");
            let to = rest.find(&end_tag).ok_or_else(|| format!("block at {line}: `{}` did not end", s.command))?;
            let status: i32 = rest[to + end_tag.len()..].lines().next().unwrap_or("").trim().parse().unwrap_or(-1);
            if status != s.exit {
                return Err(format!(
                    "README block at line {line}: `{}` exited {status}, expected {}:\n{}",
                    s.command,
                    s.exit,
                    &rest[..to]
                ));
            }
            rest[..to].to_string()
        };
        check(line, &s, &printed)?;
    }
    Ok(())
}

fn default_cache() -> String {
    format!("{}/.cache/dycot", std::env::var("HOME").unwrap_or_else(|_| "/tmp".into()))
}

#[test]
fn the_harness_reads_commands_outputs_and_exit_codes() {
    let b = blocks(
        "x\n```console\n$ echo a \\\n  b\na b\n$ cat <<'T'\nq\nT\nq\n$ false\n[exit 1]\n$ sleep 9 &\n$ cat \\\n  -n <<E\nz\nE\n```\n",
    );
    assert_eq!(b.len(), 1);
    let s = &b[0].1;
    assert_eq!(s.len(), 5);
    assert_eq!(s[4].command, "cat \\\n  -n <<E\nz\nE");
    assert_eq!(s[0].command, "echo a \\\n  b");
    assert_eq!(s[0].expected, vec!["a b"]);
    assert_eq!(s[1].command, "cat <<'T'\nq\nT");
    assert_eq!((s[2].exit, s[3].background), (1, true));
    assert!(matches("{\"id\":\"…\",\"ok\":true…}", "{\"id\":\"5c\",\"ok\":true,\"x\":1}"));
    assert!(!matches("a…c", "abd"));
    // A wrong expectation fails, so the README test can fail.
    let wrong = Step { command: "echo".into(), expected: vec!["nope".into()], exit: 0, background: false };
    assert!(check(1, &wrong, "yes\n").is_err());
}

#[test]
fn every_console_example_in_the_readme_runs_as_written() {
    let text = std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("README.md")).unwrap();
    let all = blocks(&text);
    // The serve, fuzz, reward and train sections each have checked examples.
    assert!(all.len() >= 4, "only {} console blocks in the README", all.len());
    let mut failures = Vec::new();
    for (line, steps) in &all {
        if let Err(e) = run_block(*line, steps) {
            failures.push(e);
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n\n"));
}
