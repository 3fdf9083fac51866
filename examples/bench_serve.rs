//! Loopback load on `dycot serve`, printing JSON: transitions/s and p50/p99 latency for 1, 8
//! and 32 concurrent clients at batches of 1, 64 and 1024, JSON and binary bodies; a fault
//! mix (half the requests trap or are malformed) and its effect on the good requests; resident
//! memory over 100k requests; and, side by side in the same run, the minimal Python evaluator
//! of `examples/bench_serve_python.py` (standard-library HTTP server + `exec()`).
//!
//! `cargo run --release --example bench_serve` (the server runs in this process, so server
//! and load generator share the machine's cores; so do the Python server and its load).

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use dycot_serve::{ServeConfig, ServeOptions};
use serde_json::{json, Value};

const GOOD: &str = "fn compute_reward(t: &Transition, c: &mut Components) -> f32 {
    c.add(\"upright\", 1.0 - t.pole_angle().abs());
    c.add(\"centered\", -t.cart_position().abs());
    c.get(\"upright\") + 0.1 * c.get(\"centered\")
}
";

/// Traps on one magic cart position (the fault mix's trapping requests).
const MAGIC: &str = "fn compute_reward(t: &Transition, c: &mut Components) -> f32 {
    if t.cart_position() == 1.25 {
        panic!(\"magic\");
    }
    c.add(\"alive\", 1.0);
    1.0
}
";

const TOKEN: &str = "bench-token";

fn transitions(n: usize, seed: u64) -> Vec<Value> {
    let mut x = seed.wrapping_mul(0x9e3779b97f4a7c15) | 1;
    let mut r = || {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        ((x >> 40) as f64 / (1u64 << 24) as f64) * 0.4 - 0.2
    };
    (0..n)
        .map(|_| {
            json!({"obs": [r(), r(), r(), r()], "action": [1.0], "next_obs": [r(), r(), r(), r()], "quantities": [10.0, 5.0]})
        })
        .collect()
}

fn binary(ts: &[Value]) -> Vec<u8> {
    let d = dycot_envs::descriptor("cartpole").unwrap();
    let layout = dycot_engine::abi::Layout::of(d);
    let f = |v: &Value| -> Vec<f32> { v.as_array().unwrap().iter().map(|x| x.as_f64().unwrap() as f32).collect() };
    let mut words = vec![0f32; layout.stride() * ts.len()];
    for (i, t) in ts.iter().enumerate() {
        let rec = &mut words[i * layout.stride()..(i + 1) * layout.stride()];
        let flags = dycot_envs::TransitionFlags::default();
        layout.write_record(rec, 0, flags, &f(&t["obs"]), &f(&t["action"]), &f(&t["next_obs"]), &f(&t["quantities"]));
    }
    words.iter().flat_map(|w| w.to_le_bytes()).collect()
}

#[derive(Clone)]
struct Body {
    content_type: &'static str,
    bytes: Arc<Vec<u8>>,
    good: bool,
}

/// What `clients` concurrent clients get from `url` in `seconds`, cycling through `bodies`.
async fn load(url: &str, auth: bool, clients: usize, seconds: f64, bodies: Vec<Body>, n: usize) -> Value {
    let client = reqwest::Client::builder().pool_max_idle_per_host(64).build().unwrap();
    let stop = Arc::new(AtomicBool::new(false));
    let failed_good = Arc::new(AtomicU64::new(0));
    let mut tasks = Vec::new();
    for c in 0..clients {
        let (client, url, bodies, stop, failed_good) =
            (client.clone(), url.to_string(), bodies.clone(), stop.clone(), failed_good.clone());
        tasks.push(tokio::spawn(async move {
            let mut lat = Vec::new();
            let mut k = c;
            while !stop.load(Ordering::Relaxed) {
                let b = &bodies[k % bodies.len()];
                k += 1;
                let mut req = client.post(&url).header("content-type", b.content_type).body(b.bytes.as_ref().clone());
                if auth {
                    req = req.bearer_auth(TOKEN);
                }
                let t = Instant::now();
                let ok = match req.send().await {
                    Ok(r) => {
                        let st = r.status();
                        let _ = r.bytes().await;
                        st.is_success()
                    }
                    Err(_) => false,
                };
                if b.good {
                    lat.push(t.elapsed().as_secs_f64());
                    if !ok {
                        failed_good.fetch_add(1, Ordering::Relaxed);
                    }
                }
            }
            lat
        }));
    }
    tokio::time::sleep(Duration::from_secs_f64(seconds)).await;
    stop.store(true, Ordering::Relaxed);
    let mut lat: Vec<f64> = Vec::new();
    for t in tasks {
        lat.extend(t.await.unwrap());
    }
    lat.sort_by(f64::total_cmp);
    let q = |p: f64| lat.get(((lat.len() as f64 - 1.0) * p).round() as usize).copied().unwrap_or(f64::NAN) * 1e3;
    json!({
        "clients": clients, "batch": n, "good_requests": lat.len(),
        "transitions_per_second": (lat.len() * n) as f64 / seconds,
        "p50_ms": q(0.5), "p99_ms": q(0.99), "failed_good_requests": failed_good.load(Ordering::Relaxed),
    })
}

fn rss_kib() -> u64 {
    let s = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    s.lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.split_whitespace().next()?.parse().ok())
        .unwrap_or(0)
}

fn main() {
    let rt = tokio::runtime::Builder::new_multi_thread().enable_all().build().unwrap();
    let cfg = ServeConfig {
        max: dycot_serve::tenants::Quotas { requests_per_second: 1e9, burst: u32::MAX, ..Default::default() },
        ..ServeConfig::default()
    };
    let opts = ServeOptions { config: cfg, tenants: None, data_dir: None, local_token: Some(TOKEN.into()) };
    let (app, _) = dycot_serve::build(&opts).unwrap();
    let seconds: f64 = std::env::var("BENCH_SECONDS").ok().and_then(|s| s.parse().ok()).unwrap_or(1.5);
    let report = rt.block_on(async move {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let base = format!("http://{}", listener.local_addr().unwrap());
        tokio::spawn(dycot_serve::run(listener, app, std::future::pending()));
        let client = reqwest::Client::new();
        let mut ids = Vec::new();
        for code in [GOOD, MAGIC] {
            let r: Value = client
                .post(format!("{base}/v1/rewards"))
                .bearer_auth(TOKEN)
                .json(&json!({"env": "cartpole", "code": code}))
                .send()
                .await
                .unwrap()
                .json()
                .await
                .unwrap();
            ids.push(r["id"].as_str().expect("the bench rewards compile").to_string());
        }
        let eval = |id: &str| format!("{base}/v1/rewards/{id}/evaluate");
        let json_body = |ts: &[Value]| Body {
            content_type: "application/json",
            bytes: Arc::new(json!({"transitions": ts}).to_string().into_bytes()),
            good: true,
        };
        let mut grid = Vec::new();
        for n in [1, 64, 1024] {
            let ts = transitions(n, 7);
            for clients in [1, 8, 32] {
                let j = load(&eval(&ids[0]), true, clients, seconds, vec![json_body(&ts)], n).await;
                let b = Body { content_type: "application/octet-stream", bytes: Arc::new(binary(&ts)), good: true };
                let bin = load(&eval(&ids[0]), true, clients, seconds, vec![b], n).await;
                grid.push(json!({"body": "json", "result": j}));
                grid.push(json!({"body": "binary", "result": bin}));
            }
        }

        // The fault mix: 8 clients, batches of 64; half the requests trap or are malformed.
        let ts = transitions(64, 9);
        let clean = load(&eval(&ids[0]), true, 8, seconds, vec![json_body(&ts)], 64).await;
        let mut trap_ts = transitions(64, 10);
        trap_ts[40]["next_obs"][0] = json!(1.25);
        let trap = Body { good: false, ..json_body(&trap_ts) };
        let malformed =
            Body { content_type: "application/json", bytes: Arc::new(b"{\"transitions\": [".to_vec()), good: false };
        // The bodies alternate: good, trap (sent to the trapping reward), good, malformed.
        let mixed = fault_mix(&eval(&ids[0]), &eval(&ids[1]), json_body(&ts), trap, malformed, seconds).await;

        // Resident memory over 100k small binary requests.
        let one =
            Body { content_type: "application/octet-stream", bytes: Arc::new(binary(&transitions(1, 3))), good: true };
        let before = rss_kib();
        let client = reqwest::Client::new();
        let mut sent = 0u64;
        let started = Instant::now();
        let mut handles = Vec::new();
        for _ in 0..8 {
            let (client, url, body) = (client.clone(), eval(&ids[0]), one.clone());
            handles.push(tokio::spawn(async move {
                for _ in 0..12_500 {
                    let r = client
                        .post(&url)
                        .bearer_auth(TOKEN)
                        .header("content-type", body.content_type)
                        .body(body.bytes.as_ref().clone())
                        .send()
                        .await;
                    if let Ok(r) = r {
                        let _ = r.bytes().await;
                    }
                }
            }));
        }
        for h in handles {
            h.await.unwrap();
            sent += 12_500;
        }
        let after = rss_kib();

        // The Python evaluator, same transitions, same load.
        let python = python_side(seconds).await;
        let ours_binary_1024 = grid
            .iter()
            .filter(|g| g["body"] == "binary" && g["result"]["batch"] == 1024)
            .map(|g| g["result"]["transitions_per_second"].as_f64().unwrap())
            .fold(0.0, f64::max);
        let python_1024 =
            python.iter().map(|p| p["transitions_per_second"].as_f64().unwrap_or(0.0)).fold(0.0, f64::max);
        json!({
            "benchmark": "serve",
            "seconds_per_point": seconds,
            "grid": grid,
            "fault_mix": {"clean": clean, "mixed": mixed},
            "memory": {"requests": sent, "rss_kib_before": before, "rss_kib_after": after,
                       "growth_percent": 100.0 * (after as f64 - before as f64) / before as f64,
                       "seconds": started.elapsed().as_secs_f64()},
            "python_evaluator": python,
            "ratio_binary_1024_best_to_python_best": ours_binary_1024 / python_1024,
        })
    });
    println!("{}", serde_json::to_string_pretty(&report).unwrap());
}

/// 8 clients; each sends good, trapping, good, malformed in turn. Good latency is measured.
async fn fault_mix(good_url: &str, trap_url: &str, good: Body, trap: Body, malformed: Body, seconds: f64) -> Value {
    let client = reqwest::Client::new();
    let stop = Arc::new(AtomicBool::new(false));
    let failed = Arc::new(AtomicU64::new(0));
    let mut tasks = Vec::new();
    for _ in 0..8 {
        let plan = [
            (good_url.to_string(), good.clone()),
            (trap_url.to_string(), trap.clone()),
            (good_url.to_string(), good.clone()),
            (good_url.to_string(), malformed.clone()),
        ];
        let (client, stop, failed) = (client.clone(), stop.clone(), failed.clone());
        tasks.push(tokio::spawn(async move {
            let mut lat = Vec::new();
            let mut k = 0;
            while !stop.load(Ordering::Relaxed) {
                let (url, b) = &plan[k % 4];
                k += 1;
                let t = Instant::now();
                let r = client
                    .post(url)
                    .bearer_auth(TOKEN)
                    .header("content-type", b.content_type)
                    .body(b.bytes.as_ref().clone())
                    .send()
                    .await;
                let ok = match r {
                    Ok(r) => {
                        let s = r.status().is_success();
                        let _ = r.bytes().await;
                        s
                    }
                    Err(_) => false,
                };
                if b.good {
                    lat.push(t.elapsed().as_secs_f64());
                    if !ok {
                        failed.fetch_add(1, Ordering::Relaxed);
                    }
                }
            }
            lat
        }));
    }
    tokio::time::sleep(Duration::from_secs_f64(seconds)).await;
    stop.store(true, Ordering::Relaxed);
    let mut lat = Vec::new();
    for t in tasks {
        lat.extend(t.await.unwrap());
    }
    lat.sort_by(f64::total_cmp);
    let q = |p: f64| lat.get(((lat.len() as f64 - 1.0) * p).round() as usize).copied().unwrap_or(f64::NAN) * 1e3;
    json!({"good_requests": lat.len(), "p50_ms": q(0.5), "p99_ms": q(0.99), "failed_good_requests": failed.load(Ordering::Relaxed)})
}

async fn python_side(seconds: f64) -> Vec<Value> {
    use std::io::BufRead;
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/examples/bench_serve_python.py");
    let Ok(mut child) = std::process::Command::new("python3").arg(script).stdout(std::process::Stdio::piped()).spawn()
    else {
        return vec![json!({"error": "python3 is not available"})];
    };
    let mut line = String::new();
    let _ = std::io::BufReader::new(child.stdout.take().unwrap()).read_line(&mut line);
    let port = line.trim().strip_prefix("listening on ").unwrap_or("0").to_string();
    let url = format!("http://127.0.0.1:{port}/evaluate");
    let mut out = Vec::new();
    for n in [1, 64, 1024] {
        let ts = transitions(n, 7);
        let body = Body {
            content_type: "application/json",
            bytes: Arc::new(json!({"transitions": ts}).to_string().into_bytes()),
            good: true,
        };
        for clients in [1, 8] {
            out.push(load(&url, false, clients, seconds, vec![body.clone()], n).await);
        }
    }
    let _ = child.kill();
    let _ = child.wait();
    out
}
