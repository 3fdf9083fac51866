//! LLM clients against a real HTTP server on loopback that speaks the Ollama and OpenAI wire
//! formats, with scripted answers and injected faults (slow, 500, truncated, not found, empty).

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use axum::extract::State;
use axum::http::{HeaderMap, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use dycot_llm::{
    ollama::Ollama, openai::OpenAi, replay::Replay, Backend, Client, LlmError, Message, Request, RetryPolicy, Role,
    Stage, Tag, Transcript,
};
use serde_json::{json, Value};

#[derive(Default)]
struct Fake {
    bodies: Mutex<Vec<Value>>,
    headers: Mutex<Vec<Option<String>>>,
    flaky_failures: AtomicUsize,
    in_flight: AtomicUsize,
    max_in_flight: AtomicUsize,
}

/// What the fake model does, chosen by the model name.
async fn answer(fake: &Fake, model: &str, body: &Value) -> Result<String, Response> {
    match model {
        "missing" => Err((
            StatusCode::NOT_FOUND,
            Json(json!({"error": format!("model \"{model}\" not found, try pulling it first"), "code": "model_not_found"})),
        )
            .into_response()),
        "flaky" if fake.flaky_failures.fetch_add(1, Ordering::SeqCst) < 2 => {
            Err((StatusCode::INTERNAL_SERVER_ERROR, "overloaded").into_response())
        }
        "slow" => {
            tokio::time::sleep(Duration::from_millis(1500)).await;
            Ok("late".into())
        }
        "empty" => Ok(String::new()),
        // Answers their token budget cut short (`done_reason` / `finish_reason` "length").
        "cut" => Ok(r#"{"items": ["a", "b", "c"#.into()),
        "cut-early" => Ok(r#"{"ite"#.into()),
        "prose" => Ok("Here is the JSON you asked for: {".into()),
        "busy" => {
            let now = fake.in_flight.fetch_add(1, Ordering::SeqCst) + 1;
            fake.max_in_flight.fetch_max(now, Ordering::SeqCst);
            tokio::time::sleep(Duration::from_millis(150)).await;
            fake.in_flight.fetch_sub(1, Ordering::SeqCst);
            Ok("done".into())
        }
        _ => {
            let last = body["messages"].as_array().and_then(|m| m.last()).and_then(|m| m["content"].as_str()).unwrap_or("");
            Ok(if body.get("format").is_some() || body.get("response_format").is_some() {
                json!({"echo": last}).to_string()
            } else {
                format!("echo: {last}")
            })
        }
    }
}

async fn ollama_chat(State(fake): State<Arc<Fake>>, Json(body): Json<Value>) -> Response {
    fake.bodies.lock().unwrap().push(body.clone());
    let model = body["model"].as_str().unwrap_or("").to_string();
    if model == "truncated" {
        return (
            StatusCode::OK,
            "{\"model\":\"truncated\",\"message\":{\"role\":\"assistant\",\"content\":\"fn compute_rew",
        )
            .into_response();
    }
    match answer(&fake, &model, &body).await {
        Ok(text) => {
            let reason = if model.starts_with("cut") { "length" } else { "stop" };
            Json(json!({"model": model, "message": {"role": "assistant", "content": text}, "done": true, "done_reason": reason, "prompt_eval_count": 12, "eval_count": 5})).into_response()
        }
        Err(r) => r,
    }
}

async fn openai_chat(State(fake): State<Arc<Fake>>, headers: HeaderMap, Json(body): Json<Value>) -> Response {
    fake.bodies.lock().unwrap().push(body.clone());
    let auth = headers.get("authorization").map(|h| h.to_str().unwrap().to_string());
    fake.headers.lock().unwrap().push(auth.clone());
    if auth.as_deref() != Some("Bearer sk-test-secret") {
        return (StatusCode::UNAUTHORIZED, Json(json!({"error": {"message": "bad key"}}))).into_response();
    }
    let model = body["model"].as_str().unwrap_or("").to_string();
    match answer(&fake, &model, &body).await {
        Ok(text) => {
            let reason = if model.starts_with("cut") { "length" } else { "stop" };
            Json(json!({"model": model, "choices": [{"message": {"role": "assistant", "content": text}, "finish_reason": reason}], "usage": {"prompt_tokens": 20, "completion_tokens": 7}})).into_response()
        }
        Err(r) => r,
    }
}

async fn serve() -> (String, Arc<Fake>) {
    let fake = Arc::new(Fake::default());
    let app = Router::new()
        .route("/api/chat", post(ollama_chat))
        .route(
            "/api/tags",
            get(|| async { Json(json!({"models": [{"name": "qwen2.5-coder:7b"}, {"name": "gemma3:4b"}]})) }),
        )
        .route("/v1/chat/completions", post(openai_chat))
        .route("/v1/models", get(|| async { Json(json!({"data": [{"id": "local-model"}]})) }))
        .with_state(fake.clone());
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let url = format!("http://{}", listener.local_addr().unwrap());
    tokio::spawn(async move { axum::serve(listener, app).await.unwrap() });
    (url, fake)
}

fn req(model: &str, text: &str) -> Request {
    let mut r =
        Request::new(Stage::Code, model, vec![Message::system("You write reward functions."), Message::user(text)]);
    r.temperature = 0.3;
    r.seed = Some(42);
    r.tag = Tag { iteration: Some(1), candidate: Some(0) };
    r
}

fn quick_retry(attempts: u32) -> RetryPolicy {
    RetryPolicy { attempts, backoff: Duration::from_millis(10) }
}

fn ollama_client(url: &str, attempts: u32) -> Client {
    Client::new(Backend::Ollama(Ollama::new(url, Duration::from_millis(600)).unwrap()), 4, quick_retry(attempts), None)
}

/// A structured answer its token budget cut short keeps its whole elements, on either wire
/// format; one with nothing whole is an error that says it was cut.
#[tokio::test]
async fn a_cut_short_structured_answer_keeps_what_is_whole() {
    let (url, _fake) = serve().await;
    let schema =
        json!({"type": "object", "properties": {"items": {"type": "array", "minItems": 1}}, "required": ["items"]});
    let openai = Client::new(
        Backend::OpenAi(OpenAi::new(&url, Some("sk-test-secret".into()), Duration::from_millis(600)).unwrap()),
        4,
        quick_retry(1),
        None,
    );
    for c in [ollama_client(&url, 1), openai] {
        let mut cut = req("cut", "as json");
        cut.json_schema = Some(schema.clone());
        assert_eq!(c.complete(&cut).await.unwrap().text, r#"{"items":["a","b","c"]}"#);
        let mut early = req("cut-early", "as json");
        early.json_schema = Some(schema.clone());
        match c.complete(&early).await {
            Err(LlmError::BadOutput { detail, .. }) => assert!(detail.contains("truncated"), "{detail}"),
            other => panic!("{other:?}"),
        }
        // Without a schema the cut text is the answer, as the server gave it.
        assert_eq!(c.complete(&req("cut", "plain")).await.unwrap().text, r#"{"items": ["a", "b", "c"#);
    }
}

#[tokio::test]
async fn ollama_round_trip_forwards_sampling_settings_and_lists_models() {
    let (url, fake) = serve().await;
    let c = ollama_client(&url, 1);
    let r = c.complete(&req("qwen2.5-coder:7b", "hello")).await.unwrap();
    assert_eq!(r.text, "echo: hello");
    assert_eq!((r.prompt_tokens, r.completion_tokens, r.backend.as_str()), (12, 5, "ollama"));
    let body = fake.bodies.lock().unwrap()[0].clone();
    assert_eq!(body["options"]["temperature"].as_f64().unwrap() as f32, 0.3);
    assert_eq!(body["options"]["seed"], 42);
    assert_eq!(body["stream"], false);
    // A JSON schema goes into `format`, and the answer must parse as JSON.
    let mut j = req("qwen2.5-coder:7b", "as json");
    j.json_schema = Some(json!({"type": "object"}));
    let r = c.complete(&j).await.unwrap();
    assert_eq!(serde_json::from_str::<Value>(&r.text).unwrap()["echo"], "as json");
    assert_eq!(fake.bodies.lock().unwrap()[1]["format"], json!({"type": "object"}));
    assert_eq!(c.backend().list_models().await.unwrap(), ["qwen2.5-coder:7b", "gemma3:4b"]);
}

#[tokio::test]
async fn ollama_is_asked_for_a_context_that_holds_the_prompt_and_a_prompt_beyond_it_is_not_sent() {
    let (url, fake) = serve().await;
    let c = ollama_client(&url, 1).with_context_tokens(4096);
    // About 2,000 tokens of prompt: more than Ollama's 2048-token default context with the
    // answer, so without num_ctx the server would drop its start.
    let long = "reward shaping for a walking robot ".repeat(200);
    let mut r = req("qwen2.5-coder:7b", &long);
    r.max_tokens = 512;
    let b = c.budget(&r).unwrap();
    assert!(!b.exact && b.prompt_tokens as usize >= long.len() / 4, "{b:?}");
    c.complete(&r).await.unwrap();
    let num_ctx = fake.bodies.lock().unwrap()[0]["options"]["num_ctx"].as_u64().unwrap() as u32;
    assert!(
        num_ctx >= b.prompt_tokens + 512 && num_ctx <= 4096 && num_ctx.is_multiple_of(256),
        "num_ctx {num_ctx} for {b:?}"
    );
    // Twice as long does not fit 4096 tokens: a typed error, and nothing reaches the server.
    let mut too_long = req("qwen2.5-coder:7b", &long.repeat(2));
    too_long.max_tokens = 512;
    match c.complete(&too_long).await {
        Err(e @ LlmError::PromptTooLong { .. }) => {
            let msg = e.to_string();
            assert!(
                msg.contains("code prompt") && msg.contains("4096-token context") && msg.contains("estimated"),
                "{msg}"
            );
        }
        other => panic!("{other:?}"),
    }
    assert_eq!(fake.bodies.lock().unwrap().len(), 1, "the long prompt was sent");
}

#[tokio::test]
async fn faults_are_typed_errors_that_say_what_to_do() {
    let (url, _fake) = serve().await;
    let c = ollama_client(&url, 1);
    match c.complete(&req("missing", "x")).await {
        Err(e @ LlmError::ModelNotFound { .. }) => {
            assert!(e.to_string().contains("run `ollama pull missing`") && e.to_string().contains(&url), "{e}")
        }
        other => panic!("{other:?}"),
    }
    assert!(matches!(c.complete(&req("slow", "x")).await, Err(LlmError::Timeout { .. })));
    match c.complete(&req("truncated", "x")).await {
        Err(LlmError::BadOutput { detail, .. }) => assert!(detail.contains("not JSON"), "{detail}"),
        other => panic!("{other:?}"),
    }
    match c.complete(&req("empty", "x")).await {
        Err(LlmError::BadOutput { detail, .. }) => assert_eq!(detail, "empty output"),
        other => panic!("{other:?}"),
    }
    let mut j = req("prose", "x");
    j.json_schema = Some(json!({"type": "object"}));
    match c.complete(&j).await {
        Err(LlmError::BadOutput { detail, .. }) => assert!(detail.contains("asked for JSON"), "{detail}"),
        other => panic!("{other:?}"),
    }
    // Nothing listens on this port.
    let dead = ollama_client("http://127.0.0.1:9", 1);
    match dead.complete(&req("any", "x")).await {
        Err(e @ LlmError::Connect { .. }) => assert!(e.to_string().contains("ollama serve"), "{e}"),
        other => panic!("{other:?}"),
    }
}

#[tokio::test]
async fn server_errors_are_retried_with_backoff_but_not_found_is_not() {
    let (url, fake) = serve().await;
    // Two 500s, then an answer: three attempts succeed...
    let r = ollama_client(&url, 3).complete(&req("flaky", "again")).await.unwrap();
    assert_eq!(r.text, "echo: again");
    assert_eq!(fake.flaky_failures.load(Ordering::SeqCst), 3);
    // ...two attempts do not.
    fake.flaky_failures.store(0, Ordering::SeqCst);
    match ollama_client(&url, 2).complete(&req("flaky", "again")).await {
        Err(LlmError::Http { status: 500, .. }) => {}
        other => panic!("{other:?}"),
    }
    let before = fake.bodies.lock().unwrap().len();
    assert!(ollama_client(&url, 5).complete(&req("missing", "x")).await.is_err());
    assert_eq!(fake.bodies.lock().unwrap().len(), before + 1, "a missing model must not be retried");
}

#[tokio::test]
async fn concurrency_is_bounded_per_client() {
    let (url, fake) = serve().await;
    let c = Client::new(Backend::Ollama(Ollama::new(&url, Duration::from_secs(5)).unwrap()), 2, quick_retry(1), None);
    let calls: Vec<_> = (0..6)
        .map(|i| {
            let c = c.clone();
            tokio::spawn(async move { c.complete(&req("busy", &format!("{i}"))).await })
        })
        .collect();
    for h in calls {
        h.await.unwrap().unwrap();
    }
    assert_eq!(fake.max_in_flight.load(Ordering::SeqCst), 2);
}

#[tokio::test]
async fn openai_backend_sends_the_key_but_never_records_it() {
    let (url, fake) = serve().await;
    let dir = tempfile::tempdir().unwrap();
    let transcript = Arc::new(Transcript::open(&dir.path().join("transcript.jsonl")).unwrap());
    let backend = Backend::OpenAi(
        OpenAi::new(&format!("{url}/v1"), Some("sk-test-secret".into()), Duration::from_secs(2)).unwrap(),
    );
    assert!(!format!("{backend:?}").contains("sk-test-secret"));
    let c = Client::new(backend, 4, quick_retry(1), Some(transcript.clone()));
    let mut r = req("local-model", "grammar please");
    r.grammar = Some("root ::= \"x\"".into());
    let out = c.complete(&r).await.unwrap();
    assert_eq!((out.text.as_str(), out.prompt_tokens, out.completion_tokens), ("echo: grammar please", 20, 7));
    assert_eq!(fake.headers.lock().unwrap()[0].as_deref(), Some("Bearer sk-test-secret"));
    let body = fake.bodies.lock().unwrap()[0].clone();
    assert_eq!(body["grammar"], "root ::= \"x\"");
    assert_eq!(body["seed"], 42);
    assert!(matches!(c.complete(&req("missing", "x")).await, Err(LlmError::ModelNotFound { .. })));
    assert_eq!(c.backend().list_models().await.unwrap(), ["local-model"]);
    let text = std::fs::read_to_string(transcript.path()).unwrap();
    assert!(!text.contains("sk-test-secret"));
    assert_eq!(text.lines().count(), 2);
    // A wrong key is an HTTP 401 that says what to set.
    let bad = Client::new(
        Backend::OpenAi(OpenAi::new(&url, Some("wrong".into()), Duration::from_secs(2)).unwrap()),
        1,
        quick_retry(1),
        None,
    );
    match bad.complete(&req("local-model", "x")).await {
        Err(e @ LlmError::Http { status: 401, .. }) => assert!(e.to_string().contains("OPENAI_API_KEY")),
        other => panic!("{other:?}"),
    }
}

#[tokio::test]
async fn transcripts_record_every_call_and_replay_reproduces_them() {
    let (url, _fake) = serve().await;
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("transcript.jsonl");
    let transcript = Arc::new(Transcript::open(&path).unwrap());
    let live = Client::new(
        Backend::Ollama(Ollama::new(&url, Duration::from_secs(2)).unwrap()),
        2,
        quick_retry(1),
        Some(transcript),
    );
    let mut think = req("qwen2.5-coder:7b", "decompose");
    think.role = Stage::Think.into();
    let a = live.complete(&think).await.unwrap();
    let b = live.complete(&req("qwen2.5-coder:7b", "code one")).await.unwrap();
    let c = live.complete(&req("qwen2.5-coder:7b", "code two")).await.unwrap();
    assert!(live.complete(&req("missing", "fails")).await.is_err());

    let entries = Transcript::read(&path).unwrap();
    assert_eq!(entries.len(), 4);
    assert_eq!(entries[0].role, Role::Stage(Stage::Think));
    assert_eq!(entries[1].tag.iteration, Some(1));
    assert_eq!(entries[1].temperature, 0.3);
    assert_eq!(entries[1].seed, Some(42));
    assert!(entries[3].error.as_deref().unwrap().contains("not found"));

    // Replay answers by role and stage, in recorded order; failed calls are not replayed.
    let replay = Client::new(Backend::Replay(Replay::from_file(&path).unwrap()), 1, quick_retry(1), None);
    assert_eq!(replay.complete(&req("any", "?")).await.unwrap().text, b.text);
    assert_eq!(replay.complete(&think).await.unwrap().text, a.text);
    assert_eq!(replay.complete(&req("any", "?")).await.unwrap().text, c.text);
    assert!(matches!(replay.complete(&req("any", "?")).await, Err(LlmError::Replay { .. })));
    std::fs::write(dir.path().join("broken.jsonl"), "{\"time\": 1}\n").unwrap();
    match Replay::from_file(&dir.path().join("broken.jsonl")) {
        Err(LlmError::Replay { detail }) => assert!(detail.contains("line 1"), "{detail}"),
        other => panic!("{other:?}"),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn llm_ping_prints_answer_and_speed() {
    let (url, _fake) = serve().await;
    let out = tokio::task::spawn_blocking(move || {
        std::process::Command::new(env!("CARGO_BIN_EXE_dycot"))
            .args(["llm", "ping", "--backend", "ollama", "--url", &url, "--model", "qwen2.5-coder:7b"])
            .output()
            .unwrap()
    })
    .await
    .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{stdout}{}", String::from_utf8_lossy(&out.stderr));
    assert!(stdout.contains("ollama / qwen2.5-coder:7b: echo: Reply with one short sentence"), "{stdout}");
    assert!(stdout.contains("tokens/s"), "{stdout}");
}

/// A raw HTTP server on loopback answering every request with `mib` MiB of `x`, declared up
/// front (`Content-Length`) or streamed in chunks with no length.
async fn huge_answers(mib: usize, chunked: bool) -> String {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let url = format!("http://{}", listener.local_addr().unwrap());
    tokio::spawn(async move {
        while let Ok((mut sock, _)) = listener.accept().await {
            tokio::spawn(async move {
                let mut buf = vec![0u8; 64 << 10];
                let _ = sock.read(&mut buf).await;
                let chunk = vec![b'x'; 1 << 20];
                if chunked {
                    let _ = sock
                        .write_all(
                            b"HTTP/1.1 200 OK\r\nContent-Type: application/json\r\nTransfer-Encoding: chunked\r\n\r\n",
                        )
                        .await;
                    for _ in 0..mib {
                        let head = format!("{:x}\r\n", chunk.len());
                        if sock.write_all(head.as_bytes()).await.is_err()
                            || sock.write_all(&chunk).await.is_err()
                            || sock.write_all(b"\r\n").await.is_err()
                        {
                            return;
                        }
                    }
                    let _ = sock.write_all(b"0\r\n\r\n").await;
                } else {
                    let head = format!(
                        "HTTP/1.1 200 OK\r\nContent-Type: application/json\r\nContent-Length: {}\r\n\r\n",
                        mib << 20
                    );
                    let _ = sock.write_all(head.as_bytes()).await;
                    for _ in 0..mib {
                        if sock.write_all(&chunk).await.is_err() {
                            return;
                        }
                    }
                }
            });
        }
    });
    url
}

/// A server whose answer is larger than the cap (declared or streamed) gives a typed error
/// after at most the cap is read, on both backends and for the model list too.
#[tokio::test]
async fn an_oversized_answer_is_refused_without_reading_it_all() {
    for chunked in [false, true] {
        let url = huge_answers(40, chunked).await;
        let ollama = Ollama::new(&url, Duration::from_secs(20)).unwrap();
        let openai = OpenAi::new(&url, None, Duration::from_secs(20)).unwrap();
        for (which, got) in [
            ("ollama chat", ollama.complete(&req("m", "hi")).await.map(|r| r.text)),
            ("ollama tags", ollama.list_models().await.map(|m| m.join(","))),
            ("openai chat", openai.complete(&req("m", "hi")).await.map(|r| r.text)),
            ("openai models", openai.list_models().await.map(|m| m.join(","))),
        ] {
            match got {
                Err(LlmError::BadOutput { detail, .. }) => {
                    assert!(detail.contains("larger than 16 MiB"), "{which} (chunked {chunked}): {detail}")
                }
                other => panic!("{which} (chunked {chunked}): {other:?}"),
            }
        }
    }
}
