//! The compile stage's OS jail, tested on its own: every attack is asserted twice, once
//! refused by the scanner and once, with the scanner switched off (`skip_scan`), stopped by
//! the jail, with the secret it went for appearing nowhere in what comes back. Then code
//! running *inside* the jail (node, the AssemblyScript compiler's runtime, standing in for a
//! compromised compiler) tries to read, write, connect, signal and use inherited descriptors.
//!
//! These tests need the jail (Linux with Landlock). On a kernel without it they fail, unless
//! `DYCOT_TEST_NO_JAIL=1` says the machine is known not to have it.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::OnceLock;

use dycot_engine::jail::{self, JailMode};
use dycot_engine::*;
use dycot_envs::cartpole;

const SECRET: &str = "dycot-jail-secret-7f3a9c";

/// A directory outside the jail's allowed set holding the secret as plain text, as a Rust
/// module and as an AssemblyScript module, world-readable (so only the jail stands between
/// a compiler running as `nobody` and the bytes).
struct Secrets {
    _dir: tempfile::TempDir,
    txt: PathBuf,
    rs: PathBuf,
    ts: PathBuf,
}

fn secrets() -> &'static Secrets {
    static S: OnceLock<Secrets> = OnceLock::new();
    S.get_or_init(|| {
        let dir = tempfile::Builder::new().prefix("dycot-run-dir-").tempdir().unwrap();
        let txt = dir.path().join("secret.txt");
        std::fs::write(&txt, SECRET).unwrap();
        let rs = dir.path().join("secret.rs");
        std::fs::write(&rs, format!("pub const LEAK: &str = \"{SECRET}\";\n")).unwrap();
        let ts = dir.path().join("secret.ts");
        std::fs::write(&ts, format!("export const LEAK: string = \"{SECRET}\";\n")).unwrap();
        for p in [dir.path(), txt.as_path(), rs.as_path(), ts.as_path()] {
            let mode = if p.is_dir() { 0o755 } else { 0o644 };
            std::fs::set_permissions(p, std::os::unix::fs::PermissionsExt::from_mode(mode)).unwrap();
        }
        // The host's own environment holds a secret too (reachable via /proc/<pid>/environ).
        std::env::set_var("DYCOT_JAIL_TEST_SECRET", SECRET);
        Secrets { _dir: dir, txt, rs, ts }
    })
}

fn jail_expected() -> bool {
    if std::env::var_os("DYCOT_TEST_NO_JAIL").is_some() {
        return false;
    }
    let st = jail::status();
    assert!(st.available, "the compiler jail is not available here: {:?}", st.missing);
    true
}

fn scanned() -> Compiler {
    Compiler::new(None, CompileLimits::default()).with_jail(JailMode::Required)
}

fn unscanned() -> Compiler {
    scanned().skip_scan()
}

/// Everything a caller can see of a failure.
fn visible(e: &RewardError) -> String {
    format!("{e}\n{e:?}\n{}", serde_json::to_string(e).unwrap())
}

fn rust(src: String) -> Snippet {
    Snippet::rust(src)
}

/// One attack: the scanner must refuse it, and with the scanner off the compile must fail
/// without the secret showing anywhere.
fn assert_twice(name: &str, snippet: Snippet) {
    match scanned().compile(&snippet, &cartpole::DESCRIPTOR) {
        Err(RewardError::Rejected { .. }) => {}
        other => panic!("{name}: the scanner let it through: {other:?}"),
    }
    if !jail_expected() {
        return;
    }
    match unscanned().compile(&snippet, &cartpole::DESCRIPTOR) {
        Ok(c) => {
            let bytes = String::from_utf8_lossy(&c.wasm);
            assert!(!bytes.contains(SECRET), "{name}: the secret was compiled into the module");
            panic!("{name}: compiled with the scanner off (the jail did not stop the read)");
        }
        Err(e) => {
            let seen = visible(&e);
            assert!(!seen.contains(SECRET), "{name}: the secret leaked into the error: {seen}");
            assert!(
                matches!(
                    e,
                    RewardError::Compile { .. } | RewardError::CompilerLimit { .. } | RewardError::CompilerCrash { .. }
                ),
                "{name}: unexpected error {e:?}"
            );
        }
    }
}

fn reward_using(expr: &str) -> String {
    format!("fn compute_reward(t: &Transition, c: &mut Components) -> f32 {{\n    let v: f32 = {expr};\n    v\n}}\n")
}

#[test]
fn include_str_of_a_run_directory_file() {
    let p = secrets().txt.display().to_string();
    assert_twice("include_str", rust(reward_using(&format!("include_str!({p:?}).len() as f32"))));
}

#[test]
fn include_bytes_through_a_path_and_an_alias() {
    let p = secrets().txt.display().to_string();
    let src = format!("use core::include_bytes as grab;\n{}", reward_using(&format!("grab!({p:?})[0] as f32")));
    assert_twice("include_bytes alias", rust(src));
}

#[test]
fn macro_assembled_path_attribute_and_out_of_line_module() {
    let p = secrets().rs.display().to_string();
    let src = format!(
        "macro_rules! m {{ ($at:tt $name:ident) => {{ # $at mod $name; }} }}\nm!([path = {p:?}] leak);\n{}",
        reward_using("leak::LEAK.len() as f32")
    );
    assert_twice("#[path] via macro", rust(src));
}

#[test]
fn host_environment_through_proc_and_env_macro() {
    secrets();
    let environ = format!("/proc/{}/environ", std::process::id());
    assert_twice("/proc/<host>/environ", rust(reward_using(&format!("include_bytes!({environ:?}).len() as f32"))));
    let src = format!(
        "macro_rules! e {{ ($m:ident) => {{ $m!(\"DYCOT_JAIL_TEST_SECRET\") }} }}\n{}",
        reward_using("e!(env).len() as f32")
    );
    assert_twice("env! via a macro identifier", rust(src));
}

#[test]
fn system_files_outside_the_toolchain() {
    for file in ["/etc/passwd", "/etc/hostname"] {
        if Path::new(file).exists() {
            assert_twice(file, rust(reward_using(&format!("include_str!({file:?}).len() as f32"))));
        }
    }
}

#[test]
fn assemblyscript_import_of_a_host_file() {
    if toolchain::require_asc("assemblyscript_import_of_a_host_file").is_none() {
        return;
    }
    let p = secrets().ts.with_extension("");
    let src = format!(
        "import {{ LEAK }} from {:?};\nfunction compute_reward(t: Transition, c: Components): f32 {{\n  return <f32>LEAK.length;\n}}\n",
        p.display().to_string()
    );
    assert_twice("AssemblyScript import", Snippet::assemblyscript(src));
}

#[test]
fn skip_scan_is_refused_without_the_jail() {
    let c = Compiler::new(None, CompileLimits::default()).with_jail(JailMode::Unjailed).skip_scan();
    let good = Snippet::rust(reward_using("1.0"));
    match c.compile(&good, &cartpole::DESCRIPTOR) {
        Err(RewardError::Jail { detail }) => assert!(detail.contains("jail"), "{detail}"),
        other => panic!("skip_scan without the jail must be refused: {other:?}"),
    }
}

#[test]
fn the_jailed_compiler_still_compiles_good_rewards_in_both_languages() {
    if !jail_expected() {
        return;
    }
    let good = "fn compute_reward(t: &Transition, c: &mut Components) -> f32 {\n    c.add(\"upright\", 1.0 - t.pole_angle().abs());\n    c.get(\"upright\")\n}\n";
    let r = scanned().compile(&Snippet::rust(good), &cartpole::DESCRIPTOR).expect("jailed rustc compiles");
    assert!(r.wasm.starts_with(b"\0asm"));
    let good_as = "function compute_reward(t: Transition, c: Components): f32 {\n  c.add(\"upright\", 1.0 - Mathf.abs(t.pole_angle()));\n  return c.get(\"upright\");\n}\n";
    let r = scanned().compile(&Snippet::assemblyscript(good_as), &cartpole::DESCRIPTOR).expect("jailed asc compiles");
    assert!(r.wasm.starts_with(b"\0asm"));
}

#[test]
fn compile_errors_do_not_show_host_paths() {
    if !jail_expected() {
        return;
    }
    let bad_as = "function compute_reward(t: Transition, c: Components): f32 {\n  return nope;\n}\n";
    let e = scanned().compile(&Snippet::assemblyscript(bad_as), &cartpole::DESCRIPTOR).unwrap_err();
    let seen = visible(&e);
    let tc = toolchain::asc().unwrap();
    let root = std::fs::canonicalize(tc.package_root()).unwrap();
    assert!(!seen.contains(&*root.to_string_lossy()), "host path in: {seen}");
    assert!(!seen.contains(&*std::env::temp_dir().to_string_lossy()), "scratch path in: {seen}");
    let bad_rs = reward_using("nope");
    let e = scanned().compile(&Snippet::rust(bad_rs), &cartpole::DESCRIPTOR).unwrap_err();
    let seen = visible(&e);
    assert!(!seen.contains(&*std::env::temp_dir().to_string_lossy()), "scratch path in: {seen}");
}

/// Runs a node script inside exactly the jail the AssemblyScript compiler gets, and returns
/// (exit success, stdout).
fn in_the_asc_jail(script: &str, setup: impl FnOnce(&mut Command)) -> (bool, String) {
    let tc = toolchain::asc().expect("the AssemblyScript compiler (node) is installed").for_jail().unwrap();
    let scratch = tempfile::Builder::new().prefix("dycot-jail-scratch-").tempdir().unwrap();
    let policy = tc.jail_policy(scratch.path());
    let mut cmd = Command::new(&tc.node);
    cmd.arg("-e")
        .arg(script)
        .current_dir(scratch.path())
        .env_clear()
        .env("OPENSSL_CONF", "/dev/null")
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    setup(&mut cmd);
    jail::confine(&mut cmd, &policy, JailMode::Required).expect("jail set up");
    let out = cmd.output().expect("node starts in the jail");
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(!stdout.contains(SECRET) && !stderr.contains(SECRET), "the secret leaked: {stdout} {stderr}");
    (out.status.success(), format!("{stdout}{stderr}"))
}

/// A node script that tries `what` and prints `DENIED <code>` or `ALLOWED`.
fn attempt(what: &str) -> String {
    format!("try {{ {what}; console.log('ALLOWED'); }} catch (e) {{ console.log('DENIED ' + (e.code || e.message)); }}")
}

#[test]
fn code_inside_the_jail_cannot_read_host_files() {
    if !jail_expected() {
        return;
    }
    let s = secrets();
    let environ = format!("/proc/{}/environ", std::process::id());
    let home = std::env::var("HOME").unwrap_or_else(|_| "/root".into());
    let targets = [s.txt.display().to_string(), environ, "/etc/passwd".into(), "/proc/self/environ".into(), home];
    for t in targets {
        let read = if t.starts_with('/') && Path::new(&t).is_dir() {
            format!("require('fs').readdirSync({t:?})")
        } else {
            format!("process.stdout.write(require('fs').readFileSync({t:?}, 'utf8'))")
        };
        let (_, out) = in_the_asc_jail(&attempt(&read), |_| {});
        assert!(out.contains("DENIED"), "{t}: {out}");
    }
}

#[test]
fn code_inside_the_jail_writes_only_its_scratch_directory() {
    if !jail_expected() {
        return;
    }
    let outside = tempfile::Builder::new().prefix("dycot-jail-outside-").tempdir().unwrap();
    std::fs::set_permissions(outside.path(), std::os::unix::fs::PermissionsExt::from_mode(0o777)).unwrap();
    let target = outside.path().join("planted");
    let (_, out) = in_the_asc_jail(
        &attempt(&format!("require('fs').writeFileSync({:?}, 'x')", target.display().to_string())),
        |_| {},
    );
    assert!(out.contains("DENIED"), "{out}");
    assert!(!target.exists());
    let (_, out) = in_the_asc_jail(&attempt("require('fs').writeFileSync('inside.txt', 'x')"), |_| {});
    assert!(out.contains("ALLOWED"), "the scratch directory must stay writable: {out}");
}

#[test]
fn code_inside_the_jail_has_no_network() {
    if !jail_expected() {
        return;
    }
    let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    listener.set_nonblocking(true).unwrap();
    let port = listener.local_addr().unwrap().port();
    let script = format!(
        "const s = require('net').connect({port}, '127.0.0.1');
         s.on('connect', () => {{ console.log('ALLOWED'); process.exit(0); }});
         s.on('error', (e) => {{ console.log('DENIED ' + e.code); process.exit(0); }});
         setTimeout(() => {{ console.log('DENIED timeout'); process.exit(0); }}, 3000);"
    );
    let (_, out) = in_the_asc_jail(&script, |_| {});
    assert!(out.contains("DENIED"), "{out}");
    assert!(listener.accept().is_err(), "the jailed process reached the host's listener");
    let (_, out) = in_the_asc_jail(
        "const s = require('net').createServer(); s.on('error', (e) => { console.log('DENIED ' + e.code); process.exit(0); });
         s.listen(0, '127.0.0.1', () => { console.log('ALLOWED'); process.exit(0); });",
        |_| {},
    );
    assert!(out.contains("DENIED") || jail::status().drops_to_nobody, "{out}");
}

#[test]
fn code_inside_the_jail_is_unprivileged_and_cannot_signal_the_host() {
    if !jail_expected() {
        return;
    }
    let (_, out) = in_the_asc_jail(
        &format!(
            "console.log('uid=' + process.getuid() + ' gid=' + process.getgid() + ' groups=' + process.getgroups().join(',')); {}",
            attempt(&format!("process.kill({}, 0)", std::process::id()))
        ),
        |_| {},
    );
    if jail::status().drops_to_nobody {
        assert!(
            out.contains(&format!("uid={} gid={} groups=\n", jail::JAIL_ID, jail::JAIL_ID))
                || out.contains(&format!("uid={} gid={} groups=", jail::JAIL_ID, jail::JAIL_ID)),
            "{out}"
        );
    }
    assert!(out.contains("DENIED"), "the jailed process could signal the host: {out}");
}

#[test]
fn inherited_descriptors_are_closed() {
    if !jail_expected() {
        return;
    }
    // An fd of the host without O_CLOEXEC, pointing at the secret.
    let s = secrets();
    let path = std::ffi::CString::new(s.txt.display().to_string()).unwrap();
    // SAFETY: a valid path; the descriptor is closed below.
    let opened = unsafe { libc::open(path.as_ptr(), libc::O_RDONLY) };
    assert!(opened > 2);
    // A number far above what node opens for itself, so EBADF is the only possible answer.
    // SAFETY: duplicating our own descriptor onto a free number.
    let fd = unsafe { libc::dup2(opened, 917) };
    assert_eq!(fd, 917);
    // SAFETY: our own descriptor.
    unsafe { libc::close(opened) };
    let (_, out) =
        in_the_asc_jail(&attempt(&format!("process.stdout.write(require('fs').readFileSync({fd}, 'utf8'))")), |_| {});
    // SAFETY: our own descriptor.
    unsafe { libc::close(fd) };
    assert!(out.contains("DENIED"), "{out}");
}

#[test]
fn the_jail_reports_what_it_enforces() {
    let st = jail::status();
    if st.available {
        assert!(st.landlock_abi >= 1);
        assert!(st.enforces.iter().any(|e| e.contains("Landlock")), "{:?}", st.enforces);
        assert!(st.enforces.iter().any(|e| e.contains("network") || e.contains("TCP")), "{:?}", st.enforces);
    } else {
        assert!(!st.missing.is_empty());
        assert!(st.unavailable_reason().contains("--unjailed"));
    }
    let mut out = std::io::sink();
    writeln!(out, "{st:?}").unwrap();
}
