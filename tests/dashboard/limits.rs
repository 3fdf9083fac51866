//! The dashboard's bounds against a hostile client or run directory: the live summary folded
//! once and bounded, requests that read run files bounded in number and in bytes, one client
//! address unable to take every connection or event stream, requests (their bodies included)
//! timed, a client that does not read losing its stream, and the address it listens on
//! accepted as its host.

use std::io::Write as _;
use std::net::{IpAddr, Ipv4Addr, SocketAddr};
use std::path::Path;
use std::sync::Arc;
use std::time::{Duration, Instant};

use dycot::dashboard::server::{self, App, Limits};
use dycot::dashboard::view::{MAX_ITERATION_BYTES, MAX_LIVE_ITERATIONS};
use dycot::dashboard::Run;
use serde_json::Value;
use tokio::io::{AsyncReadExt, AsyncWriteExt};

use super::script::tmp;
use super::{get_json, runtime, start};

/// A dashboard of `dir` with `limits`, served in the background; its address.
async fn serve(dir: &Path, limits: Limits) -> SocketAddr {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let app = App::new(vec![Run { dir: dir.to_path_buf(), feedback: None }], None, addr).with_limits(limits);
    let app = Arc::new(app);
    app.poll_now();
    tokio::spawn(server::run(listener, app));
    addr
}

fn from(ip: [u8; 4]) -> reqwest::Client {
    reqwest::Client::builder().local_address(IpAddr::V4(Ipv4Addr::from(ip))).build().unwrap()
}

#[test]
fn the_live_summary_is_bounded_and_requests_reading_the_runs_are_limited() {
    let dir = tmp("live-bounds");
    let mut log = String::new();
    for k in 0..(MAX_LIVE_ITERATIONS + 100) {
        log.push_str(&format!("{{\"event\":\"iteration_start\",\"k\":{k},\"temperature\":0.5}}\n"));
    }
    std::fs::write(dir.join("events.jsonl"), log).unwrap();
    let rt = runtime();
    rt.block_on(async {
        let addr = serve(&dir, Limits::default()).await;
        let s = get_json(&reqwest::Client::new(), &format!("http://{addr}/state")).await;
        let live = &s["runs"][0]["live"];
        assert_eq!(live["iterations"].as_object().unwrap().len(), MAX_LIVE_ITERATIONS, "{}", live["left_out"]);
        assert_eq!(live["left_out"], 100);
        assert_eq!(s["runs"][0]["log"]["events"], MAX_LIVE_ITERATIONS + 100, "the history itself is whole");

        // No slot for a request that reads the runs: 503, the page and its stream still answer.
        let addr = serve(&dir, Limits { heavy: 0, ..Limits::default() }).await;
        let c = reqwest::Client::new();
        for path in ["/state", "/api/runs/0/iterations/0"] {
            assert_eq!(c.get(format!("http://{addr}{path}")).send().await.unwrap().status(), 503, "{path}");
        }
        assert_eq!(c.get(format!("http://{addr}/")).send().await.unwrap().status(), 200);
    });
}

#[test]
fn an_iteration_reads_at_most_its_byte_budget() {
    let dir = tmp("iteration-budget");
    std::fs::create_dir_all(dir.join("iter-00")).unwrap();
    std::fs::write(dir.join("config.toml"), "env = \"cartpole\"\n[search]\ncandidates = 3\n").unwrap();
    // Three records of 12 MiB: the third is over the budget and left out.
    let size = 12 << 20;
    assert!(3 * size > MAX_ITERATION_BYTES && 2 * size <= MAX_ITERATION_BYTES);
    for j in 0..3 {
        let mut f = std::fs::File::create(dir.join(format!("iter-00/cand-{j:02}.json"))).unwrap();
        f.write_all(&vec![b' '; size as usize]).unwrap();
    }
    let rt = runtime();
    rt.block_on(async {
        let addr = serve(&dir, Limits::default()).await;
        let it = get_json(&reqwest::Client::new(), &format!("http://{addr}/api/runs/0/iterations/0")).await;
        assert_eq!(it["left_out"], serde_json::json!(["iter-00/cand-02.json"]), "{it}");
        let errors = it["errors"].to_string();
        assert!(errors.contains("left out"), "{errors}");
    });
}

#[test]
fn one_address_cannot_take_every_connection_and_a_slow_body_times_out() {
    let dir = tmp("connections");
    std::fs::write(dir.join("events.jsonl"), "{\"event\":\"run_start\"}\n").unwrap();
    let rt = runtime();
    rt.block_on(async {
        let s = start(vec![Run { dir: dir.clone(), feedback: None }], "127.0.0.1:0", None).await;
        // Idle connections from one address, more than the server takes at all.
        let mut idle = Vec::new();
        for _ in 0..server::MAX_CONNECTIONS + 8 {
            idle.push(tokio::net::TcpStream::connect(s.addr).await.unwrap());
        }
        tokio::time::sleep(Duration::from_millis(300)).await;
        let r = from([127, 0, 0, 2]).get(format!("{}state", s.url)).send().await.expect("another address gets in");
        assert_eq!(r.status(), 200);
        drop(idle);
        s.stop();

        // A body that never comes: the request ends when its time is up.
        let addr = serve(&dir, Limits { request_timeout: Duration::from_millis(500), ..Limits::default() }).await;
        let mut c = tokio::net::TcpStream::connect(addr).await.unwrap();
        let head = format!(
            "POST /api/runs/0/feedback HTTP/1.1\r\nhost: {addr}\r\ncontent-type: application/json\r\ncontent-length: 60000\r\n\r\n{{"
        );
        c.write_all(head.as_bytes()).await.unwrap();
        let t = Instant::now();
        let mut got = vec![0u8; 4096];
        let n = tokio::time::timeout(Duration::from_secs(5), c.read(&mut got)).await.expect("an answer").unwrap();
        let answer = String::from_utf8_lossy(&got[..n]).to_string();
        assert!(answer.starts_with("HTTP/1.1 408"), "{answer}");
        assert!(t.elapsed() < Duration::from_secs(3));
    });
}

#[test]
fn event_streams_are_bounded_per_address_and_a_client_that_does_not_read_loses_its_own() {
    let dir = tmp("streams");
    let rt = runtime();
    rt.block_on(async {
        std::fs::write(dir.join("events.jsonl"), "{\"event\":\"run_start\"}\n").unwrap();
        let addr = serve(&dir, Limits::default()).await;
        let url = format!("http://{addr}/events");
        let mut open = Vec::new();
        for _ in 0..server::MAX_STREAMS_PER_IP {
            let r = from([127, 0, 0, 1]).get(&url).send().await.unwrap();
            assert_eq!(r.status(), 200);
            open.push(r);
        }
        assert_eq!(from([127, 0, 0, 1]).get(&url).send().await.unwrap().status(), 503);
        let r = from([127, 0, 0, 3]).get(&url).send().await.unwrap();
        assert_eq!(r.status(), 200, "another address still gets a stream");
        drop((open, r));

        // A long history and a client that opens its one stream and never reads it.
        let line = format!("{{\"event\":\"pad\",\"pad\":\"{}\"}}\n", "p".repeat(200 << 10));
        std::fs::write(dir.join("events.jsonl"), line.repeat(100)).unwrap();
        let limits = Limits { streams: 1, write_timeout: Duration::from_millis(300), ..Limits::default() };
        let addr = serve(&dir, limits).await;
        let app_polls = Instant::now();
        while app_polls.elapsed() < Duration::from_millis(1200) {
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
        let socket = tokio::net::TcpSocket::new_v4().unwrap();
        socket.set_recv_buffer_size(4096).unwrap();
        let mut stuck = socket.connect(addr).await.unwrap();
        stuck.write_all(format!("GET /events HTTP/1.1\r\nhost: {addr}\r\n\r\n").as_bytes()).await.unwrap();
        tokio::time::sleep(Duration::from_millis(300)).await;
        let c = reqwest::Client::new();
        let deadline = Instant::now() + Duration::from_secs(5);
        loop {
            let status = c.get(format!("http://{addr}/events?run=0")).send().await.unwrap().status();
            if status == 200 {
                break;
            }
            assert_eq!(status, 503);
            assert!(Instant::now() < deadline, "the stream of a client that does not read is never dropped");
            tokio::time::sleep(Duration::from_millis(200)).await;
        }
        drop(stuck);
    });
}

#[test]
fn the_address_listened_on_is_a_host_it_answers_and_a_fifo_is_no_episode() {
    let dir = tmp("listen-addr");
    std::fs::write(dir.join("events.jsonl"), "{\"event\":\"run_start\"}\n").unwrap();
    std::fs::create_dir_all(dir.join("best")).unwrap();
    let fifo = std::ffi::CString::new(dir.join("best/episode.gif").to_str().unwrap()).unwrap();
    // SAFETY: a valid C string.
    assert_eq!(unsafe { libc::mkfifo(fifo.as_ptr(), 0o644) }, 0);
    let rt = runtime();
    rt.block_on(async {
        let s = start(vec![Run { dir: dir.clone(), feedback: None }], "127.0.0.2:0", None).await;
        assert!(s.url.starts_with("http://127.0.0.2:"), "{}", s.url);
        let state: Value = get_json(&reqwest::Client::new(), &format!("{}state", s.url)).await;
        assert_eq!(state["runs"][0]["has_episode"], false);
        assert!(!server::CSP.contains("data:"), "the page uses no data: URLs");
        s.stop();
    });
}
