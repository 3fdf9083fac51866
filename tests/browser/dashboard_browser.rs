//! The dashboard in a real browser: headless Chromium, driven through chromedriver (WebDriver,
//! the `fantoccini` client), against `dycot run --dashboard --human-feedback` on a small
//! scripted search (replay backend, real compiles and trainings). While the run goes the page
//! shows its iterations and learning curves; a reload mid-run shows the same history; markup
//! in LLM answers, a model name and the run directory's name stays text and runs nothing; a
//! note typed into the page reaches the next Analysis prompt (in the transcript). At the end
//! `dycot dashboard` shows the finished run from disk. Screenshots go to
//! `<target dir>/test-artefacts/dashboard/` (or `$DYCOT_TEST_ARTEFACTS`).
//!
//! It runs the `dycot` the workspace built (`$DYCOT_BIN`, else `release/dycot` in
//! `$CARGO_TARGET_DIR` or the checkout's `target/`), from the checkout's root. Needs
//! `chromium` and `chromedriver` (`bash scripts/bootstrap.sh --tests` installs Debian's
//! `chromium` and `chromium-driver`). Outside CI a machine without them skips the test, saying
//! why; in CI (`CI` set) it fails.

use std::io::{BufRead, BufReader};
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use fantoccini::{Client, ClientBuilder, Locator};
use serde_json::{json, Value};

#[path = "../common/scratch.rs"]
mod scratch;
#[path = "../dashboard/script.rs"]
mod script;
use script::*;

/// The checkout's root.
fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..").canonicalize().unwrap()
}

/// The target directory the workspace builds into.
fn target_dir() -> PathBuf {
    std::env::var_os("CARGO_TARGET_DIR").map(PathBuf::from).unwrap_or_else(|| root().join("target"))
}

/// The `dycot` binary under test.
fn dycot() -> PathBuf {
    let bin = std::env::var_os("DYCOT_BIN").map(PathBuf::from).unwrap_or_else(|| target_dir().join("release/dycot"));
    assert!(
        bin.is_file(),
        "no dycot at {}: build it first (`cargo build --release --bin dycot`) or set DYCOT_BIN",
        bin.display()
    );
    bin
}

/// A child process in its own process group, killed with its whole group when dropped (a
/// failing test leaves no browser or run behind).
struct Group(Child);

impl Group {
    fn spawn(cmd: &mut Command) -> Group {
        Group(cmd.process_group(0).spawn().unwrap_or_else(|e| panic!("starting {cmd:?}: {e}")))
    }
}

impl Drop for Group {
    fn drop(&mut self) {
        // SAFETY: signalling the process group this child leads.
        unsafe { libc::killpg(self.0.id() as libc::pid_t, libc::SIGKILL) };
        let _ = self.0.wait();
    }
}

fn which(name: &str) -> Option<PathBuf> {
    std::env::var_os("PATH")?.to_str()?.split(':').map(|d| Path::new(d).join(name)).find(|p| p.is_file())
}

fn artefacts() -> PathBuf {
    let d = std::env::var_os("DYCOT_TEST_ARTEFACTS")
        .map(PathBuf::from)
        .unwrap_or_else(|| target_dir().join("test-artefacts"));
    let d = d.join("dashboard");
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Starts chromedriver on a free loopback port and waits until it answers.
fn chromedriver(driver: &Path, log: &Path) -> (Group, String) {
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let g = Group::spawn(
        Command::new(driver)
            .arg(format!("--port={port}"))
            .arg(format!("--log-path={}", log.display()))
            .stdout(Stdio::null())
            .stderr(Stdio::null()),
    );
    let url = format!("http://127.0.0.1:{port}");
    wait_for(30, "chromedriver to answer", || std::net::TcpStream::connect(("127.0.0.1", port)).ok().map(|_| ()));
    (g, url)
}

async fn browser(driver: &str, chromium: &Path, profile: &Path) -> Client {
    let mut caps = serde_json::Map::new();
    caps.insert(
        "goog:chromeOptions".into(),
        json!({"binary": chromium, "args": ["--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
               "--window-size=1500,1300", format!("--user-data-dir={}", profile.display())]}),
    );
    caps.insert("unhandledPromptBehavior".into(), json!("ignore"));
    let connector = hyper_util::client::legacy::connect::HttpConnector::new();
    ClientBuilder::new(connector).capabilities(caps).connect(driver).await.expect("a WebDriver session")
}

/// Runs `script` in the page until it returns something other than `null`/`false`.
async fn until_js(c: &Client, secs: u64, what: &str, script: &str) -> Value {
    let until = Instant::now() + Duration::from_secs(secs);
    loop {
        let v = c.execute(script, vec![]).await.unwrap();
        if !(v.is_null() || v == json!(false)) {
            return v;
        }
        assert!(Instant::now() < until, "timed out waiting for {what}");
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
}

async fn screenshot(c: &Client, name: &str) -> PathBuf {
    let png = c.screenshot().await.unwrap();
    assert!(png.starts_with(b"\x89PNG"));
    let p = artefacts().join(name);
    std::fs::write(&p, png).unwrap();
    p
}

/// What the page shows of run 0: events folded, iteration sections, candidate rows (id and
/// state), curve lines, whether the note form shows.
const SHOWN: &str = r#"
  const run = document.getElementById('run-0');
  if (!run) return null;
  const rows = [...run.querySelectorAll('tr.cand')].map((r) => r.id + '=' + r.dataset.state);
  return {
    events: Number(run.dataset.events || 0),
    iterations: run.querySelectorAll('details.iteration').length,
    rows,
    curves: run.querySelectorAll('details.iteration svg polyline.curve').length,
    waiting: !!document.getElementById('note-0') && !document.getElementById('note-0').closest('[hidden]'),
    status: run.querySelector('h2 .badge').textContent,
  };
"#;

#[test]
fn the_page_follows_a_run_takes_a_typed_note_and_keeps_llm_markup_inert() {
    let (Some(chromium), Some(driver)) = (which("chromium"), which("chromedriver")) else {
        assert!(
            std::env::var_os("CI").is_none(),
            "chromium or chromedriver is missing in CI: run `bash scripts/bootstrap.sh --tests`"
        );
        eprintln!("skipped: no chromium/chromedriver on PATH (`bash scripts/bootstrap.sh --tests` installs them)");
        return;
    };
    let dir = tmp("browser");
    let script = script(&dir, 3);
    let config = dir.join("run.toml");
    std::fs::write(&config, config_toml(3)).unwrap();
    // Markup in the run directory's name, too: the page shows the path.
    let out = dir.join("run-<img src=x onerror=alert(4)>");
    let mut run = Group::spawn(
        Command::new(dycot())
            .args([
                "run",
                "--config",
                config.to_str().unwrap(),
                "--llm",
                "replay",
                "--replay",
                script.to_str().unwrap(),
            ])
            .args(["--out", out.to_str().unwrap(), "--dashboard", "--human-feedback", "--quiet"])
            .current_dir(root())
            .stdin(Stdio::null())
            .stdout(Stdio::piped()),
    );
    let mut stdout = BufReader::new(run.0.stdout.take().unwrap());
    let mut line = String::new();
    stdout.read_line(&mut line).unwrap();
    let url = line.trim().strip_prefix("dashboard on ").unwrap_or_else(|| panic!("printed {line:?}")).to_string();
    assert!(url.starts_with("http://127.0.0.1:"), "{url}");

    let (_driver, driver_url) = chromedriver(&driver, &artefacts().join("chromedriver.log"));
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
    rt.block_on(async {
        let c = browser(&driver_url, &chromium, &dir.join("profile")).await;
        c.goto(&url).await.unwrap();
        // Mid-run: iteration 0 trained (both curves drawn), the run waiting for a note.
        let shown = until_js(&c, 300, "iteration 0 trained and the note form", &format!(
            "const s = (() => {{ {SHOWN} }})(); return s && s.waiting && s.curves >= 2 && s.rows.length >= 2 ? s : null;"
        )).await;
        assert_eq!(shown["iterations"], 1, "{shown}");
        assert!(shown["rows"].as_array().unwrap().iter().all(|r| r.as_str().unwrap().ends_with("=trained")), "{shown}");
        assert!(shown["status"].as_str().unwrap().contains("waiting for a note on iteration 0"), "{shown}");
        // A candidate's details: its code, the diagnostic of its first attempt, its answers.
        c.find(Locator::Css("#cand-0-0-1")).await.unwrap().click().await.unwrap();
        until_js(&c, 30, "candidate 1's details", "return document.querySelector('#iter-0-0 .detail .code') !== null;").await;
        screenshot(&c, "running-waiting-for-a-note.png").await;

        // A reload mid-run shows the same history.
        c.refresh().await.unwrap();
        let again = until_js(&c, 60, "the history after the reload", &format!(
            "const s = (() => {{ {SHOWN} }})(); return s && s.events >= {} && s.waiting && s.curves >= 2 ? s : null;",
            shown["events"]
        )).await;
        assert_eq!((again["events"].clone(), again["rows"].clone(), again["iterations"].clone()),
                   (shown["events"].clone(), shown["rows"].clone(), shown["iterations"].clone()));

        // Markup from the LLM answers, the Analysis model's name and the directory name is
        // text: no script of it ran, no element of it exists, and the text is there to read.
        c.find(Locator::Css("#cand-0-0-0")).await.unwrap().click().await.unwrap();
        until_js(&c, 30, "candidate 0's details", "return document.querySelector('#iter-0-0 .detail .code') !== null;").await;
        let probe = c
            .execute(
                "return {xss: typeof window.__dycot_xss, imgs: document.querySelectorAll('img[src=\"x\"], img[onerror]').length,
                         scripts: document.scripts.length, inline: [...document.querySelectorAll('[onerror], [onload], [onclick]')].length,
                         code: document.querySelector('#iter-0-0 .detail .code').textContent,
                         text: document.body.textContent};",
                vec![],
            )
            .await
            .unwrap();
        assert_eq!(probe["xss"], "undefined", "a payload ran");
        assert_eq!((probe["imgs"].clone(), probe["scripts"].clone(), probe["inline"].clone()), (json!(0), json!(1), json!(0)));
        let text = probe["text"].as_str().unwrap();
        assert!(probe["code"].as_str().unwrap().contains(XSS), "the code's comment is shown as written");
        assert!(text.contains("<script>window.__dycot_xss = 1; alert(1)</script>") && text.contains("</textarea>"));
        assert!(text.contains("run-<img src=x onerror=alert(4)>"), "the directory name as text");
        assert!(c.get_alert_text().await.is_err(), "no alert opened");

        // From here on the page's fetches of an iteration's files are answered busy (503), as
        // the server answers them when more requests read run files at once than it serves.
        c.execute(
            "const real = window.fetch; window.__busy = 0;
             window.fetch = (u, o) => String(u).includes('/iterations/') && !window.__served
               ? (window.__busy++, Promise.resolve(new Response('busy', { status: 503 }))) : real(u, o);",
            vec![],
        )
        .await
        .unwrap();
        // The note, typed into the page, reaches iteration 0's Analysis.
        let note = "the cart drifts to the right edge; keep it centred";
        c.find(Locator::Css("#note-0")).await.unwrap().send_keys(note).await.unwrap();
        c.find(Locator::Css("#send-0")).await.unwrap().click().await.unwrap();
        until_js(&c, 30, "the note sent", "return document.getElementById('note-status-0').textContent === 'sent';").await;
        // Iteration 1 trained while every fetch of its files was refused; the run now waits for
        // a note and sends no event that would make the page ask again: the page asks by itself.
        until_js(&c, 300, "iteration 1 trained and the note form", &format!(
            "const s = (() => {{ {SHOWN} }})(); return s && s.waiting && s.status.includes('iteration 1') ? s : null;"
        )).await;
        // Until the events stop coming (the last of them may follow the note form).
        let mut seen = json!(null);
        for _ in 0..60 {
            let now = c.execute("return document.getElementById('run-0').dataset.events;", vec![]).await.unwrap();
            if now == seen {
                break;
            }
            seen = now;
            tokio::time::sleep(Duration::from_secs(2)).await;
        }
        const ORIGIN: &str = "return document.querySelector('#cand-0-1-0 td:nth-child(2)').textContent";
        let busy = c.execute("return window.__busy;", vec![]).await.unwrap();
        assert!(busy.as_u64().unwrap() > 0, "no iteration was fetched while the server was busy");
        assert_eq!(c.execute(ORIGIN, vec![]).await.unwrap(), "", "iteration 1's files were not served yet");
        c.execute("window.__served = true;", vec![]).await.unwrap();
        until_js(&c, 30, "iteration 1's files after the busy answers", &format!("{ORIGIN} !== '';")).await;
        c.find(Locator::Css("#skip-0")).await.unwrap().click().await.unwrap();
        let done = until_js(&c, 300, "the run's end", &format!(
            "const s = (() => {{ {SHOWN} }})(); return s && s.status === 'finished' ? s : null;"
        )).await;
        assert_eq!(done["iterations"], 3, "{done}");
        let models = c.execute("return document.getElementById('iter-0-0').textContent;", vec![]).await.unwrap();
        assert!(models.as_str().unwrap().contains(ANALYSIS_MODEL), "the model's name as text");
        assert!(models.as_str().unwrap().contains(note), "the note is shown with its iteration");
        let probe = c.execute("return typeof window.__dycot_xss;", vec![]).await.unwrap();
        assert_eq!(probe, "undefined");
        screenshot(&c, "finished-live.png").await;
        c.close().await.unwrap();
    });
    let status = run.0.wait().unwrap();
    assert!(status.success());
    let prompts = analysis_prompts(&out);
    assert_eq!(prompts.len(), 2);
    assert!(prompts[0].contains("the cart drifts to the right edge; keep it centred"), "{}", prompts[0]);

    // The finished run from disk, with `dycot dashboard`: the screenshot for the README.
    let mut board = Group::spawn(
        Command::new(dycot()).args(["dashboard", out.to_str().unwrap()]).current_dir(root()).stdout(Stdio::piped()),
    );
    let mut line = String::new();
    BufReader::new(board.0.stdout.take().unwrap()).read_line(&mut line).unwrap();
    let url = line.trim().strip_prefix("dashboard on ").unwrap().to_string();
    rt.block_on(async {
        let c = browser(&driver_url, &chromium, &dir.join("profile-2")).await;
        c.goto(&url).await.unwrap();
        until_js(&c, 60, "the finished run", &format!(
            "const s = (() => {{ {SHOWN} }})(); return s && s.status === 'finished' && s.curves >= 3 && document.querySelector('.best img') ? s : null;"
        )).await;
        until_js(&c, 30, "the compare table", "return !document.getElementById('compare').hidden;").await;
        c.find(Locator::Css("#cand-0-1-0")).await.unwrap().click().await.unwrap();
        until_js(&c, 30, "the best candidate's details", "return document.querySelector('#iter-0-1 .detail .code') !== null;").await;
        until_js(&c, 30, "the episode GIF loaded", "const i = document.querySelector('.best img'); return i.complete && i.naturalWidth > 0;").await;
        c.set_window_size(1500, 1900).await.unwrap();
        let p = screenshot(&c, "dashboard.png").await;
        eprintln!("screenshot: {}", p.display());
        c.close().await.unwrap();
    });
}

/// Events a run directory could hold that once broke the page: a `toString` key where text is
/// expected, a `k` that is no number, 120,000 points of one curve and 300 iterations. The page
/// still renders: the last 200 iterations (saying so), each curve drawn with at most 2,000 points.
#[test]
fn hostile_events_do_not_break_the_page() {
    let (Some(chromium), Some(driver)) = (which("chromium"), which("chromedriver")) else {
        assert!(std::env::var_os("CI").is_none(), "chromium or chromedriver is missing in CI");
        eprintln!("skipped: no chromium/chromedriver on PATH");
        return;
    };
    let dir = tmp("browser-hostile");
    let out = dir.join("run");
    std::fs::create_dir_all(&out).unwrap();
    let mut log = String::from("{\"event\":\"run_start\",\"env\":{\"toString\":1},\"method\":[1]}\n");
    log.push_str(
        "{\"event\":\"iteration_start\",\"k\":\"x\"}\n{\"event\":\"iteration_start\",\"k\":{\"toString\":1}}\n",
    );
    for k in 0..300 {
        log.push_str(&format!(
            "{{\"event\":\"iteration_start\",\"k\":{k},\"temperature\":0.5,\"mode\":{{\"toString\":1}}}}\n"
        ));
    }
    for i in 0..120_000u64 {
        log.push_str(&format!(
            "{{\"event\":\"train_progress\",\"k\":299,\"candidate\":0,\"steps\":{i},\"total\":120000,\"point\":{{\"steps\":{i},\"fitness_mean\":{}}}}}\n",
            i % 97
        ));
    }
    std::fs::write(out.join("events.jsonl"), log).unwrap();
    let mut board = Group::spawn(
        Command::new(dycot()).args(["dashboard", out.to_str().unwrap()]).current_dir(root()).stdout(Stdio::piped()),
    );
    let mut line = String::new();
    BufReader::new(board.0.stdout.take().unwrap()).read_line(&mut line).unwrap();
    let url = line.trim().strip_prefix("dashboard on ").unwrap().to_string();
    let (_driver, driver_url) = chromedriver(&driver, &artefacts().join("chromedriver-hostile.log"));
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
    rt.block_on(async {
        let c = browser(&driver_url, &chromium, &dir.join("profile")).await;
        c.goto(&url).await.unwrap();
        let got = until_js(
            &c,
            120,
            "the hostile run rendered",
            "
            const r = document.getElementById('run-0');
            if (!r || r.dataset.events !== String(120302 + 1)) return null;
            const poly = document.querySelector('#iter-0-299 polyline');
            if (!poly) return null;
            return { iterations: document.querySelectorAll('#run-0 .iteration').length,
                     points: poly.getAttribute('points').split(' ').length,
                     more: r.textContent.includes('100 older iteration(s) not shown') };
        ",
        )
        .await;
        assert_eq!(got["iterations"], 200, "{got}");
        assert!(got["points"].as_u64().unwrap() <= 2000, "{got}");
        assert_eq!(got["more"], true, "{got}");
        c.close().await.unwrap();
    });
}
