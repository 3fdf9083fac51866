//! `dycot serve`'s compile slots belong to the compiles: clients that send a slow snippet and
//! disconnect never get more compilers running than `compile_workers`, every such request is
//! still logged, a connection that ends in an error is logged, and the bearer scheme is matched
//! in any case.

use std::io::{BufRead, Read, Write};
use std::net::TcpStream;
use std::time::{Duration, Instant};

/// A snippet whose compile takes seconds: many constants that each run rustc's const
/// evaluator into its step limit.
fn slow_snippet(tag: usize) -> String {
    let mut s = String::new();
    for i in 0..24 {
        s.push_str(&format!(
            "const C{i}: u64 = {{ let mut i = 0u64; let mut x = {tag}u64; while i < 4_000_000_000 {{ x = x.wrapping_mul(31).wrapping_add(i); i += 1; }} x }};\n"
        ));
    }
    s.push_str("fn compute_reward(t: &Transition, c: &mut Components) -> f32 { (C0 % 7) as f32 + t.pole_angle() }\n");
    s
}

struct Serve {
    child: std::process::Child,
    addr: String,
    log: std::sync::Arc<std::sync::Mutex<String>>,
}

impl Drop for Serve {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn serve(config: &str) -> (Serve, tempfile::TempDir) {
    let dir = tempfile::tempdir().unwrap();
    // The server is killed at the end, so what it keeps in its temp dir goes here (open to the
    // jail's user, whose compiles make their scratch directories beneath it).
    std::fs::set_permissions(dir.path(), std::os::unix::fs::PermissionsExt::from_mode(0o755)).unwrap();
    let cfg = dir.path().join("serve.toml");
    std::fs::write(&cfg, config).unwrap();
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_dycot"))
        .args(["serve", "--listen", "127.0.0.1:0", "--config", cfg.to_str().unwrap()])
        .env("DYCOT_SERVE_TOKEN", "local-token")
        .env("DYCOT_CACHE_DIR", dir.path())
        .env("TMPDIR", dir.path())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let mut out = std::io::BufReader::new(child.stdout.take().unwrap());
    let mut line = String::new();
    out.read_line(&mut line).unwrap();
    let addr = line.trim().strip_prefix("listening on http://").unwrap_or_else(|| panic!("{line:?}")).to_string();
    std::thread::spawn(move || std::io::copy(&mut out, &mut std::io::sink()));
    let log = std::sync::Arc::new(std::sync::Mutex::new(String::new()));
    let mut err = std::io::BufReader::new(child.stderr.take().unwrap());
    let sink = log.clone();
    std::thread::spawn(move || {
        let mut l = String::new();
        while err.read_line(&mut l).unwrap_or(0) > 0 {
            sink.lock().unwrap().push_str(&l);
            l.clear();
        }
    });
    (Serve { child, addr, log }, dir)
}

/// Sends one request and returns the raw answer (status line first).
fn request(addr: &str, method: &str, path: &str, auth: &str, body: &str) -> String {
    let mut c = TcpStream::connect(addr).unwrap();
    c.set_read_timeout(Some(Duration::from_secs(120))).unwrap();
    write!(
        c,
        "{method} {path} HTTP/1.1\r\nHost: x\r\nAuthorization: {auth}\r\nContent-Type: application/json\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{body}",
        body.len()
    )
    .unwrap();
    let mut s = String::new();
    let _ = c.read_to_string(&mut s);
    s
}

/// Jailed compilers the server runs now: its child processes named `rustc`.
fn compilers_of(pid: u32) -> usize {
    let mut n = 0;
    for e in std::fs::read_dir("/proc").unwrap().flatten() {
        let Ok(stat) = std::fs::read_to_string(e.path().join("stat")) else { continue };
        let Some((head, tail)) = stat.rsplit_once(") ") else { continue };
        let comm = head.split_once(" (").map_or("", |(_, c)| c);
        let ppid: u32 = tail.split_whitespace().nth(1).and_then(|p| p.parse().ok()).unwrap_or(0);
        if ppid == pid && comm == "rustc" {
            n += 1;
        }
    }
    n
}

#[test]
fn disconnected_compiles_never_run_more_compilers_than_the_pool_and_are_all_logged() {
    let (s, _dir) = serve("compile_workers = 2\n");
    // Five clients send a slow snippet each and hang up at once.
    for tag in 0..5 {
        let body = serde_json::json!({"env": "cartpole", "code": slow_snippet(tag)}).to_string();
        let mut c = TcpStream::connect(&s.addr).unwrap();
        write!(
            c,
            "POST /v1/rewards HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer local-token\r\nContent-Type: application/json\r\nContent-Length: {}\r\n\r\n{body}",
            body.len()
        )
        .unwrap();
        std::thread::sleep(Duration::from_millis(150));
        drop(c);
    }
    // While they compile, count the compilers, several times a second.
    let start = Instant::now();
    let mut most = 0;
    let mut seen_any = false;
    while start.elapsed() < Duration::from_secs(8) {
        let n = compilers_of(s.child.id());
        seen_any |= n > 0;
        most = most.max(n);
        std::thread::sleep(Duration::from_millis(50));
    }
    assert!(seen_any, "the slow compiles ran (the count can see them)");
    assert!(most <= 2, "{most} compilers at once with compile_workers = 2");
    // Every request was logged, also those whose client had gone.
    let deadline = Instant::now() + Duration::from_secs(5);
    loop {
        let log = s.log.lock().unwrap().clone();
        let logged = log.matches("/v1/rewards").count();
        if logged >= 5 {
            assert!(log.contains("client disconnected") || log.contains("429"), "{log}");
            for line in log.lines().filter(|l| l.contains("client disconnected")) {
                assert!(line.contains("tenant=local"), "the line names the tenant: {line}");
            }
            break;
        }
        assert!(Instant::now() < deadline, "only {logged} of 5 requests logged:\n{log}");
        std::thread::sleep(Duration::from_millis(100));
    }
}

#[test]
fn the_bearer_scheme_is_case_insensitive() {
    let (s, _dir) = serve("");
    for scheme in ["Bearer", "bearer", "BEARER", "bEaReR"] {
        let answer = request(&s.addr, "GET", "/v1/envs", &format!("{scheme} local-token"), "");
        assert!(answer.starts_with("HTTP/1.1 200"), "{scheme}: {answer}");
    }
    for bad in ["Basic local-token", "Bearerlocal-token", "Bearer", "Bearer wrong-token"] {
        let answer = request(&s.addr, "GET", "/v1/envs", bad, "");
        assert!(answer.starts_with("HTTP/1.1 401"), "{bad}: {answer}");
    }
}

/// A client that stalls inside its headers is cut at the header timeout, and the log says so,
/// with the client's address.
#[test]
fn a_connection_cut_for_stalling_is_logged() {
    let (s, _dir) = serve("header_timeout_s = 0.5\n");
    let mut c = TcpStream::connect(&s.addr).unwrap();
    let local = c.local_addr().unwrap().to_string();
    c.write_all(b"GET /v1/envs HTTP/1.1\r\nHost: x\r\n").unwrap();
    c.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    let mut rest = Vec::new();
    let _ = c.read_to_end(&mut rest);
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        let log = s.log.lock().unwrap().clone();
        if log.contains("connection ended with an error") && log.contains(&local) {
            break;
        }
        assert!(Instant::now() < deadline, "no line for the stalled connection {local}:\n{log}");
        std::thread::sleep(Duration::from_millis(50));
    }
}
