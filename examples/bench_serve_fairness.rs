//! Compile fairness in `dycot serve`, printing JSON: a victim tenant's compile latency (each a
//! distinct, quick snippet, so no cache answers) unloaded, then while another tenant floods
//! the pool within its quota (`concurrent_compiles` slow snippets in flight at all times, each
//! running rustc's const evaluator into its step limit), with the server's defaults of two
//! compile workers. Goal: loaded median ≤ 2x unloaded.
//!
//! `cargo run --release --example bench_serve_fairness` (server and clients share the
//! machine's cores; the flood's compilers take one of them).

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use dycot_serve::tenants::hash_token;
use dycot_serve::{ServeConfig, ServeOptions};
use serde_json::json;

const ROUNDS: usize = 7;

fn quick(tag: usize) -> String {
    format!("fn compute_reward(t: &Transition, c: &mut Components) -> f32 {{ c.add(\"up\", 1.0 - t.pole_angle().abs()); c.get(\"up\") + {tag}.0 * 1e-6 }}\n")
}

fn slow(tag: u64) -> String {
    let mut s = String::new();
    for i in 0..8 {
        s.push_str(&format!("const C{i}: u64 = {{ let mut i = 0u64; let mut x = {tag}u64; while i < 4_000_000_000 {{ x = x.wrapping_mul(31).wrapping_add(i); i += 1; }} x }};\n"));
    }
    s.push_str("fn compute_reward(t: &Transition, c: &mut Components) -> f32 { (C0 % 7) as f32 + t.pole_angle() }\n");
    s
}

async fn compile(client: &reqwest::Client, url: &str, token: &str, code: String) -> (u16, f64) {
    let t0 = Instant::now();
    let res = client
        .post(format!("{url}/v1/rewards"))
        .bearer_auth(token)
        .json(&json!({"env": "cartpole", "code": code}))
        .send()
        .await
        .unwrap();
    let status = res.status().as_u16();
    let _ = res.bytes().await;
    (status, t0.elapsed().as_secs_f64())
}

fn stats(v: &[f64]) -> serde_json::Value {
    let mut s = v.to_vec();
    s.sort_by(|a, b| a.partial_cmp(b).unwrap());
    json!({"min_s": s[0], "median_s": s[s.len() / 2], "max_s": s[s.len() - 1], "n": s.len()})
}

fn main() {
    let dir = tempfile::tempdir().unwrap();
    let tenants = dir.path().join("tenants.toml");
    std::fs::write(
        &tenants,
        format!(
            "[[tenant]]\nname = \"victim\"\ntoken_sha256 = \"{}\"\n\n[[tenant]]\nname = \"flood\"\ntoken_sha256 = \"{}\"\n",
            hash_token("victim-token"),
            hash_token("flood-token")
        ),
    )
    .unwrap();
    let config = ServeConfig { compile_workers: 2, ..ServeConfig::default() };
    let opts = ServeOptions { config, tenants: Some(tenants), data_dir: None, local_token: None };
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
    let (app, _) = dycot_serve::build(&opts).unwrap();
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let report = rt.block_on(async move {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let url = format!("http://{}", listener.local_addr().unwrap());
        let server = tokio::spawn(dycot_serve::run(listener, app, async {
            let _ = stop_rx.await;
        }));
        let client = reqwest::Client::builder().timeout(Duration::from_secs(300)).build().unwrap();
        let mut unloaded = Vec::new();
        for r in 0..ROUNDS {
            let (st, s) = compile(&client, &url, "victim-token", quick(r)).await;
            assert_eq!(st, 201);
            unloaded.push(s);
        }
        // The flood: two slow compiles in flight at all times (the tenant's quota).
        let flooding = Arc::new(AtomicBool::new(true));
        let flood_done = Arc::new(AtomicU64::new(0));
        let mut flood = Vec::new();
        for f in 0..2u64 {
            let (client, url, flooding, done) = (client.clone(), url.clone(), flooding.clone(), flood_done.clone());
            flood.push(tokio::spawn(async move {
                let mut tag = f * 1_000_000;
                while flooding.load(Ordering::Relaxed) {
                    tag += 1;
                    let (st, _) = compile(&client, &url, "flood-token", slow(tag)).await;
                    if st == 422 || st == 201 {
                        done.fetch_add(1, Ordering::Relaxed);
                    }
                }
            }));
        }
        tokio::time::sleep(Duration::from_secs(2)).await;
        let mut loaded = Vec::new();
        for r in 0..ROUNDS {
            let (st, s) = compile(&client, &url, "victim-token", quick(100 + r)).await;
            assert_eq!(st, 201);
            loaded.push(s);
        }
        flooding.store(false, Ordering::Relaxed);
        for f in flood {
            f.abort();
        }
        let _ = stop_tx.send(());
        let _ = tokio::time::timeout(Duration::from_secs(120), server).await;
        let median = |v: &[f64]| {
            let mut s = v.to_vec();
            s.sort_by(|a, b| a.partial_cmp(b).unwrap());
            s[s.len() / 2]
        };
        json!({
            "compile_workers": 2,
            "victim_unloaded": stats(&unloaded),
            "victim_while_flooded": stats(&loaded),
            "median_ratio": median(&loaded) / median(&unloaded),
            "flood_compiles_finished": flood_done.load(Ordering::Relaxed),
            "goal_median_ratio_at_most": 2.0,
        })
    });
    println!("{}", serde_json::to_string_pretty(&report).unwrap());
}
