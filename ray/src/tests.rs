use super::*;

#[test]
fn addresses_are_normalised_and_odd_ones_refused() {
    assert_eq!(Address::parse("127.0.0.1:8265").unwrap().as_str(), "http://127.0.0.1:8265");
    assert_eq!(Address::parse(" http://head:8265/ ").unwrap().as_str(), "http://head:8265");
    for bad in ["ray://head:10001", "ftp://head", "http://user:pw@head:8265", "http://head:8265/api", "http://"] {
        assert!(matches!(Address::parse(bad), Err(RayError::BadAddress { .. })), "{bad}");
    }
    let exposed = |a: &str| Address::parse(a).unwrap().is_plain_http_to_another_host();
    assert!(exposed("http://head:8265") && exposed("10.0.0.2:8265"));
    assert!(!exposed("http://127.0.0.1:8265") && !exposed("http://[::1]:8265") && !exposed("http://localhost:8265"));
    assert!(!exposed("https://head:8265"));
}

#[test]
fn job_ids_outside_the_clients_alphabet_are_not_sent() {
    assert!(segment("dycot-1a2b-k00-c01-a0").is_ok());
    for bad in ["", "../jobs", "a/b", "a?b", &"x".repeat(129)] {
        assert!(matches!(segment(bad), Err(RayError::BadJobId { .. })), "{bad}");
    }
}

#[test]
fn excerpts_are_one_escaped_short_line() {
    let body = b"Traceback:\n  File x\nValueError: \x1b[31mbad\x07 thing\n\n";
    assert_eq!(error::excerpt(body), "ValueError: \\x1b[31mbad\\x07 thing");
    assert!(error::excerpt(&[b'a'; 5000]).chars().count() <= 241);
    assert_eq!(error::excerpt(b""), "(empty answer)");
}

#[test]
fn packages_are_named_by_their_content() {
    let a = Package::zip(&[("job.json", b"{}"), ("reward.wasm", b"\0asm")]);
    let b = Package::zip(&[("job.json", b"{}"), ("reward.wasm", b"\0asm")]);
    let c = Package::zip(&[("job.json", b"{ }"), ("reward.wasm", b"\0asm")]);
    assert_eq!(a, b);
    assert_ne!(a.name(), c.name());
    assert!(a.name().starts_with("_ray_pkg_") && a.name().ends_with(".zip"));
    assert_eq!(a.uri(), format!("gcs://{}", a.name()));
    assert_eq!(&a.bytes()[..2], b"PK");
}

/// A fake dashboard on loopback that answers every request with `answer`.
async fn fake(answer: axum::response::Response) -> (Address, tokio::task::JoinHandle<()>) {
    use axum::response::IntoResponse;
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let (parts, body) = answer.into_parts();
    let body = axum::body::to_bytes(body, usize::MAX).await.unwrap();
    let app = axum::Router::new().fallback(move |headers: axum::http::HeaderMap| {
        let (parts, body) = (parts.clone(), body.clone());
        async move {
            let authed = headers.get("authorization").is_some_and(|v| v == "Bearer sekrit");
            if !authed {
                return axum::http::StatusCode::UNAUTHORIZED.into_response();
            }
            axum::response::Response::from_parts(parts, axum::body::Body::from(body))
        }
    });
    let task = tokio::spawn(async move { axum::serve(listener, app).await.unwrap() });
    (Address::parse(&addr.to_string()).unwrap(), task)
}

fn response(status: u16, headers: &[(&str, &str)], body: Vec<u8>) -> axum::response::Response {
    let mut b = axum::http::Response::builder().status(status);
    for (k, v) in headers {
        b = b.header(*k, *v);
    }
    b.body(axum::body::Body::from(body)).unwrap()
}

#[tokio::test]
async fn a_hostile_dashboard_gets_typed_errors() {
    let token = Some(Token::new("sekrit"));
    // Oversized answers are cut off at the cap.
    let (addr, task) = fake(response(200, &[], vec![b' '; MAX_ANSWER_BYTES + 10])).await;
    let err = JobsClient::new(addr.clone(), token.clone()).unwrap().version().await.unwrap_err();
    assert!(matches!(err, RayError::Malformed { .. }), "{err}");
    // A wrong or missing token is named as such.
    let err = JobsClient::new(addr.clone(), None).unwrap().version().await.unwrap_err();
    assert_eq!(err, RayError::Unauthorized { address: addr.to_string(), with_token: false });
    let err = JobsClient::new(addr.clone(), Some(Token::new("guess"))).unwrap().job("j1").await.unwrap_err();
    assert!(matches!(err, RayError::Unauthorized { with_token: true, .. }), "{err}");
    task.abort();
    // A redirect is not followed (it would carry the token away).
    let (addr, task) = fake(response(307, &[("location", "http://127.0.0.1:9/steal")], Vec::new())).await;
    let err = JobsClient::new(addr, token.clone()).unwrap().logs("j1").await.unwrap_err();
    assert!(matches!(err, RayError::Refused { status: 307, .. }), "{err}");
    task.abort();
    // Unexpected JSON, and an impossible CPU report.
    let (addr, task) = fake(response(200, &[], br#"{"status": "EXPLODED"}"#.to_vec())).await;
    let c = JobsClient::new(addr, token.clone()).unwrap();
    let err = c.job("j1").await.unwrap_err();
    assert!(matches!(err, RayError::Malformed { .. }) && !err.to_string().contains("EXPLODED"), "{err}");
    assert!(matches!(c.cpus().await.unwrap_err(), RayError::Malformed { .. }));
    task.abort();
    // An error answer is quoted as one escaped line.
    let (addr, task) = fake(response(500, &[], b"Traceback\nValueError: \x1b[2Jno".to_vec())).await;
    let err = JobsClient::new(addr, token).unwrap().stop("j1").await.unwrap_err();
    assert!(err.to_string().ends_with("ValueError: \\x1b[2Jno"), "{err}");
    assert!(err.is_transient());
    task.abort();
}

#[tokio::test]
async fn nothing_listening_is_unreachable() {
    let l = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = Address::parse(&l.local_addr().unwrap().to_string()).unwrap();
    drop(l);
    let err = JobsClient::new(addr.clone(), None).unwrap().version().await.unwrap_err();
    assert!(matches!(&err, RayError::Unreachable { address, .. } if *address == addr.to_string()), "{err}");
    assert!(err.to_string().contains("ray status"));
}
