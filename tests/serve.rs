//! `dycot serve` end to end: the real server on a loopback port, a real HTTP client, real
//! compiles, evaluations and a training job.

use std::io::{Read, Write};
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::time::Duration;

use dycot_serve::tenants::hash_token;
use dycot_serve::{ServeConfig, ServeOptions};
use serde_json::{json, Value};

mod common;

const GOOD: &str = "fn compute_reward(t: &Transition, c: &mut Components) -> f32 {
    c.add(\"upright\", 1.0 - t.pole_angle().abs());
    c.add(\"centered\", -t.cart_position().abs());
    c.get(\"upright\") + 0.1 * c.get(\"centered\")
}
";

/// Passes the checks, panics on one magic cart position.
const MAGIC_PANIC: &str = "fn compute_reward(t: &Transition, c: &mut Components) -> f32 {
    if t.cart_position() == 1.25 {
        panic!(\"magic position\");
    }
    c.add(\"alive\", 1.0);
    1.0
}
";

/// Passes the checks, divides by zero into NaN on another magic value.
const MAGIC_NAN: &str = "fn compute_reward(t: &Transition, c: &mut Components) -> f32 {
    let d = t.cart_velocity() - 0.75;
    c.add(\"ratio\", if d == 0.0 { d / d } else { 1.0 });
    c.get(\"ratio\")
}
";

struct Server {
    url: String,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    done: Option<tokio::task::JoinHandle<Result<(), dycot_serve::ServeError>>>,
    rt: tokio::runtime::Runtime,
}

impl Server {
    fn start(tenants: Option<&Path>, config: ServeConfig, data_dir: Option<&Path>) -> Server {
        let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
        let opts = ServeOptions {
            config,
            tenants: tenants.map(Path::to_path_buf),
            data_dir: data_dir.map(Path::to_path_buf),
            local_token: Some("local-token".into()),
        };
        let (app, _) = dycot_serve::build(&opts).unwrap();
        let (tx, rx) = tokio::sync::oneshot::channel::<()>();
        let (url, done) = rt.block_on(async {
            let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
            let url = format!("http://{}", listener.local_addr().unwrap());
            let done = tokio::spawn(dycot_serve::run(listener, app, async {
                let _ = rx.await;
            }));
            (url, done)
        });
        Server { url, stop: Some(tx), done: Some(done), rt }
    }

    fn call(&self, method: &str, path: &str, token: Option<&str>, body: Option<Value>) -> (u16, Value) {
        let (status, bytes, _) =
            self.raw(method, path, token, body.map(|b| ("application/json", b.to_string().into_bytes())));
        let v = serde_json::from_slice(&bytes).unwrap_or(Value::Null);
        (status, v)
    }

    fn raw(
        &self,
        method: &str,
        path: &str,
        token: Option<&str>,
        body: Option<(&str, Vec<u8>)>,
    ) -> (u16, Vec<u8>, reqwest::header::HeaderMap) {
        self.rt.block_on(async {
            let client = reqwest::Client::new();
            let mut req = client.request(method.parse().unwrap(), format!("{}{path}", self.url));
            if let Some(t) = token {
                req = req.bearer_auth(t);
            }
            if let Some((ct, b)) = body {
                req = req.header("content-type", ct).body(b);
            }
            let res = req.send().await.unwrap();
            let status = res.status().as_u16();
            let headers = res.headers().clone();
            (status, res.bytes().await.unwrap().to_vec(), headers)
        })
    }

    fn stop(mut self) {
        let _ = self.stop.take().unwrap().send(());
        let done = self.done.take().unwrap();
        self.rt
            .block_on(async { tokio::time::timeout(Duration::from_secs(30), done).await.unwrap().unwrap().unwrap() });
    }
}

/// This test's scratch directory `dycot-serve-NAME-PID`, removed when the test passes.
fn tmp(name: &str) -> crate::common::Scratch {
    crate::common::Scratch::new(&format!("serve-{name}"))
}

fn tenants_file(dir: &Path, extra_b: &str) -> PathBuf {
    let p = dir.join("tenants.toml");
    let text = format!(
        "[[tenant]]\nname = \"alice\"\ntoken_sha256 = \"{}\"\n\n[[tenant]]\nname = \"bob\"\ntoken_sha256 = \"{}\"\n{extra_b}",
        hash_token("alice-token"),
        hash_token("bob-token")
    );
    std::fs::write(&p, text).unwrap();
    p
}

fn transition(cart_position: f64, cart_velocity: f64) -> Value {
    json!({"obs": [0.0, 0.0, 0.1, 0.0], "action": [1.0], "next_obs": [cart_position, cart_velocity, 0.05, 0.0],
           "quantities": [10.0, 3.0]})
}

/// What the library computes for the same transitions (the path `reward check` runs).
fn local_rewards(code: &str, transitions: &[Value]) -> Vec<f32> {
    use dycot_engine::*;
    let d = dycot_envs::descriptor("cartpole").unwrap();
    let c = Compiler::new(None, CompileLimits::default()).compile(&Snippet::rust(code), d).unwrap();
    let m = Sandbox::new(Limits::default()).unwrap().load(&c, d).unwrap();
    let mut b = TransitionBatch::new(m.layout());
    let f = |v: &Value| -> Vec<f32> { v.as_array().unwrap().iter().map(|x| x.as_f64().unwrap() as f32).collect() };
    for t in transitions {
        let flags = dycot_envs::TransitionFlags::default();
        b.push(0, flags, &f(&t["obs"]), &f(&t["action"]), &f(&t["next_obs"]), &f(&t["quantities"]));
    }
    let mut inst = m.instantiate().unwrap();
    inst.evaluate(&b).unwrap().rewards().collect()
}

#[test]
fn tenants_are_authenticated_and_isolated_and_results_match_the_library() {
    let dir = tmp("isolation");
    let s = Server::start(Some(&tenants_file(&dir, "")), ServeConfig::default(), None);
    let (st, v) = s.call("GET", "/v1/health", None, None);
    assert_eq!((st, v["ok"].as_bool()), (200, Some(true)));
    assert_eq!(s.call("GET", "/v1/envs", None, None).0, 401, "missing token");
    assert_eq!(s.call("GET", "/v1/envs", Some("wrong"), None).0, 401, "wrong token");
    let (st, v) = s.call("GET", "/v1/envs", Some("alice-token"), None);
    assert_eq!(st, 200);
    assert!(v["envs"].as_array().unwrap().iter().any(|e| e == "cartpole"));
    let (st, d) = s.call("GET", "/v1/envs/cartpole", Some("alice-token"), None);
    assert_eq!((st, d["id"].as_str()), (200, Some("cartpole")));
    let (st, prelude, _) = s.raw("GET", "/v1/envs/cartpole/prelude?lang=as", Some("alice-token"), None);
    assert_eq!(st, 200);
    assert!(String::from_utf8(prelude).unwrap().contains("class Transition"));

    let create = json!({"env": "cartpole", "lang": "rust", "code": GOOD});
    let (st, v) = s.call("POST", "/v1/rewards", Some("alice-token"), Some(create.clone()));
    assert_eq!(st, 201, "{v}");
    assert_eq!(v["check"]["ok"], true, "the check object of `reward check --json`: {v}");
    assert_eq!(v["check"]["outputs"][1]["name"], "upright");
    let id = v["id"].as_str().unwrap().to_string();
    let (st, again) = s.call("POST", "/v1/rewards", Some("alice-token"), Some(create.clone()));
    assert_eq!((st, again["id"].as_str(), again["existing"].as_bool()), (201, Some(id.as_str()), Some(true)));

    // Bob can neither read, evaluate, delete nor detect Alice's reward.
    let path = format!("/v1/rewards/{id}");
    assert_eq!(s.call("GET", &path, Some("bob-token"), None).0, 404);
    assert_eq!(s.call("DELETE", &path, Some("bob-token"), None).0, 404);
    let ts = vec![transition(0.5, 0.0), transition(-1.0, 0.3)];
    let eval = json!({"transitions": ts});
    assert_eq!(s.call("POST", &format!("{path}/evaluate"), Some("bob-token"), Some(eval.clone())).0, 404);
    assert_eq!(s.call("GET", "/v1/rewards", Some("bob-token"), None).1["rewards"], json!([]));
    let (st, bobs) = s.call("POST", "/v1/rewards", Some("bob-token"), Some(create));
    assert_eq!(st, 201);
    assert_ne!(bobs["id"], id, "ids are per tenant");
    assert_eq!(bobs["check"]["cache_hit"], false, "another tenant's compile is not a cache hit for Bob");

    let (st, out) = s.call("POST", &format!("{path}/evaluate"), Some("alice-token"), Some(eval));
    assert_eq!(st, 200, "{out}");
    let got: Vec<f32> = out["rewards"].as_array().unwrap().iter().map(|x| x.as_f64().unwrap() as f32).collect();
    assert_eq!(got, local_rewards(GOOD, &ts), "the service computes what the library computes");
    assert_eq!(out["components"]["upright"].as_array().unwrap().len(), 2);
    assert!(out["fuel"].as_u64().unwrap() > 0);

    // The binary body: the same numbers.
    let d = dycot_envs::descriptor("cartpole").unwrap();
    let layout = dycot_engine::abi::Layout::of(d);
    let mut words = vec![0f32; layout.stride() * ts.len()];
    let f = |v: &Value| -> Vec<f32> { v.as_array().unwrap().iter().map(|x| x.as_f64().unwrap() as f32).collect() };
    for (i, t) in ts.iter().enumerate() {
        let rec = &mut words[i * layout.stride()..(i + 1) * layout.stride()];
        let flags = dycot_envs::TransitionFlags::default();
        layout.write_record(rec, 0, flags, &f(&t["obs"]), &f(&t["action"]), &f(&t["next_obs"]), &f(&t["quantities"]));
    }
    let body: Vec<u8> = words.iter().flat_map(|w| w.to_le_bytes()).collect();
    let (st, bytes, _) =
        s.raw("POST", &format!("{path}/evaluate"), Some("alice-token"), Some(("application/octet-stream", body)));
    assert_eq!(st, 200);
    let floats: Vec<f32> = bytes.chunks_exact(4).map(|b| f32::from_le_bytes(b.try_into().unwrap())).collect();
    assert_eq!(floats.len(), 2 * 3, "rewards, then each component");
    assert_eq!(&floats[..2], got.as_slice());
    // Bodies up to `max_body_bytes` (8 MiB), not a framework default, are read: 40,000
    // records are 2.4 MB.
    let many: Vec<u8> = words[..layout.stride()]
        .iter()
        .flat_map(|w| w.to_le_bytes())
        .cycle()
        .take(40_000 * layout.stride() * 4)
        .collect();
    let (st, bytes, _) =
        s.raw("POST", &format!("{path}/evaluate"), Some("alice-token"), Some(("application/octet-stream", many)));
    assert_eq!((st, bytes.len()), (200, 40_000 * 3 * 4));

    let (st, r) = s.call("GET", &path, Some("alice-token"), None);
    assert_eq!((st, r["code"].as_str()), (200, Some(GOOD)));
    assert_eq!(s.call("DELETE", &path, Some("alice-token"), None).0, 204);
    assert_eq!(s.call("GET", &path, Some("alice-token"), None).0, 404);

    let (st, m, _) = s.raw("GET", "/metrics", Some("alice-token"), None);
    assert_eq!(st, 401, "tenants do not see the server's metrics");
    let _ = m;
    s.stop();
}

#[test]
fn every_failure_class_is_typed_over_http_and_the_next_request_is_served() {
    let s = Server::start(None, ServeConfig::default(), None);
    let tok = Some("local-token");
    let good = json!({"env": "cartpole", "code": GOOD});
    let (st, v) = s.call("POST", "/v1/rewards", tok, Some(good.clone()));
    assert_eq!(st, 201, "{v}");
    let good_id = v["id"].as_str().unwrap().to_string();
    let fails = [
        ("fn compute_reward(t: &Transition, c: &mut Components) -> f32 { unsafe { 1.0 } }\n", "rejected"),
        ("fn compute_reward(t: &Transition, c: &mut Components) -> f32 { t.pole_angel() }\n", "compile"),
        ("fn compute_reward(t: &Transition, c: &mut Components) -> f32 { loop {} }\n", "trap"),
        ("fn compute_reward(t: &Transition, c: &mut Components) -> f32 { f32::NAN }\n", "invalid_output"),
        (
            // 128 MiB of data no optimiser can fold away (a zero or uniform array it can).
            "fn big() -> &'static [[u8; 2]] { static Z: [[u8; 2]; 64 << 20] = [[1, 2]; 64 << 20]; &Z }\nfn compute_reward(t: &Transition, c: &mut Components) -> f32 { big()[t.env_index() % 1000][t.env_index() % 2] as f32 }\n",
            "compiler_limit",
        ),
    ];
    let eval = json!({"transitions": [transition(0.1, 0.0)]});
    for (code, kind) in fails {
        let (st, v) = s.call("POST", "/v1/rewards", tok, Some(json!({"env": "cartpole", "code": code})));
        assert_eq!((st, v["ok"].as_bool()), (422, Some(false)), "{code}: {v}");
        assert_eq!(v["error"]["kind"], kind, "{v}");
        assert!(!v["error"]["message"].as_str().unwrap().is_empty());
        let (st, out) = s.call("POST", &format!("/v1/rewards/{good_id}/evaluate"), tok, Some(eval.clone()));
        assert_eq!(st, 200, "a good request after a {kind} failure: {out}");
    }
    let asc = json!({"env": "cartpole", "lang": "as", "code": "function compute_reward(t: Transition, c: Components): f32 {\n  return nope;\n}\n"});
    let (st, v) = s.call("POST", "/v1/rewards", tok, Some(asc));
    assert_eq!((st, v["error"]["kind"].as_str()), (422, Some("compile")), "{v}");
    assert_eq!(v["error"]["diagnostics"][0]["line"], 2, "{v}");

    // Traps and invalid outputs at evaluation name the transition; the instance is dropped.
    for (code, bad, kind) in
        [(MAGIC_PANIC, transition(1.25, 0.0), "trap"), (MAGIC_NAN, transition(0.0, 0.75), "invalid_output")]
    {
        let (st, v) = s.call("POST", "/v1/rewards", tok, Some(json!({"env": "cartpole", "code": code})));
        assert_eq!(st, 201, "{v}");
        let path = format!("/v1/rewards/{}/evaluate", v["id"].as_str().unwrap());
        let ts = json!({"transitions": [transition(0.0, 0.0), transition(0.2, 0.1), bad, transition(0.0, 0.0)]});
        let (st, v) = s.call("POST", &path, tok, Some(ts));
        assert_eq!((st, v["error"]["kind"].as_str()), (422, Some(kind)), "{v}");
        assert_eq!(v["error"]["transition"], 2, "{v}");
        let (st, _) = s.call("POST", &path, tok, Some(json!({"transitions": [transition(0.0, 0.0)]})));
        assert_eq!(st, 200);
    }

    // Bad input: 400 naming the problem.
    let path = format!("/v1/rewards/{good_id}/evaluate");
    let cases = [
        (
            json!({"transitions": [{"obs": [0.0], "action": [1.0], "next_obs": [0.0, 0.0, 0.0, 0.0]}]}),
            "transition 0: `obs` has 1 values",
        ),
        (json!({"transitions": [transition(1e39, 0.0)]}), "not a finite f32"),
        (json!({"transitions": [transition(0.0, 0.0)], "extra": 1}), "unknown field"),
        (json!({"transitions": "no"}), "invalid type"),
        (
            json!({"transitions": [{"obs": [0,0,0,0], "action": [1], "next_obs": [0,0,0,0], "env_index": 100000}]}),
            "env_index",
        ),
    ];
    for (body, why) in cases {
        let (st, v) = s.call("POST", &path, tok, Some(body));
        assert_eq!(st, 400, "{v}");
        assert!(v["error"]["message"].as_str().unwrap().contains(why), "{why}: {v}");
    }
    let (st, b, _) = s.raw(
        "POST",
        "/v1/rewards",
        tok,
        Some(("application/json", b"{\"env\": \"cartpole\", \"code\": \"\xff\"}".to_vec())),
    );
    assert_eq!(st, 400, "{}", String::from_utf8_lossy(&b));
    let (st, b, _) = s.raw("POST", "/v1/rewards", tok, Some(("application/json", b"{not json".to_vec())));
    assert_eq!(st, 400, "{}", String::from_utf8_lossy(&b));
    let (st, b, _) = s.raw("POST", &path, tok, Some(("application/octet-stream", vec![0u8; 7])));
    assert!(st == 400 && String::from_utf8_lossy(&b).contains("little-endian"), "{}", String::from_utf8_lossy(&b));
    assert_eq!(s.call("POST", "/v1/rewards", tok, Some(json!({"env": "nope", "code": GOOD}))).0, 400);

    let (st, text, _) = s.raw("GET", "/metrics", tok, None);
    let text = String::from_utf8(text).unwrap();
    assert_eq!(st, 200);
    assert!(text.contains("dycot_requests_total{route=\"/v1/rewards\",status=\"422\"}"), "{text}");
    assert!(text.contains("dycot_traps_total{kind=\"trap:panic\"} 1"), "{text}");
    assert!(text.contains("dycot_compiles_total"), "{text}");
    s.stop();
}

#[test]
fn limits_answer_413_429_and_slow_clients_time_out() {
    let dir = tmp("limits");
    let tenants = tenants_file(&dir, "requests_per_second = 0.5\nburst = 3\n");
    let cfg =
        ServeConfig { max_body_bytes: 4096, header_timeout_s: 1.0, body_timeout_s: 1.0, ..ServeConfig::default() };
    let s = Server::start(Some(&tenants), cfg, None);
    let big = json!({"env": "cartpole", "code": "x".repeat(10_000)});
    let (st, v) = s.call("POST", "/v1/rewards", Some("alice-token"), Some(big));
    assert_eq!((st, v["error"]["kind"].as_str()), (413, Some("too_large")), "{v}");

    for _ in 0..3 {
        assert_eq!(s.call("GET", "/v1/envs", Some("bob-token"), None).0, 200);
    }
    let (st, _, headers) = s.raw("GET", "/v1/envs", Some("bob-token"), None);
    assert_eq!(st, 429);
    let wait: u64 = headers["retry-after"].to_str().unwrap().parse().unwrap();
    assert!((1..=2).contains(&wait), "{wait}");
    assert_eq!(s.call("GET", "/v1/envs", Some("alice-token"), None).0, 200, "one tenant's limit is its own");

    // Headers that never finish: the connection is closed after the header timeout.
    let addr = s.url.trim_start_matches("http://").to_string();
    let mut c = TcpStream::connect(&addr).unwrap();
    c.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
    c.write_all(b"GET /v1/health HTTP/1.1\r\nHost: x\r\n").unwrap();
    let started = std::time::Instant::now();
    let mut buf = Vec::new();
    let _ = c.read_to_end(&mut buf);
    assert!(started.elapsed() < Duration::from_secs(4), "closed by the header timeout");
    // A body that never finishes: 408.
    let mut c = TcpStream::connect(&addr).unwrap();
    c.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
    c.write_all(b"POST /v1/rewards HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer alice-token\r\nContent-Type: application/json\r\nContent-Length: 100\r\n\r\n{\"env\"").unwrap();
    let mut buf = [0u8; 512];
    let n = c.read(&mut buf).unwrap_or(0);
    let head = String::from_utf8_lossy(&buf[..n]);
    assert!(head.starts_with("HTTP/1.1 408") || head.starts_with("HTTP/1.1 429"), "{head}");
    assert_eq!(s.call("GET", "/v1/health", None, None).0, 200, "still serving");
    s.stop();
}

#[test]
fn stored_rewards_survive_a_restart_without_compiling_again() {
    let dir = tmp("restart");
    let data = dir.join("data");
    let s = Server::start(None, ServeConfig::default(), Some(&data));
    let (st, v) = s.call("POST", "/v1/rewards", Some("local-token"), Some(json!({"env": "cartpole", "code": GOOD})));
    assert_eq!(st, 201, "{v}");
    let id = v["id"].as_str().unwrap().to_string();
    s.stop();
    // A half-written file from a killed write does not break the next start.
    let rewards = std::fs::read_dir(data.join("tenants")).unwrap().next().unwrap().unwrap().path().join("rewards");
    std::fs::write(rewards.join(".junk.json.123.tmp"), b"{").unwrap();
    std::fs::write(rewards.join("0000.json"), b"{\"id\": ").unwrap();

    let s = Server::start(None, ServeConfig::default(), Some(&data));
    let (st, r) = s.call("GET", &format!("/v1/rewards/{id}"), Some("local-token"), None);
    assert_eq!((st, r["code"].as_str()), (200, Some(GOOD)));
    let ts = vec![transition(0.3, 0.0)];
    let (st, out) =
        s.call("POST", &format!("/v1/rewards/{id}/evaluate"), Some("local-token"), Some(json!({"transitions": ts})));
    assert_eq!(st, 200, "{out}");
    let (_, text, _) = s.raw("GET", "/metrics", Some("local-token"), None);
    assert!(String::from_utf8(text).unwrap().contains("dycot_compiles_total 0"), "nothing compiled after the restart");
    assert!(!rewards.join(".junk.json.123.tmp").exists(), "stray temporary files are removed");

    // Two replicas on one volume: what one stores or removes, the other sees.
    let replica = Server::start(None, ServeConfig::default(), Some(&data));
    let code = GOOD.replace("0.1 *", "0.3 *");
    let (st, v) = s.call("POST", "/v1/rewards", Some("local-token"), Some(json!({"env": "cartpole", "code": code})));
    assert_eq!(st, 201);
    let other = v["id"].as_str().unwrap().to_string();
    assert_eq!(replica.call("GET", &format!("/v1/rewards/{other}"), Some("local-token"), None).0, 200);
    assert_eq!(replica.call("GET", "/v1/rewards", Some("local-token"), None).1["rewards"].as_array().unwrap().len(), 2);
    assert_eq!(replica.call("DELETE", &format!("/v1/rewards/{other}"), Some("local-token"), None).0, 204);
    assert_eq!(s.call("GET", &format!("/v1/rewards/{other}"), Some("local-token"), None).0, 404);
    assert_eq!(s.call("GET", "/v1/rewards/..%2F..%2Fetc%2Fpasswd", Some("local-token"), None).0, 404);
    replica.stop();
    s.stop();
}

#[test]
fn a_training_job_runs_to_its_summary_and_a_late_trap_ends_it_with_the_step() {
    let s = Server::start(None, ServeConfig::default(), None);
    let tok = Some("local-token");
    let ppo = json!({"n_steps": 256, "eval_freq": 1024, "eval_episodes": 2});
    let (st, v) = s.call(
        "POST",
        "/v1/train",
        tok,
        Some(json!({"env": "cartpole", "builtin": true, "steps": 2048, "seed": 1, "ppo": ppo})),
    );
    assert_eq!(st, 202, "{v}");
    let job = v["job"].as_str().unwrap().to_string();
    let view = wait_for(&s, &job);
    assert_eq!(view["state"], "finished", "{view}");
    assert_eq!(view["summary"]["steps"], 2048, "{view}");
    assert!(view["summary"]["final_fitness"].as_f64().is_some() && !view["curve"].as_array().unwrap().is_empty());

    let late = "fn compute_reward(t: &Transition, c: &mut Components) -> f32 {\n    c.add(\"alive\", 1.0);\n    if t.step_index() > 100.0 && t.step_index() < 400.0 {\n        panic!(\"too long\");\n    }\n    1.0\n}\n";
    let (st, v) = s.call("POST", "/v1/rewards", tok, Some(json!({"env": "cartpole", "code": late})));
    assert_eq!(st, 201, "{v}");
    let body = json!({"env": "cartpole", "reward_id": v["id"], "steps": 60000, "ppo": ppo});
    let (st, v) = s.call("POST", "/v1/train", tok, Some(body));
    assert_eq!(st, 202);
    let view = wait_for(&s, v["job"].as_str().unwrap());
    let e = &view["summary"]["error"];
    assert_eq!(e["kind"], "trap", "{view}");
    assert!(e["step"].as_u64().unwrap() > 0 && e["message"].as_str().unwrap().contains("too long"), "{view}");

    assert_eq!(s.call("POST", "/v1/train", tok, Some(json!({"env": "cartpole", "builtin": true, "steps": 0}))).0, 400);
    assert_eq!(s.call("POST", "/v1/train", tok, Some(json!({"env": "cartpole"}))).0, 400);
    assert_eq!(s.call("GET", "/v1/jobs/nope", tok, None).0, 404);

    // A training may not buy gigabytes or hours of a worker.
    for ppo in [
        json!({"n_epochs": 1_000_000_000}),
        json!({"hidden": [16, 16, 16, 16, 16]}),
        json!({"hidden": [16384, 16384]}),
        json!({"n_envs": 1024, "n_steps": 4096}),
    ] {
        let (st, v) = s.call(
            "POST",
            "/v1/train",
            tok,
            Some(json!({"env": "cartpole", "builtin": true, "steps": 1000, "ppo": ppo})),
        );
        assert_eq!(st, 400, "{ppo}: {v}");
    }
    // A running job stops promptly when cancelled, also in the middle of a long update.
    let ppo = json!({"n_steps": 4096, "batch_size": 8, "n_epochs": 100});
    let (st, v) = s.call(
        "POST",
        "/v1/train",
        tok,
        Some(json!({"env": "cartpole", "builtin": true, "steps": 1_000_000, "ppo": ppo})),
    );
    assert_eq!(st, 202, "{v}");
    let job = format!("/v1/jobs/{}", v["job"].as_str().unwrap());
    while s.call("GET", &job, tok, None).1["state"] == "queued" {
        std::thread::sleep(Duration::from_millis(20));
    }
    std::thread::sleep(Duration::from_millis(500));
    assert_eq!(s.call("DELETE", &job, tok, None).0, 204);
    let asked = std::time::Instant::now();
    let view = wait_for(&s, v["job"].as_str().unwrap());
    assert_eq!(view["state"], "cancelled", "{view}");
    assert!(asked.elapsed() < Duration::from_secs(5), "stopped {:?} after the cancel", asked.elapsed());
    s.stop();
}

fn wait_for(s: &Server, job: &str) -> Value {
    for _ in 0..600 {
        let (st, v) = s.call("GET", &format!("/v1/jobs/{job}"), Some("local-token"), None);
        assert_eq!(st, 200);
        if v["state"] != "queued" && v["state"] != "running" {
            return v;
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    panic!("job {job} did not finish");
}

/// The `dycot serve` process: started on port 0, read until it says where it listens.
struct Process {
    child: std::process::Child,
    url: String,
}

fn spawn_serve(args: &[&str]) -> Process {
    spawn_serve_with(args, &[])
}

/// [`spawn_serve`] with further environment variables.
fn spawn_serve_with(args: &[&str], vars: &[(&str, &Path)]) -> Process {
    use std::io::BufRead;
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_dycot"))
        .arg("serve")
        .args(["--listen", "127.0.0.1:0"])
        .args(args)
        .env("DYCOT_SERVE_TOKEN", "local-token")
        .envs(vars.iter().copied())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let mut out = std::io::BufReader::new(child.stdout.take().unwrap());
    let mut line = String::new();
    out.read_line(&mut line).unwrap();
    let url = line.trim().strip_prefix("listening on ").unwrap_or_else(|| panic!("{line:?}")).to_string();
    assert!(url.starts_with("http://127.0.0.1:") && !url.ends_with(":0"), "{url}");
    let mut second = String::new();
    out.read_line(&mut second).unwrap();
    assert!(second.contains("one local tenant"), "{second:?}");
    std::thread::spawn(move || std::io::copy(&mut out, &mut std::io::sink()));
    Process { child, url }
}

fn blocking(url: &str, method: &str, path: &str, body: Option<Value>) -> (u16, Value) {
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
    rt.block_on(async {
        let mut req =
            reqwest::Client::new().request(method.parse().unwrap(), format!("{url}{path}")).bearer_auth("local-token");
        if let Some(b) = body {
            req = req.json(&b);
        }
        let res = req.send().await.unwrap();
        let st = res.status().as_u16();
        (st, res.json().await.unwrap_or(Value::Null))
    })
}

#[test]
fn the_process_drains_a_request_in_flight_on_sigterm_and_a_kill_loses_no_stored_reward() {
    let refused = std::process::Command::new(env!("CARGO_BIN_EXE_dycot"))
        .args(["serve", "--listen", "0.0.0.0:0"])
        .output()
        .unwrap();
    assert_eq!(refused.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&refused.stderr).contains("without --tenants"), "{refused:?}");

    let dir = tmp("process");
    let data = dir.join("data");
    let data_arg = data.to_str().unwrap();
    let mut p = spawn_serve(&["--data-dir", data_arg]);
    let (st, v) = blocking(&p.url, "POST", "/v1/rewards", Some(json!({"env": "cartpole", "code": GOOD})));
    assert_eq!(st, 201, "{v}");
    let id = v["id"].as_str().unwrap().to_string();
    // kill -9 right after the answer: the reward is on disk.
    p.child.kill().unwrap();
    p.child.wait().unwrap();

    let mut p = spawn_serve(&["--data-dir", data_arg]);
    assert_eq!(blocking(&p.url, "GET", &format!("/v1/rewards/{id}"), None).0, 200, "kept across kill -9");
    // A compile is in flight when SIGTERM arrives: it is answered, then the process exits 0.
    let url = p.url.clone();
    let code = GOOD.replace("0.1 *", "0.2 *");
    let inflight = std::thread::spawn(move || {
        blocking(&url, "POST", "/v1/rewards", Some(json!({"env": "cartpole", "code": code})))
    });
    std::thread::sleep(Duration::from_millis(150));
    // SAFETY: signalling our own child.
    unsafe { libc::kill(p.child.id() as i32, libc::SIGTERM) };
    let (st, v) = inflight.join().unwrap();
    assert_eq!(st, 201, "the request in flight finished: {v}");
    let status = p.child.wait().unwrap();
    assert_eq!(status.code(), Some(0), "a clean exit after draining");

    // Without a data directory the compile cache lives in a directory of the process's own,
    // gone after a clean exit.
    let own_tmp = dir.join("tmp");
    std::fs::create_dir(&own_tmp).unwrap();
    let mut p = spawn_serve_with(&[], &[("TMPDIR", &own_tmp)]);
    let (st, v) = blocking(&p.url, "POST", "/v1/rewards", Some(json!({"env": "cartpole", "code": GOOD})));
    assert_eq!(st, 201, "{v}");
    let cache: Vec<_> = std::fs::read_dir(&own_tmp).unwrap().flatten().map(|e| e.file_name()).collect();
    assert!(cache.iter().any(|n| n.to_string_lossy().starts_with("dycot-serve-")), "{cache:?}");
    // SAFETY: signalling our own child.
    unsafe { libc::kill(p.child.id() as i32, libc::SIGTERM) };
    assert_eq!(p.child.wait().unwrap().code(), Some(0));
    let left: Vec<_> = std::fs::read_dir(&own_tmp).unwrap().flatten().map(|e| e.file_name()).collect();
    assert!(left.iter().all(|n| !n.to_string_lossy().starts_with("dycot-serve-")), "left behind: {left:?}");
}

#[test]
fn state_persists_across_calls_only_within_a_named_session() {
    let s = Server::start(None, ServeConfig::default(), None);
    let tok = Some("local-token");
    let counter = "#[derive(Default)]\nstruct State {\n    n: f32,\n}\n\nfn compute_reward(t: &Transition, state: &mut State, c: &mut Components) -> f32 {\n    state.n += 1.0;\n    state.n\n}\n";
    let (st, v) = s.call("POST", "/v1/rewards", tok, Some(json!({"env": "cartpole", "code": counter})));
    assert_eq!(st, 201, "{v}");
    let path = format!("/v1/rewards/{}/evaluate", v["id"].as_str().unwrap());
    let ts = vec![transition(0.1, 0.0), transition(0.2, 0.0), transition(0.3, 0.0)];
    let rewards = |body: Value| {
        let (st, bytes, headers) = s.raw("POST", &path, tok, Some(("application/json", body.to_string().into_bytes())));
        assert_eq!(st, 200);
        let v: Value = serde_json::from_slice(&bytes).unwrap();
        let r: Vec<f64> = v["rewards"].as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect();
        (r, headers.get("x-dycot-session").map(|h| h.to_str().unwrap().to_string()))
    };
    // Without a session each call starts fresh.
    for _ in 0..2 {
        assert_eq!(rewards(json!({"transitions": ts})), (vec![1.0, 2.0, 3.0], None));
    }
    // With one, the state goes on, and the answer says whether it did.
    assert_eq!(rewards(json!({"transitions": ts, "session": "a"})), (vec![1.0, 2.0, 3.0], Some("new".into())));
    assert_eq!(rewards(json!({"transitions": ts, "session": "a"})), (vec![4.0, 5.0, 6.0], Some("continued".into())));
    assert_eq!(rewards(json!({"transitions": ts, "session": "b"})), (vec![1.0, 2.0, 3.0], Some("new".into())));
    s.stop();
}

#[test]
fn one_tenant_cannot_reach_anothers_stored_rewards_through_the_data_directory() {
    let dir = tmp("foreign");
    let data = dir.join("data");
    let tenants = tenants_file(&dir, "");
    let s = Server::start(Some(&tenants), ServeConfig::default(), Some(&data));
    let (st, v) = s.call("POST", "/v1/rewards", Some("alice-token"), Some(json!({"env": "cartpole", "code": GOOD})));
    assert_eq!(st, 201, "{v}");
    let id = v["id"].as_str().unwrap().to_string();
    assert_eq!(s.call("GET", "/v1/rewards", Some("bob-token"), None).1["rewards"].as_array().unwrap().len(), 0);
    let bobs = GOOD.replace("0.1 *", "0.3 *");
    let (st, v) = s.call("POST", "/v1/rewards", Some("bob-token"), Some(json!({"env": "cartpole", "code": bobs})));
    assert_eq!(st, 201, "{v}");
    let bob_id = v["id"].as_str().unwrap().to_string();
    s.stop();
    let dirs: Vec<PathBuf> =
        std::fs::read_dir(data.join("tenants")).unwrap().map(|e| e.unwrap().path().join("rewards")).collect();
    assert_eq!(dirs.len(), 2, "one directory per tenant");
    let (alice, bob) =
        if dirs[0].join(format!("{id}.json")).exists() { (&dirs[0], &dirs[1]) } else { (&dirs[1], &dirs[0]) };
    // Alice's files copied into Bob's directory are not Bob's rewards, and Alice's module put in
    // place of Bob's own is not loaded as his.
    for ext in ["json", "wasm"] {
        std::fs::copy(alice.join(format!("{id}.{ext}")), bob.join(format!("{id}.{ext}"))).unwrap();
    }
    std::fs::copy(alice.join(format!("{id}.wasm")), bob.join(format!("{bob_id}.wasm"))).unwrap();
    let s = Server::start(Some(&tenants), ServeConfig::default(), Some(&data));
    assert_eq!(s.call("GET", &format!("/v1/rewards/{id}"), Some("bob-token"), None).0, 404);
    assert_eq!(s.call("GET", &format!("/v1/rewards/{bob_id}"), Some("bob-token"), None).0, 404);
    assert_eq!(s.call("GET", "/v1/rewards", Some("bob-token"), None).1["rewards"].as_array().unwrap().len(), 0);
    assert_eq!(s.call("GET", &format!("/v1/rewards/{id}"), Some("alice-token"), None).0, 200);
    s.stop();
    // Bob's rewards directory replaced by a link to Alice's: the server does not start on it.
    std::fs::remove_dir_all(bob).unwrap();
    std::os::unix::fs::symlink(alice, bob).unwrap();
    let opts = ServeOptions {
        config: ServeConfig::default(),
        tenants: Some(tenants.clone()),
        data_dir: Some(data.clone()),
        local_token: None,
    };
    let err = format!("{:#}", dycot_serve::build(&opts).err().expect("a linked rewards directory is refused"));
    assert!(err.contains("symbolic link") && err.contains("bob"), "{err}");
}

#[test]
fn a_cache_directory_swapped_for_a_link_while_serving_is_not_written_through() {
    use std::os::unix::fs::PermissionsExt;
    let dir = tmp("cache-swap");
    let data = dir.join("data");
    let outside = dir.join("outside");
    std::fs::create_dir(&outside).unwrap();
    std::fs::set_permissions(&outside, std::fs::Permissions::from_mode(0o755)).unwrap();
    let s = Server::start(None, ServeConfig::default(), Some(&data));
    let tenant = std::fs::read_dir(data.join("tenants")).unwrap().next().unwrap().unwrap().path();
    std::fs::rename(tenant.join("cache"), tenant.join("cache.real")).unwrap();
    std::os::unix::fs::symlink(&outside, tenant.join("cache")).unwrap();
    let (st, v) = s.call("POST", "/v1/rewards", Some("local-token"), Some(json!({"env": "cartpole", "code": GOOD})));
    assert_eq!(st, 201, "{v}");
    s.stop();
    assert!(std::fs::read_dir(&outside).unwrap().next().is_none(), "the module was cached through the link");
    assert_eq!(
        std::fs::metadata(&outside).unwrap().permissions().mode() & 0o777,
        0o755,
        "the link's target was chmodded"
    );
    let cached = std::fs::read_dir(tenant.join("cache.real")).unwrap().filter_map(|e| e.ok()).count();
    assert!(cached >= 1, "the module was cached in the directory the server opened");
}

#[test]
fn a_described_env_is_compiled_evaluated_and_stored_with_its_descriptor() {
    let dir = tmp("described");
    let data = dir.join("data");
    let mut d: Value = serde_json::from_str(&dycot_envs::descriptor("cartpole").unwrap().to_json()).unwrap();
    d["id"] = json!("my_cart");
    d["observation"][0]["meaning"] = json!("where the cart is");
    let s = Server::start(None, ServeConfig::default(), Some(&data));
    let create = |body: Value| s.call("POST", "/v1/rewards", Some("local-token"), Some(body));
    let (st, v) = create(json!({"descriptor": d, "code": GOOD}));
    assert_eq!(st, 201, "{v}");
    let id = v["id"].as_str().unwrap().to_string();
    assert_eq!(v["check"]["probes"][0]["name"], "sampled", "no dynamics: sampled transitions");
    let (_, summary) = s.call("GET", &format!("/v1/rewards/{id}"), Some("local-token"), None);
    assert_eq!((summary["env"].as_str(), summary["described"].as_bool()), (Some("my_cart"), Some(true)));
    let (st, out) = s.call(
        "POST",
        &format!("/v1/rewards/{id}/evaluate"),
        Some("local-token"),
        Some(json!({"transitions": [transition(0.5, 0.0)]})),
    );
    assert_eq!(st, 200, "{out}");
    assert_eq!(out["rewards"][0].as_f64().unwrap() as f32, local_rewards(GOOD, &[transition(0.5, 0.0)])[0]);

    // The id covers the descriptor; a built-in env's exact descriptor is that env.
    let builtin: Value = serde_json::from_str(&dycot_envs::descriptor("cartpole").unwrap().to_json()).unwrap();
    let (_, by_env) = create(json!({"env": "cartpole", "code": GOOD}));
    let (_, by_descriptor) = create(json!({"descriptor": builtin, "code": GOOD}));
    assert_eq!(by_env["id"], by_descriptor["id"]);
    assert_ne!(by_env["id"].as_str(), Some(id.as_str()));
    // A described reward does not train on a built-in env.
    let (st, v) = s.call(
        "POST",
        "/v1/train",
        Some("local-token"),
        Some(json!({"env": "cartpole", "reward_id": id, "steps": 1000})),
    );
    assert_eq!(st, 400, "{v}");

    // Refused: an invalid descriptor (typed), both or neither of env and descriptor.
    let mut bad = d.clone();
    bad["observation"][1]["name"] = json!("fn");
    let (st, v) = create(json!({"descriptor": bad, "code": GOOD}));
    assert_eq!((st, v["error"]["kind"].as_str()), (422, Some("descriptor")), "{v}");
    assert_eq!(create(json!({"descriptor": d, "env": "cartpole", "code": GOOD})).0, 400);
    assert_eq!(create(json!({"code": GOOD})).0, 400);
    // The largest metadata there can be (a descriptor near its bound, code whose control
    // characters JSON escapes sixfold) is stored readable: it is served after the restart.
    let mut big = d.clone();
    big["id"] = json!("big");
    let field = |i: usize| json!({"name": format!("o{i}"), "meaning": "x".repeat(8000), "unit": "-"});
    big["observation"] = Value::Array((0..125).map(field).collect());
    let reads = "fn compute_reward(t: &Transition, c: &mut Components) -> f32 {\n    c.add(\"a\", t.next.get(0));\n    c.get(\"a\")\n}\n";
    let code = format!("{reads}// {}\n", "\u{1}".repeat(250_000));
    let (st, v) = create(json!({"descriptor": big, "code": code}));
    assert_eq!(st, 201, "{v}");
    let big_id = v["id"].as_str().unwrap().to_string();
    // Actions the env cannot take are refused on both encodings.
    let (_, by_env) = create(json!({"env": "cartpole", "code": GOOD}));
    let eval = format!("/v1/rewards/{}/evaluate", by_env["id"].as_str().unwrap());
    let mut seven = transition(0.5, 0.0);
    seven["action"] = json!([7]);
    let (st, v) = s.call("POST", &eval, Some("local-token"), Some(json!({"transitions": [seven]})));
    assert_eq!(st, 400, "{v}");
    let record: Vec<u8> =
        [0f32, 0., 0., 0., 0., 0., 0., 0., 1.5, 0., 0., 0., 0., 0., 1.].iter().flat_map(|x| x.to_le_bytes()).collect();
    let (st, body, _) = s.raw("POST", &eval, Some("local-token"), Some(("application/octet-stream", record)));
    assert_eq!(st, 400, "{}", String::from_utf8_lossy(&body));
    s.stop();

    // Stored with its descriptor: served after a restart; one edited on disk is not served.
    let s = Server::start(None, ServeConfig::default(), Some(&data));
    let path = format!("/v1/rewards/{id}/evaluate");
    let body = json!({"transitions": [transition(0.5, 0.0)]});
    assert_eq!(s.call("POST", &path, Some("local-token"), Some(body.clone())).0, 200);
    assert_eq!(s.call("GET", &format!("/v1/rewards/{big_id}"), Some("local-token"), None).0, 200);
    s.stop();
    let rewards = std::fs::read_dir(data.join("tenants")).unwrap().next().unwrap().unwrap().path().join("rewards");
    let meta_path = rewards.join(format!("{id}.json"));
    let meta = std::fs::read_to_string(&meta_path).unwrap();
    std::fs::write(&meta_path, meta.replace("where the cart is", "where the cart was")).unwrap();
    let s = Server::start(None, ServeConfig::default(), Some(&data));
    assert_eq!(s.call("POST", &path, Some("local-token"), Some(body)).0, 404);
    s.stop();
}
