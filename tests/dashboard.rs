//! The live dashboard over HTTP, against real searches (replay backend, real compiles and
//! trainings): `/state` and `/events` (history, then live) while the run goes, a person's note
//! from the page reaching the next Analysis prompt (in the transcript) and the run's state, the
//! note reused by `--resume` without asking again, notes from the terminal, bounded and cleaned
//! notes, the token off loopback, the host and origin checks, the security headers, and run
//! directories that are hostile when read.

use std::io::{BufRead, BufReader, Write};
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::Duration;

use dycot::dashboard::{self, Options, Run};
use dycot::human::{Feedback, Source, MAX_NOTE_CHARS};
use dycot::run::RunOptions;
use dycot::search;
use serde_json::{json, Value};

#[path = "dashboard/http.rs"]
mod http;
#[path = "dashboard/limits.rs"]
mod limits;
#[path = "common/scratch.rs"]
mod scratch;
#[path = "dashboard/script.rs"]
mod script;
use http::*;
use script::*;

fn runtime() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_multi_thread().worker_threads(3).enable_all().build().unwrap()
}

async fn start(runs: Vec<Run>, listen: &str, token: Option<&str>) -> dashboard::Started {
    dashboard::start(Options { listen: listen.into(), runs, token: token.map(str::to_string) }).await.unwrap()
}

async fn get_json(client: &reqwest::Client, url: &str) -> Value {
    let r = client.get(url).send().await.unwrap();
    assert_eq!(r.status(), 200, "{url}");
    r.json().await.unwrap()
}

async fn post(client: &reqwest::Client, url: &str, body: Value) -> (u16, Value) {
    let r = client.post(url).json(&body).send().await.unwrap();
    (r.status().as_u16(), r.json().await.unwrap_or(Value::Null))
}

#[test]
fn the_dashboard_follows_a_run_takes_a_note_for_its_analysis_and_a_resume_reuses_it() {
    let dir = tmp("note");
    let script = script(&dir, 2);
    let out = dir.join("run");
    std::fs::create_dir_all(&out).unwrap();
    let rt = runtime();
    let human = Feedback::new(Source::Page, true, None);
    let started =
        rt.block_on(start(vec![Run { dir: out.clone(), feedback: Some(human.clone()) }], "127.0.0.1:0", None));
    assert!(started.line(false).starts_with("dashboard on http://127.0.0.1:"), "{}", started.line(false));
    let base = format!("http://{}", started.addr);
    let opts = RunOptions { dir: out.clone(), human: Some(human.clone()), ..Default::default() };
    let search = rt.spawn(search::run(config(&script, 2), opts));
    let client = reqwest::Client::new();

    rt.block_on(async {
        // Live: the events as the run writes them, up to its request for a note.
        let mut live = Sse::open(&client, &format!("{base}/events")).await;
        let seen = live.until("feedback_wait").await;
        let names: Vec<&str> = seen.iter().map(|f| f.data["e"]["event"].as_str().unwrap()).collect();
        for e in ["run_start", "iteration_start", "think", "candidate_stage", "repair", "candidate", "train_progress", "trained"] {
            assert!(names.contains(&e), "no {e} event before the wait: {names:?}");
        }
        let stages: Vec<&str> = seen.iter().filter_map(|f| f.data["e"]["stage"].as_str()).collect();
        assert!(stages.contains(&"generating") && stages.contains(&"checking") && stages.contains(&"repairing"), "{stages:?}");
        let points = seen.iter().filter(|f| f.data["e"]["event"] == "train_progress" && f.data["e"]["point"].is_object()).count();
        assert!(points >= 4, "checkpoints of both trainings as they come: {points}");
        assert_eq!(seen[0].data["seq"], 0);
        assert!(seen.iter().all(|f| f.event == "run" && f.data["run"] == 0));

        // The state for scripts, while the run waits.
        let s = get_json(&client, &format!("{base}/state")).await;
        let run = &s["runs"][0];
        assert_eq!(run["feedback"]["waiting"], 0, "{}", run["feedback"]);
        assert_eq!(run["feedback"]["accepts"], true);
        assert_eq!(run["live"]["waiting_feedback"], 0);
        let cands = &run["live"]["iterations"]["0"]["candidates"];
        assert_eq!((cands["0"]["state"].as_str(), cands["1"]["state"].as_str()), (Some("trained"), Some("trained")), "{cands}");
        assert!(cands["0"]["steps"].as_u64().unwrap() >= 3072, "{cands}");
        assert!(run["config"]["toml"].as_str().unwrap().contains("train_steps = 4096"));
        assert_eq!(run["iterations"].as_array().unwrap().len(), 0, "no iteration finished yet");
        assert_eq!(s["max_note_chars"], MAX_NOTE_CHARS);
        // The iteration still running, from its files: code, attempts with the diagnostic, curves.
        let it = get_json(&client, &format!("{base}/api/runs/0/iterations/0")).await;
        assert_eq!(it["finished"], false);
        let c1 = &it["candidates"][1];
        assert_eq!(c1["status"], "trained");
        assert!(c1["attempts"][0]["error"].as_str().unwrap().contains("line 2"), "{}", c1["attempts"][0]);
        assert!(c1["train"]["curve"].as_array().unwrap().len() >= 4);
        assert!(it["candidates"][0]["attempts"][0]["answer"].as_str().unwrap().contains(XSS), "answers are sent as they are");
        assert_eq!(client.get(format!("{base}/api/runs/0/iterations/7")).send().await.unwrap().status(), 404);

        // Notes that are refused: another iteration, too long, not JSON, from another origin.
        let url = format!("{base}/api/runs/0/feedback");
        assert_eq!(post(&client, &url, json!({"k": 1, "note": "late"})).await.0, 409);
        let (status, body) = post(&client, &url, json!({"k": 0, "note": "x".repeat(MAX_NOTE_CHARS + 1)})).await;
        assert_eq!(status, 413, "{body}");
        assert!(body["error"].as_str().unwrap().contains("at most 2000 characters"));
        let r = client.post(&url).header("content-type", "text/plain").body("{\"k\":0,\"note\":\"x\"}").send().await.unwrap();
        assert_eq!(r.status(), 415);
        let r = client.post(&url).header("origin", "http://evil.example").json(&json!({"k": 0, "note": "x"})).send().await.unwrap();
        assert_eq!(r.status(), 403);
        let r = client.post(&url).header("sec-fetch-site", "cross-site").json(&json!({"k": 0, "note": "x"})).send().await.unwrap();
        assert_eq!(r.status(), 403);
        assert_eq!(human.waiting(), Some(0), "still waiting after the refusals");
        // The note: controls escaped, line breaks kept, trimmed.
        let (status, body) =
            post(&client, &url, json!({"k": 0, "note": "  the cart drifts right \u{1b}[2J <script>alert(1)</script>\r\nsecond line\u{202e}  "})).await;
        assert_eq!(status, 200, "{body}");
        let cleaned = "the cart drifts right \\x1b[2J <script>alert(1)</script>\nsecond line\\u{202e}";
        assert_eq!(body["note"], cleaned);
        assert_eq!(post(&client, &url, json!({"k": 0, "note": "twice"})).await.0, 409, "nothing waits any more");
        // The page's switch: no more asking from here on.
        let (status, body) = post(&client, &format!("{url}/wanted"), json!({"on": false})).await;
        assert_eq!((status, body["wanted"].clone()), (200, json!(false)));
        assert!(!human.wanted());

        // The rest of the run, live.
        let rest = live.until("run_end").await;
        let fb = rest.iter().find(|f| f.data["e"]["event"] == "feedback").expect("a feedback event");
        assert_eq!(fb.data["e"]["note"], cleaned);
        assert_eq!(fb.data["e"]["from"], "page");
        let total = seen.len() + rest.len();
        // A page opened late gets the whole history, in order.
        let mut late = Sse::open(&client, &format!("{base}/events")).await;
        let history = late.until("run_end").await;
        assert_eq!(history.len(), total);
        let replayed: Vec<String> = history.iter().map(|f| f.data["e"]["event"].as_str().unwrap().to_string()).collect();
        assert_eq!(replayed, logged_events(&out));
        assert_eq!(history.last().unwrap().id, format!("{total}"));
        // A reconnecting page (Last-Event-ID) gets only what followed.
        let r = client.get(format!("{base}/events")).header("last-event-id", format!("{}", total - 2)).send().await.unwrap();
        let mut resumed = Sse::from_response(r);
        assert_eq!(resumed.next().await.unwrap().data["seq"], total - 2);
        // `?run=` for one run; a run that is not there is not found.
        assert_eq!(client.get(format!("{base}/events?run=3")).send().await.unwrap().status(), 404);
    });
    let state = rt.block_on(search).unwrap().unwrap();
    assert!(state.finished);
    let cleaned = "the cart drifts right \\x1b[2J <script>alert(1)</script>\nsecond line\\u{202e}";
    assert_eq!(state.iterations[0].feedback.as_deref(), Some(cleaned));
    assert_eq!(state.iterations[1].feedback, None, "the last iteration has no Analysis to ask for");
    // The note reached the Analysis prompt, as the transcript records it.
    let prompts = analysis_prompts(&out);
    assert_eq!(prompts.len(), 1);
    assert!(
        prompts[0].contains("Human feedback from a person watching this training") && prompts[0].contains(cleaned),
        "{}",
        prompts[0]
    );
    let record: Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("iter-00/feedback.json")).unwrap()).unwrap();
    assert_eq!(record, json!({"k": 0, "note": cleaned, "from": "page"}));
    // The finished state: both iterations, the best, compare's row and table.
    let s = rt.block_on(get_json(&client, &format!("{base}/state")));
    let run = &s["runs"][0];
    assert_eq!(run["finished"], true);
    assert_eq!(run["iterations"].as_array().unwrap().len(), 2);
    assert_eq!(run["iterations"][0]["feedback"], cleaned);
    assert_eq!(run["iterations"][0]["models"]["analysis"], ANALYSIS_MODEL);
    assert!(run["best"]["fitness"].as_f64().is_some());
    assert_eq!(run["compare"]["outcomes"]["generated"], 4);
    assert!(s["compare_table"].as_str().unwrap().contains("late gain"));
    let it = rt.block_on(get_json(&client, &format!("{base}/api/runs/0/iterations/0")));
    assert_eq!((it["finished"].clone(), it["feedback"].clone()), (json!(true), json!(cleaned)));
    assert!(it["analysis"]["text"].as_str().unwrap().contains(XSS));
    assert!(it["candidates"][0]["contributions"][0]["name"] == "upright");
    let gif = rt.block_on(async { client.get(format!("{base}/api/runs/0/best.gif")).send().await.unwrap() });
    assert_eq!(gif.headers()["content-type"], "image/gif");
    started.stop();

    // Cut the run inside iteration 0's Analysis (its note written, the iteration not saved),
    // then resume it with a person to ask who never answers: the note is reused, nobody is
    // asked, and the Analysis request is the recorded one (answered from the transcript).
    let cut = dir.join("cut");
    copy_run(&out, &cut);
    for p in ["state.json", "report.html"] {
        let _ = std::fs::remove_file(cut.join(p));
    }
    for d in ["best", "iter-01"] {
        let _ = std::fs::remove_dir_all(cut.join(d));
    }
    let before = std::fs::read_to_string(cut.join("events.jsonl")).unwrap().lines().count();
    let nobody = Feedback::new(Source::Page, true, Some(Duration::from_secs(600)));
    let opts = RunOptions { dir: cut.clone(), resume: true, human: Some(nobody.clone()), ..Default::default() };
    let mut cfg = dycot::run::RunConfig::default();
    cfg.llm.backend = dycot_llm::config::BackendKind::Replay;
    cfg.llm.replay = Some(script.clone());
    let resumed = rt.block_on(async {
        tokio::time::timeout(Duration::from_secs(300), search::run(cfg, opts)).await.expect("the resume asked nobody")
    });
    let resumed = resumed.unwrap();
    assert_eq!(resumed.iterations[0].feedback.as_deref(), Some(cleaned));
    let after: Vec<Value> = std::fs::read_to_string(cut.join("events.jsonl"))
        .unwrap()
        .lines()
        .skip(before)
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert!(!after.iter().any(|e| e["event"] == "feedback_wait"), "a resumed run does not ask again");
    let reused = after.iter().find(|e| e["event"] == "feedback").expect("the reused note is an event");
    assert_eq!((reused["reused"].clone(), reused["note"].clone()), (json!(true), json!(cleaned)));
    assert_eq!(
        analysis_prompts(&cut).len(),
        1,
        "the Analysis answer was reused: the request was the same, note included"
    );
}

fn copy_run(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        if e.file_type().unwrap().is_dir() {
            copy_run(&e.path(), &to.join(e.file_name()));
        } else {
            std::fs::copy(e.path(), to.join(e.file_name())).unwrap();
        }
    }
}

#[test]
fn notes_come_from_the_terminal_without_a_dashboard_and_a_timeout_goes_on_without_one() {
    let dir = tmp("terminal");
    let script = script(&dir, 3);
    let config = dir.join("run.toml");
    std::fs::write(&config, config_toml(3)).unwrap();
    let out = dir.join("run");
    let mut child = Command::new(env!("CARGO_BIN_EXE_dycot"))
        .args(["run", "--config", config.to_str().unwrap(), "--llm", "replay", "--replay", script.to_str().unwrap()])
        .args(["--out", out.to_str().unwrap(), "--human-feedback", "--feedback-timeout", "3"])
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // One note, given before it is asked for; the second request gets nothing (stdin stays
    // open) and times out.
    let mut stdin = child.stdin.take().unwrap();
    writeln!(stdin, "the pole wobbles \u{7} a lot").unwrap();
    let err = BufReader::new(child.stderr.take().unwrap());
    let lines: Vec<String> = err.lines().map_while(Result::ok).collect();
    let status = child.wait().unwrap();
    drop(stdin);
    assert!(status.success(), "{}", lines.join("\n"));
    let text = lines.join("\n");
    assert!(text.contains("your note on iteration 0"), "{text}");
    assert!(text.contains("no note within the timeout"), "{text}");
    let prompts = analysis_prompts(&out);
    assert_eq!(prompts.len(), 2);
    assert!(prompts[0].contains("the pole wobbles \\x07 a lot"), "{}", prompts[0]);
    assert!(!prompts[1].contains("Human feedback"), "{}", prompts[1]);
    let second: Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("iter-01/feedback.json")).unwrap()).unwrap();
    assert_eq!(second, json!({"k": 1, "note": null, "from": "timed_out"}));
    // --feedback-timeout alone is refused.
    let (code, _, err) =
        run_dycot(&["run", "--env", "cartpole", "--feedback-timeout", "2", "--out", dir.join("x").to_str().unwrap()]);
    assert_eq!(code, 2, "a usage error");
    assert!(err.contains("--feedback-timeout is for --human-feedback or --dashboard"), "{err}");
    assert!(!dir.join("x").exists(), "refused before anything was written");
}

fn run_dycot(args: &[&str]) -> (i32, String, String) {
    let out =
        Command::new(env!("CARGO_BIN_EXE_dycot")).args(args).current_dir(env!("CARGO_MANIFEST_DIR")).output().unwrap();
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into(),
        String::from_utf8_lossy(&out.stderr).into(),
    )
}

/// A directory with a few events, as a finished run would leave.
fn fake_run(dir: &Path) {
    std::fs::create_dir_all(dir).unwrap();
    std::fs::write(
        dir.join("events.jsonl"),
        "{\"event\":\"run_start\"}\n{\"event\":\"iteration_start\",\"k\":0,\"temperature\":0.7}\n",
    )
    .unwrap();
}

#[test]
fn off_loopback_every_request_needs_the_token_and_on_loopback_a_loopback_host() {
    let dir = tmp("token");
    fake_run(&dir.join("run"));
    let rt = runtime();
    let runs = || vec![Run { dir: dir.join("run"), feedback: None }];
    let client = reqwest::Client::builder().redirect(reqwest::redirect::Policy::none()).build().unwrap();
    rt.block_on(async {
        // A token shorter than the minimum is refused; none given, one is made and shown.
        let e = dashboard::start(Options { listen: "0.0.0.0:0".into(), runs: runs(), token: Some("short".into()) })
            .await
            .unwrap_err();
        assert!(e.to_string().contains("DYCOT_DASHBOARD_TOKEN"), "{e}");
        let made = start(runs(), "0.0.0.0:0", None).await;
        assert!(made.token_required);
        let token = made.url.split("?token=").nth(1).expect("the made token is in the URL").to_string();
        assert_eq!(token.len(), 32);
        made.stop();

        let secret = "a-token-that-is-long-enough";
        let s = start(runs(), "0.0.0.0:0", Some(secret)).await;
        assert_eq!(s.line(true), format!("dashboard on http://{}/ (token from $DYCOT_DASHBOARD_TOKEN)", s.addr));
        let base = format!("http://127.0.0.1:{}", s.addr.port());
        for path in ["/", "/state", "/events", "/assets/app.js", "/api/runs/0/iterations/0"] {
            let r = client.get(format!("{base}{path}")).send().await.unwrap();
            assert_eq!(r.status(), 401, "{path} without the token");
            assert_eq!(r.headers()["www-authenticate"], "Bearer");
        }
        let r = client.get(format!("{base}/state")).bearer_auth("a-token-that-is-long-enougH").send().await.unwrap();
        assert_eq!(r.status(), 401);
        let r = client.get(format!("{base}/state")).bearer_auth(secret).send().await.unwrap();
        assert_eq!(r.status(), 200);
        assert_eq!(client.get(format!("{base}/?token=wrong")).send().await.unwrap().status(), 401);
        // Opened with its token, the page keeps it in a cookie and drops it from the URL.
        let r = client.get(format!("{base}/?token={secret}")).send().await.unwrap();
        assert_eq!(r.status(), 303);
        assert_eq!(r.headers()["location"], "/");
        let cookie = r.headers()["set-cookie"].to_str().unwrap().to_string();
        assert!(cookie.contains("HttpOnly") && cookie.contains("SameSite=Strict"), "{cookie}");
        let pair = cookie.split(';').next().unwrap().to_string();
        let r = client.get(format!("{base}/events")).header("cookie", &pair).send().await.unwrap();
        assert_eq!(r.status(), 200);
        let r = client.get(format!("{base}/state")).header("cookie", "dycot_dashboard=nope").send().await.unwrap();
        assert_eq!(r.status(), 401);
        s.stop();

        // On loopback: no token, but the host named must be loopback (no DNS rebinding).
        let s = start(runs(), "127.0.0.1:0", None).await;
        assert!(!s.token_required);
        let base = format!("http://{}", s.addr);
        let r = client
            .get(format!("{base}/state"))
            .header("host", format!("evil.example:{}", s.addr.port()))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 403);
        let r = client
            .get(format!("{base}/state"))
            .header("host", format!("localhost:{}", s.addr.port()))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 200);
        // The page: its own script and style only, strict headers, nothing from elsewhere.
        let r = client.get(&base).send().await.unwrap();
        assert_eq!(r.status(), 200);
        assert_eq!(r.headers()["content-type"], "text/html; charset=utf-8");
        assert_eq!(r.headers()["content-security-policy"], dashboard::server::CSP);
        assert_eq!(r.headers()["x-content-type-options"], "nosniff");
        assert_eq!(r.headers()["x-frame-options"], "DENY");
        let html = r.text().await.unwrap();
        assert!(
            !html.contains("http://") && !html.contains("https://") && !html.contains("style="),
            "nothing external or inline"
        );
        assert_eq!(html.matches("<script").count(), html.matches("<script src=\"/assets/app.js\"").count());
        let js = client.get(format!("{base}/assets/app.js")).send().await.unwrap();
        assert_eq!(js.headers()["content-type"], "text/javascript; charset=utf-8");
        let js = js.text().await.unwrap();
        for sink in ["innerHTML", "outerHTML", "insertAdjacentHTML", "document.write", "eval(", "new Function"] {
            assert!(!js.contains(sink), "the page script never parses markup or code: {sink}");
        }
        // A run this dashboard only shows takes no notes; what is not there is not found.
        let (status, body) = post(&client, &format!("{base}/api/runs/0/feedback"), json!({"k": 0, "note": "hi"})).await;
        assert_eq!(status, 409, "{body}");
        assert_eq!(post(&client, &format!("{base}/api/runs/0/feedback/wanted"), json!({"on": true})).await.0, 409);
        assert_eq!(
            post(&client, &format!("{base}/api/runs/0/feedback"), json!({"k": 0, "note": "hi", "x": 1})).await.0,
            422
        );
        assert_eq!(client.get(format!("{base}/api/runs/9/iterations/0")).send().await.unwrap().status(), 404);
        assert_eq!(client.get(format!("{base}/api/runs/0/best.gif")).send().await.unwrap().status(), 404);
        let big = "x".repeat(dashboard::server::MAX_BODY_BYTES + 1);
        let r = client
            .post(format!("{base}/api/runs/0/feedback"))
            .header("content-type", "application/json")
            .body(big)
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 413);
        // Event streams are bounded in number (from several addresses: each has its own bound).
        let from = |i: u8| {
            reqwest::Client::builder().local_address(std::net::IpAddr::from([127, 0, 0, 10 + i])).build().unwrap()
        };
        let mut open = Vec::new();
        for i in 0..dashboard::server::MAX_STREAMS {
            let r = from((i / dashboard::server::MAX_STREAMS_PER_IP) as u8)
                .get(format!("{base}/events"))
                .send()
                .await
                .unwrap();
            assert_eq!(r.status(), 200);
            open.push(r);
        }
        assert_eq!(from(100).get(format!("{base}/events")).send().await.unwrap().status(), 503);
        drop(open);
        s.stop();
    });
}

#[test]
fn hostile_run_directories_are_read_bounded_with_no_link_followed() {
    let dir = tmp("hostile");
    let secret = dir.join("secret.json");
    std::fs::write(&secret, "{\"event\":\"stolen\"}\n").unwrap();
    // Links where the log and the state should be.
    let linked = dir.join("linked");
    std::fs::create_dir_all(&linked).unwrap();
    std::os::unix::fs::symlink(&secret, linked.join("events.jsonl")).unwrap();
    std::os::unix::fs::symlink(&secret, linked.join("state.json")).unwrap();
    std::os::unix::fs::symlink(&dir, linked.join("iter-00")).unwrap();
    // A log with a huge line, lines that are not events, and a FIFO for a candidate record.
    let odd = dir.join("odd");
    std::fs::create_dir_all(odd.join("iter-00")).unwrap();
    let huge = format!("{{\"event\":\"x\",\"pad\":\"{}\"}}", "p".repeat(dashboard::watch::MAX_EVENT_BYTES + 10));
    std::fs::write(
        odd.join("events.jsonl"),
        format!("{{\"event\":\"run_start\"}}\n{huge}\nnot json\n{{\"no\":1}}\n{{\"event\":\"run_end\"}}\n"),
    )
    .unwrap();
    std::fs::write(odd.join("config.toml"), "env = \"cartpole\"\n[search]\ncandidates = 2\n").unwrap();
    let fifo = std::ffi::CString::new(odd.join("iter-00/cand-00.json").to_str().unwrap()).unwrap();
    // SAFETY: a valid C string.
    assert_eq!(unsafe { libc::mkfifo(fifo.as_ptr(), 0o644) }, 0);

    // Through the command: `dycot dashboard DIR... --listen`, which prints where it is.
    let mut child = Command::new(env!("CARGO_BIN_EXE_dycot"))
        .args(["dashboard", linked.to_str().unwrap(), odd.to_str().unwrap(), "--listen", "127.0.0.1:0"])
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    let mut line = String::new();
    BufReader::new(child.stdout.take().unwrap()).read_line(&mut line).unwrap();
    let base = line.trim().strip_prefix("dashboard on ").expect("the line it prints").trim_end_matches('/').to_string();
    let rt = runtime();
    let client = reqwest::Client::new();
    let s = rt.block_on(async {
        // The log is read on the next poll.
        tokio::time::sleep(Duration::from_millis(600)).await;
        get_json(&client, &format!("{base}/state")).await
    });
    let linked_run = &s["runs"][0];
    assert_eq!(linked_run["log"]["events"], 0);
    assert!(linked_run["log"]["error"].as_str().unwrap().contains("symbolic link"), "{}", linked_run["log"]);
    assert!(linked_run["state_error"].as_str().unwrap().contains("symbolic link"), "{}", linked_run["state_error"]);
    assert!(!s.to_string().contains("stolen"));
    let odd_run = &s["runs"][1];
    assert_eq!(odd_run["log"]["events"], 2);
    assert_eq!(odd_run["log"]["skipped"], 3);
    assert_eq!(odd_run["live"]["finished"], true);
    rt.block_on(async {
        let r = client.get(format!("{base}/api/runs/0/iterations/0")).send().await.unwrap();
        assert_eq!(r.status(), 404, "a linked iteration directory is no iteration");
        let it = tokio::time::timeout(
            Duration::from_secs(10),
            get_json(&client, &format!("{base}/api/runs/1/iterations/0")),
        )
        .await
        .expect("a FIFO does not block the read");
        assert!(it["errors"][0].as_str().unwrap().contains("FIFO"), "{it}");
        let mut sse = Sse::open(&client, &format!("{base}/events?run=1")).await;
        let got = sse.until("run_end").await;
        assert_eq!(got.len(), 2);
    });
    let _ = child.kill();
    let _ = child.wait();
}
