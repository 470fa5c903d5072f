//! CORS through the real server: an allowed origin gets the headers on simple
//! requests and preflights, another origin gets none, and without
//! `--cors-origin` no CORS header is ever sent.

mod common;

use common::*;
use reqwest::Method;

const ALLOWED: &str = "https://viewer.example.org";
const OTHER: &str = "https://evil.example.com";

fn header(r: &reqwest::Response, name: &str) -> Option<String> {
    r.headers()
        .get(name)
        .map(|v| v.to_str().unwrap().to_owned())
}

async fn preflight(app: &TestApp, origin: &str) -> reqwest::Response {
    app.client
        .request(Method::OPTIONS, app.url("/v1/jobs"))
        .header("Origin", origin)
        .header("Access-Control-Request-Method", "POST")
        .header(
            "Access-Control-Request-Headers",
            "authorization, content-type, idempotency-key",
        )
        .send()
        .await
        .unwrap()
}

#[tokio::test]
async fn allowed_origin_gets_the_headers_and_another_origin_does_not() {
    let dir = tempfile::tempdir().unwrap();
    let app = TestApp::start_in(dir.path(), |c| {
        c.cors_origin = vec![ALLOWED.into(), "http://localhost:5173".into()];
    })
    .await;

    let r = app
        .client
        .get(app.url("/v1/jobs"))
        .header("Origin", ALLOWED)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    assert_eq!(header(&r, "access-control-allow-origin").as_deref(), Some(ALLOWED));
    assert!(header(&r, "vary").unwrap_or_default().to_lowercase().contains("origin"));
    let exposed = header(&r, "access-control-expose-headers").unwrap().to_lowercase();
    for h in ["location", "etag", "retry-after", "x-request-id"] {
        assert!(exposed.contains(h), "{exposed}");
    }
    // bearer tokens, not cookies: credentials are never allowed
    assert_eq!(header(&r, "access-control-allow-credentials"), None);

    let r = app
        .client
        .get(app.url("/v1/jobs"))
        .header("Origin", OTHER)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200, "the request itself is served; the browser withholds it");
    assert_eq!(header(&r, "access-control-allow-origin"), None);

    let p = preflight(&app, ALLOWED).await;
    assert!(p.status().is_success(), "{}", p.status());
    assert_eq!(header(&p, "access-control-allow-origin").as_deref(), Some(ALLOWED));
    let methods = header(&p, "access-control-allow-methods").unwrap();
    for m in ["GET", "POST", "DELETE"] {
        assert!(methods.contains(m), "{methods}");
    }
    let allowed = header(&p, "access-control-allow-headers").unwrap().to_lowercase();
    for h in ["authorization", "content-type", "idempotency-key", "last-event-id"] {
        assert!(allowed.contains(h), "{allowed}");
    }
    assert_eq!(
        header(&p, "access-control-max-age"),
        Some(cardiofuse::service::ui::CORS_MAX_AGE.as_secs().to_string())
    );

    let p = preflight(&app, OTHER).await;
    assert_eq!(header(&p, "access-control-allow-origin"), None);
    assert_eq!(header(&p, "access-control-allow-methods"), None);

    // a prefix or suffix of an allowed origin is another origin
    for near in ["https://viewer.example.org.evil.com", "http://viewer.example.org", "https://viewer.example.org:444"] {
        let r = app
            .client
            .get(app.url("/healthz"))
            .header("Origin", near)
            .send()
            .await
            .unwrap();
        assert_eq!(header(&r, "access-control-allow-origin"), None, "{near}");
    }
    app.stop().await;
}

#[tokio::test]
async fn without_cors_origins_no_cors_header_is_sent() {
    let dir = tempfile::tempdir().unwrap();
    let app = TestApp::start_in(dir.path(), |_| {}).await;
    let r = app
        .client
        .get(app.url("/v1/jobs"))
        .header("Origin", ALLOWED)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    assert!(
        !r.headers().keys().any(|k| k.as_str().starts_with("access-control-")),
        "{:?}",
        r.headers()
    );
    let p = preflight(&app, ALLOWED).await;
    assert_eq!(header(&p, "access-control-allow-origin"), None);
    app.stop().await;
}

#[tokio::test]
async fn a_wildcard_or_malformed_origin_stops_the_server_from_starting() {
    for bad in ["*", "https://viewer.example.org/", "viewer.example.org"] {
        let dir = tempfile::tempdir().unwrap();
        let mut cfg = test_config(dir.path());
        cfg.cors_origin = vec![ALLOWED.into(), bad.into()];
        let err = cardiofuse::service::Application::build(cfg)
            .await
            .expect_err(bad)
            .to_string();
        assert!(err.contains("--cors-origin") && err.contains(bad), "{err}");
    }
}
