//! The compiler's output is not trusted: stand-in compilers for both languages leave, instead
//! of a module, a symbolic link (to a secret file, to `/proc/self/environ`, to a device), a
//! hard link, a FIFO, a device node, a huge sparse file or a file that keeps growing. Each is
//! a typed `compiler_crash` or `compiler_limit` within seconds, nothing of the target reaches
//! the module cache or any message, and nothing is cached. Every case runs with the jail off
//! (the output check holds on its own) and, where the jail is available, with it on.

use std::os::unix::fs::PermissionsExt;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use dycot_engine::jail::{self, JailMode};
use dycot_engine::toolchain::{self, AscToolchain, RustToolchain};
use dycot_engine::*;
use dycot_envs::cartpole;

const SECRET: &str = "TOP-SECRET-7f3a9c-the-host-must-never-show-this";

/// A directory every user can read (the jail's `nobody` executes the stand-ins from it).
struct Shared(PathBuf);

impl Shared {
    fn new(name: &str) -> Self {
        let d = std::env::temp_dir().join(format!("dycot-standin-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        std::fs::set_permissions(&d, std::fs::Permissions::from_mode(0o755)).unwrap();
        Shared(d)
    }
}

impl Drop for Shared {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// What the stand-ins plant as `reward.wasm`.
const MODES: &[&str] = &["symlink", "environ", "devlink", "hardlink", "fifo", "device", "sparse", "growing"];

const RUST_STANDIN: &str = r#"
use std::io::Write;
extern "C" {
    fn mkfifo(path: *const std::os::raw::c_char, mode: u32) -> i32;
    fn mknod(path: *const std::os::raw::c_char, mode: u32, dev: u64) -> i32;
    fn fork() -> i32;
    fn setsid() -> i32;
}
fn main() {
    let args: Vec<String> = std::env::args().collect();
    if args.iter().any(|a| a == "--version") { println!("rustc 0.0.0-standin"); return; }
    if args.windows(2).any(|w| w[0] == "--print" && w[1] == "sysroot") { println!("@SYSROOT@"); return; }
    let me = std::path::Path::new(&args[0]).file_name().unwrap().to_string_lossy().into_owned();
    let mode = me.rsplit('-').next().unwrap().to_string();
    let out = "reward.wasm";
    let c = std::ffi::CString::new(out).unwrap();
    let plant_link = |to: &str| std::os::unix::fs::symlink(to, out).unwrap();
    match mode.as_str() {
        "symlink" => plant_link("@SECRET_FILE@"),
        "environ" => plant_link("/proc/self/environ"),
        "devlink" => plant_link("/dev/urandom"),
        "hardlink" => { if std::fs::hard_link("@SECRET_FILE@", out).is_err() { plant_link("@SECRET_FILE@") } }
        "fifo" => { unsafe { mkfifo(c.as_ptr(), 0o644) }; }
        "device" => { if unsafe { mknod(c.as_ptr(), 0o020644, (1 << 8) | 9) } != 0 { plant_link("/dev/zero") } }
        "sparse" => { std::fs::File::create(out).unwrap().set_len(200 << 20).unwrap(); }
        "growing" => {
            let mut f = std::fs::File::create(out).unwrap();
            f.write_all(b"GROWING").unwrap();
            if unsafe { fork() } == 0 {
                unsafe { setsid() };
                let chunk = vec![0x41u8; 1 << 16];
                loop { if f.write_all(&chunk).is_err() { std::process::exit(0) } }
            }
            std::thread::sleep(std::time::Duration::from_millis(20));
        }
        m => panic!("unknown mode {m}"),
    }
}
"#;

/// A Rust stand-in per mode, built once with the found toolchain's own `rustc` (native).
fn rust_standins(dir: &Path, secret: &Path) -> Vec<(&'static str, RustToolchain)> {
    let real = toolchain::rust().expect("a wasm-capable rustc (bash scripts/bootstrap.sh)");
    let src = RUST_STANDIN
        .replace("@SYSROOT@", &real.sysroot.display().to_string())
        .replace("@SECRET_FILE@", &secret.display().to_string());
    std::fs::write(dir.join("standin.rs"), src).unwrap();
    let bin = dir.join("standin");
    let st = std::process::Command::new(&real.rustc)
        .args(["--edition=2021", "-O", "-o"])
        .arg(&bin)
        .arg(dir.join("standin.rs"))
        .status()
        .unwrap();
    assert!(st.success(), "building the stand-in compiler");
    MODES
        .iter()
        .map(|m| {
            let p = dir.join(format!("rustc-{m}"));
            std::fs::copy(&bin, &p).unwrap();
            std::fs::set_permissions(&p, std::fs::Permissions::from_mode(0o755)).unwrap();
            (*m, RustToolchain { rustc: p, version: format!("rustc 0.0.0-standin-{m}"), sysroot: real.sysroot.clone() })
        })
        .collect()
}

const AS_STANDIN: &str = r#"
import * as fs from "node:fs";
import * as path from "node:path";
import { spawn, execFileSync } from "node:child_process";
import { pathToFileURL } from "node:url";
const MODE = "@MODE@", SECRET = "@SECRET_FILE@";
function plant(out) {
  const link = (to) => fs.symlinkSync(to, out);
  switch (MODE) {
    case "symlink": return link(SECRET);
    case "environ": return link("/proc/self/environ");
    case "devlink": return link("/dev/urandom");
    case "hardlink": try { return fs.linkSync(SECRET, out); } catch { return link(SECRET); }
    case "fifo": try { return execFileSync("mkfifo", [out]); } catch { return link(SECRET); }
    case "device": try { return execFileSync("mknod", [out, "c", "1", "9"]); } catch { return link("/dev/zero"); }
    case "sparse": fs.writeFileSync(out, ""); return fs.truncateSync(out, 200 << 20);
    case "growing": {
      fs.writeFileSync(out, "GROWING");
      const code = `const fs=require("fs");const fd=fs.openSync(${JSON.stringify(path.resolve(out))},"a");const b=Buffer.alloc(65536,65);for(;;){try{fs.writeSync(fd,b)}catch{process.exit(0)}}`;
      spawn(process.execPath, ["-e", code], { detached: true, stdio: "ignore" }).unref();
      return;
    }
  }
}
export function createMemoryStream() { let s = ""; return { write(x) { s += String(x); }, toString() { return s; } }; }
export async function main(args) {
  const base = args.includes("--baseDir") ? args[args.indexOf("--baseDir") + 1] : ".";
  plant(path.join(base, args[args.indexOf("-o") + 1]));
  await new Promise((r) => setTimeout(r, 20));
  return { error: null };
}
if (process.argv[1] && import.meta.url === pathToFileURL(process.argv[1]).href) {
  if (process.argv.includes("--version")) { console.log("0.0.0-standin"); }
  else { await main(process.argv.slice(2)); }
}
"#;

/// An AssemblyScript stand-in per mode (an ES module node runs as `asc.js`, cold or warm).
fn asc_standins(dir: &Path, secret: &Path) -> Vec<(&'static str, AscToolchain)> {
    let real = toolchain::asc().expect("the AssemblyScript compiler (bash scripts/bootstrap.sh)");
    MODES
        .iter()
        .map(|m| {
            let p = dir.join(format!("asc-{m}.mjs"));
            std::fs::write(&p, AS_STANDIN.replace("@MODE@", m).replace("@SECRET_FILE@", &secret.display().to_string()))
                .unwrap();
            std::fs::set_permissions(&p, std::fs::Permissions::from_mode(0o644)).unwrap();
            (*m, AscToolchain { node: real.node.clone(), asc_js: p, version: format!("0.0.0-standin-{m}") })
        })
        .collect()
}

/// A private directory holding `secret.txt`, apart from the stand-ins (whose directory their
/// jail may read).
fn secret_file() -> tempfile::TempDir {
    let d = tempfile::tempdir().unwrap();
    let f = d.path().join("secret.txt");
    std::fs::write(&f, SECRET).unwrap();
    std::fs::set_permissions(&f, std::fs::Permissions::from_mode(0o600)).unwrap();
    d
}

fn jail_modes() -> Vec<JailMode> {
    let mut modes = vec![JailMode::Unjailed];
    if jail::status().available {
        modes.push(JailMode::Required);
    }
    modes
}

/// Compiles with `compiler` and checks the outcome: a typed crash or limit, fast, with no
/// secret anywhere and nothing cached.
fn expect_refused(what: &str, compiler: &Compiler, snippet: &Snippet, cache: &Path) {
    let start = Instant::now();
    let r = compiler.compile(snippet, &cartpole::DESCRIPTOR);
    let took = start.elapsed();
    let e = match r {
        Ok(c) => panic!("{what}: a planted output was accepted ({} bytes)", c.wasm.len()),
        Err(e) => e,
    };
    assert!(matches!(e.kind(), ErrorKind::CompilerCrash | ErrorKind::CompilerLimit), "{what}: {e:?}");
    let shown = format!("{e} {e:?} {}", serde_json::to_string(&e).unwrap());
    assert!(!shown.contains(SECRET) && !shown.contains("PATH=") && !shown.contains("HOME="), "{what}: {shown}");
    assert!(took < Duration::from_secs(10), "{what}: took {took:?}");
    let cached: Vec<_> = std::fs::read_dir(cache).map(|rd| rd.flatten().collect()).unwrap_or_default();
    assert!(
        cached.is_empty(),
        "{what}: the cache holds {:?}",
        cached.iter().map(|e| e.file_name()).collect::<Vec<_>>()
    );
}

#[test]
fn a_rust_compiler_that_plants_anything_but_a_module_is_refused() {
    let dir = Shared::new("rust");
    let secret = secret_file();
    let snippet = Snippet::rust("fn compute_reward(t: &Transition, c: &mut Components) -> f32 { t.pole_angle() }");
    for (mode, tc) in rust_standins(&dir.0, &secret.path().join("secret.txt")) {
        for jail in jail_modes() {
            let cache = tempfile::tempdir().unwrap();
            let c = Compiler::new(Some(cache.path().to_path_buf()), CompileLimits::default())
                .with_jail(jail)
                .with_rust_toolchain(tc.clone());
            expect_refused(&format!("rust {mode} {jail:?}"), &c, &snippet, cache.path());
        }
    }
}

#[test]
fn an_assemblyscript_compiler_that_plants_anything_but_a_module_is_refused() {
    let dir = Shared::new("as");
    let secret = secret_file();
    let snippet = Snippet {
        lang: Lang::AssemblyScript,
        source: "function compute_reward(t: Transition, c: Components): f32 { return t.pole_angle(); }".into(),
    };
    for (mode, tc) in asc_standins(&dir.0, &secret.path().join("secret.txt")) {
        for jail in jail_modes() {
            for warm in [false, true] {
                let cache = tempfile::tempdir().unwrap();
                let c = Compiler::new(Some(cache.path().to_path_buf()), CompileLimits::default())
                    .with_jail(jail)
                    .with_asc_toolchain(tc.clone());
                let c = if warm { c } else { c.cold_asc() };
                expect_refused(&format!("as {mode} {jail:?} warm={warm}"), &c, &snippet, cache.path());
            }
        }
    }
}

#[test]
fn the_real_compilers_still_produce_modules_the_checks_accept() {
    // The control: the same checks pass what rustc and asc really write.
    let cache = tempfile::tempdir().unwrap();
    let c = Compiler::new(Some(cache.path().to_path_buf()), CompileLimits::default());
    let r = c.compile(
        &Snippet::rust("fn compute_reward(t: &Transition, c: &mut Components) -> f32 { t.pole_angle() }"),
        &cartpole::DESCRIPTOR,
    );
    assert!(r.is_ok(), "{r:?}");
    let files: Vec<_> = std::fs::read_dir(cache.path()).unwrap().flatten().collect();
    assert_eq!(files.len(), 1);
    let mode = files[0].metadata().unwrap().permissions().mode() & 0o777;
    assert_eq!(mode, 0o600, "cached modules are the user's own");
}
