//! `deploy/Dockerfile` builds and serves for real: the image is built with Podman from the
//! repository's Dockerfile (its `prebuilt` stage, with the `dycot` this test run built), started
//! with the port published on loopback, and a reward is created and evaluated through it.
//!
//! Needs Podman (`bash scripts/bootstrap.sh --tests` installs it with runc and debootstrap).
//! Without a registry, the Debian base image is made once with debootstrap and kept in the
//! local image store. Outside CI a machine without Podman skips the test, saying why; in CI
//! (`CI` set) it fails.

use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

const BASE: &str = "docker.io/library/debian:bookworm-slim";

fn podman(conf: &Path, args: &[&str]) -> Output {
    Command::new("podman").args(args).env("CONTAINERS_CONF", conf).stdin(Stdio::null()).output().unwrap()
}

fn ok(what: &str, out: Output) -> String {
    assert!(
        out.status.success(),
        "{what} failed:\n{}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// A containers.conf for this machine: runc where installed (crun refuses hybrid cgroups),
/// ulimits no higher than this process may raise, a file event log.
fn containers_conf(dir: &Path) -> PathBuf {
    let mut nofile = libc::rlimit { rlim_cur: 0, rlim_max: 0 };
    let mut nproc = libc::rlimit { rlim_cur: 0, rlim_max: 0 };
    // SAFETY: valid out-pointers.
    unsafe {
        libc::getrlimit(libc::RLIMIT_NOFILE, &mut nofile);
        libc::getrlimit(libc::RLIMIT_NPROC, &mut nproc);
    }
    let nofile = nofile.rlim_max.min(1 << 20);
    let nproc = nproc.rlim_max.min(32768);
    let runtime = if Path::new("/usr/bin/runc").exists() || Path::new("/usr/sbin/runc").exists() {
        "runtime = \"runc\"\n"
    } else {
        ""
    };
    let p = dir.join("containers.conf");
    std::fs::write(
        &p,
        format!(
            "[containers]\ndefault_ulimits = [\"nofile={nofile}:{nofile}\", \"nproc={nproc}:{nproc}\"]\n[engine]\n{runtime}cgroup_manager = \"cgroupfs\"\nevents_logger = \"file\"\n"
        ),
    )
    .unwrap();
    p
}

/// Makes sure the Debian base image is in the local store: pulled where a registry answers,
/// else built once with debootstrap from Debian's archive.
fn ensure_base(conf: &Path, work: &Path) {
    if podman(conf, &["image", "exists", BASE]).status.success() {
        return;
    }
    if podman(conf, &["pull", "--quiet", BASE]).status.success() {
        return;
    }
    let rootfs = work.join("rootfs");
    ok(
        "debootstrap",
        Command::new("debootstrap")
            .args(["--variant=minbase", "bookworm"])
            .arg(&rootfs)
            .arg("http://deb.debian.org/debian")
            .output()
            .unwrap(),
    );
    let tar = work.join("rootfs.tar");
    ok("tar", Command::new("tar").arg("-C").arg(&rootfs).arg("-cf").arg(&tar).arg(".").output().unwrap());
    ok("podman import", podman(conf, &["import", tar.to_str().unwrap(), BASE]));
}

/// Removes the test's container and image, also when the test fails.
struct Cleanup {
    conf: PathBuf,
    container: String,
    image: String,
}

impl Drop for Cleanup {
    fn drop(&mut self) {
        let _ = podman(&self.conf, &["rm", "-f", &self.container]);
        let _ = podman(&self.conf, &["rmi", "-f", &self.image]);
    }
}

fn copy_tree(from: &Path, to: &Path, skip: &[&str]) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap().flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        if skip.contains(&name.as_str()) {
            continue;
        }
        let t = to.join(&name);
        if e.file_type().unwrap().is_dir() {
            copy_tree(&e.path(), &t, skip);
        } else if e.file_type().unwrap().is_file() {
            std::fs::copy(e.path(), &t).unwrap();
        }
    }
}

fn http(port: u16, method: &str, path: &str, body: Option<&str>) -> (u16, String) {
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
    rt.block_on(async {
        let mut req = reqwest::Client::new()
            .request(method.parse().unwrap(), format!("http://127.0.0.1:{port}{path}"))
            .bearer_auth("container-token");
        if let Some(b) = body {
            req = req.header("content-type", "application/json").body(b.to_string());
        }
        match req.send().await {
            Ok(r) => (r.status().as_u16(), r.text().await.unwrap_or_default()),
            Err(e) => (0, e.to_string()),
        }
    })
}

#[test]
fn the_deploy_image_builds_starts_and_serves_a_reward() {
    let has_podman = Command::new("podman").arg("--version").output().is_ok_and(|o| o.status.success());
    if !has_podman {
        assert!(std::env::var_os("CI").is_none(), "podman is missing in CI: run `bash scripts/bootstrap.sh --tests`");
        eprintln!("skipped: no podman on this machine (bash scripts/bootstrap.sh --tests installs it)");
        return;
    }
    let work = tempfile::tempdir().unwrap();
    let conf = containers_conf(work.path());
    ensure_base(&conf, work.path());

    // The build context: the Dockerfile, the guest SDK (with the AssemblyScript compiler the
    // bootstrap installed) and this run's dycot, without debug info.
    let repo = Path::new(env!("CARGO_MANIFEST_DIR"));
    let ctx = work.path().join("context");
    copy_tree(&repo.join("guest-sdk"), &ctx.join("guest-sdk"), &[]);
    std::fs::copy(repo.join("deploy/Dockerfile"), ctx.join("Dockerfile")).unwrap();
    ok(
        "objcopy",
        Command::new("objcopy")
            .arg("--strip-debug")
            .arg(env!("CARGO_BIN_EXE_dycot"))
            .arg(ctx.join("dycot"))
            .output()
            .unwrap(),
    );
    let tag = format!("localhost/dycot-serve-test:{}", std::process::id());
    let name = format!("dycot-serve-test-{}", std::process::id());
    let _cleanup = Cleanup { conf: conf.clone(), container: name.clone(), image: tag.clone() };
    let started = Instant::now();
    ok(
        "podman build",
        podman(
            &conf,
            &[
                "build",
                "--pull=never",
                "--target",
                "prebuilt",
                "--build-arg",
                "DYCOT_BIN=dycot",
                "-t",
                &tag,
                ctx.to_str().unwrap(),
            ],
        ),
    );
    eprintln!("image built in {:.0} s", started.elapsed().as_secs_f64());

    let etc = work.path().join("etc");
    std::fs::create_dir_all(&etc).unwrap();
    std::fs::write(
        etc.join("tenants.toml"),
        format!(
            "[[tenant]]\nname = \"lab\"\ntoken_sha256 = \"{}\"\n",
            dycot_serve::tenants::hash_token("container-token")
        ),
    )
    .unwrap();
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    ok(
        "podman run",
        podman(
            &conf,
            &[
                "run",
                "-d",
                "--name",
                &name,
                "-p",
                &format!("127.0.0.1:{port}:8080"),
                "-v",
                &format!("{}:/etc/dycot:ro", etc.display()),
                &tag,
            ],
        ),
    );
    let deadline = Instant::now() + Duration::from_secs(60);
    while http(port, "GET", "/v1/health", None).0 != 200 {
        assert!(
            Instant::now() < deadline,
            "the container never answered: {}",
            ok("logs", podman(&conf, &["logs", &name]))
        );
        std::thread::sleep(Duration::from_millis(500));
    }
    let code = "fn compute_reward(t: &Transition, c: &mut Components) -> f32 { c.add(\"upright\", 1.0 - t.pole_angle().abs()); c.get(\"upright\") }";
    let body = serde_json::json!({"env": "cartpole", "code": code}).to_string();
    let (st, created) = http(port, "POST", "/v1/rewards", Some(&body));
    assert_eq!(st, 201, "{created}\n{}", ok("logs", podman(&conf, &["logs", &name])));
    let id = serde_json::from_str::<serde_json::Value>(&created).unwrap()["id"].as_str().unwrap().to_string();
    let t = r#"{"transitions": [{"obs": [0,0,0.1,0], "action": [1], "next_obs": [0,0,0.05,0]}]}"#;
    let (st, out) = http(port, "POST", &format!("/v1/rewards/{id}/evaluate"), Some(t));
    assert_eq!(st, 200, "{out}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert!((v["rewards"][0].as_f64().unwrap() - 0.95).abs() < 1e-6, "{out}");
    // The jail inside the container: what doctor finds there.
    let doctor = ok("doctor", podman(&conf, &["exec", &name, "dycot", "doctor", "--for", "serve"]));
    assert!(doctor.contains("ready for dycot serve"), "{doctor}");
    eprintln!("{doctor}");
    // Logs are JSON lines, one per request.
    let logs = podman(&conf, &["logs", &name]);
    let text = String::from_utf8_lossy(&logs.stderr).into_owned() + &String::from_utf8_lossy(&logs.stdout);
    assert!(text.lines().any(|l| l.starts_with('{') && l.contains("\"route\":\"/v1/rewards\"")), "{text}");
}
