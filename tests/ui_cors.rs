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
    assert_eq!(
        header(&r, "access-control-allow-origin").as_deref(),
        Some(ALLOWED)
    );
    assert!(header(&r, "vary")
        .unwrap_or_default()
        .to_lowercase()
        .contains("origin"));
    let exposed = header(&r, "access-control-expose-headers")
        .unwrap()
        .to_lowercase();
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
    assert_eq!(
        r.status(),
        200,
        "the request itself is served; the browser withholds it"
    );
    assert_eq!(header(&r, "access-control-allow-origin"), None);

    let p = preflight(&app, ALLOWED).await;
    assert!(p.status().is_success(), "{}", p.status());
    assert_eq!(
        header(&p, "access-control-allow-origin").as_deref(),
        Some(ALLOWED)
    );
    let methods = header(&p, "access-control-allow-methods").unwrap();
    for m in ["GET", "POST", "DELETE"] {
        assert!(methods.contains(m), "{methods}");
    }
    let allowed = header(&p, "access-control-allow-headers")
        .unwrap()
        .to_lowercase();
    for h in [
        "authorization",
        "content-type",
        "idempotency-key",
        "last-event-id",
    ] {
        assert!(allowed.contains(h), "{allowed}");
    }
    assert_eq!(
        header(&p, "access-control-max-age"),
        Some(cardiofuse::service::ui::CORS_MAX_AGE.as_secs().to_string())
    );

    // without Access-Control-Allow-Origin the browser refuses the preflight
    // (tower-http still lists the methods; they grant nothing on their own)
    let p = preflight(&app, OTHER).await;
    assert_eq!(header(&p, "access-control-allow-origin"), None);

    // a prefix or suffix of an allowed origin is another origin
    for near in [
        "https://viewer.example.org.evil.com",
        "http://viewer.example.org",
        "https://viewer.example.org:444",
    ] {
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
        !r.headers()
            .keys()
            .any(|k| k.as_str().starts_with("access-control-")),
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

#[test]
fn exact_origins_are_accepted_as_given() {
    use cardiofuse::service::ui::parse_origin;
    for ok in [
        "https://viewer.example.org",
        "http://localhost:5173",
        "https://10.0.0.7:8443",
        "http://[::1]:3000",
    ] {
        assert_eq!(parse_origin(ok).unwrap(), ok);
    }
}

#[test]
fn wildcards_paths_and_schemes_other_than_http_are_refused() {
    use cardiofuse::service::ui::parse_origin;
    for bad in [
        "*",
        "https://*.example.org",
        "https://viewer.example.org/",
        "https://viewer.example.org/app",
        "viewer.example.org",
        "ftp://viewer.example.org",
        "https://",
        "https://user@viewer.example.org",
        "https://Viewer.example.org",
        "https://viewer.example.org:0",
        "https://viewer.example.org:99999",
        "https://viewer.example.org:",
        "http://[::1",
        "http://[]:80",
        "null",
    ] {
        assert!(parse_origin(bad).is_err(), "{bad} was accepted");
    }
}

#[test]
fn no_origins_means_no_cors_layer() {
    use cardiofuse::service::ui::cors_layer;
    assert!(cors_layer(&[]).unwrap().is_none());
    assert!(cors_layer(&["https://a.example".into()]).unwrap().is_some());
    assert!(cors_layer(&["https://a.example".into(), "*".into()]).is_err());
}

#[test]
fn cors_origins_repeat_and_split_on_commas() {
    use clap::{Args, FromArgMatches};
    let parse = |args: &[&str]| {
        let cmd =
            cardiofuse::config::Config::augment_args(clap::Command::new("t")).no_binary_name(true);
        cardiofuse::config::Config::from_arg_matches(&cmd.get_matches_from(args))
            .unwrap()
            .cors_origin
    };
    assert!(parse(&[]).is_empty(), "off by default");
    assert_eq!(
        parse(&[
            "--cors-origin",
            "https://a.example",
            "--cors-origin",
            "http://b.example:81,https://c.example"
        ]),
        [
            "https://a.example",
            "http://b.example:81",
            "https://c.example"
        ]
    );
}
