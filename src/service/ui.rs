//! The browser viewer at `/ui/` and the CORS policy for other front-ends.
//!
//! The page's files (`ui/`) are embedded in the binary at build time, the
//! niivue bundle included (`ui/vendor/`, vendored from the npm package that
//! `ui/package-lock.json` pins; `tests/ui_assets.rs` checks the copy is that
//! package's file). Embedding means the served page is exactly the one the
//! binary was tested with, needs no directory at run time and fetches nothing
//! from outside the service. The files hold no patient data, so an
//! access-control layer should leave `/ui/` open; the page sends the user's
//! bearer token with every API call.

use axum::extract::Path;
use axum::http::{header, HeaderName, HeaderValue, Method, StatusCode};
use axum::response::{IntoResponse, Redirect, Response};
use axum::routing::get;
use axum::Router;
use std::time::Duration;
use tower_http::cors::{AllowOrigin, CorsLayer};

/// The niivue version vendored in `ui/vendor/` (the file name carries it, so
/// the bundle can be cached for good).
pub const NIIVUE_VERSION: &str = "0.69.0";

/// Where the vendored niivue bundle is served.
pub const NIIVUE_PATH: &str = "/ui/vendor/niivue-0.69.0.umd.js";

/// How long a browser may cache a CORS preflight answer.
pub const CORS_MAX_AGE: Duration = Duration::from_secs(600);

const INDEX_HTML: &str = include_str!("../../ui/index.html");
const NIIVUE_JS: &[u8] = include_bytes!("../../ui/vendor/niivue-0.69.0.umd.js");

/// The page's own assets: name, media type, content.
const ASSETS: &[(&str, &str, &str)] = &[
    (
        "app.js",
        "text/javascript; charset=utf-8",
        include_str!("../../ui/app.js"),
    ),
    (
        "api.js",
        "text/javascript; charset=utf-8",
        include_str!("../../ui/api.js"),
    ),
    (
        "viewer.js",
        "text/javascript; charset=utf-8",
        include_str!("../../ui/viewer.js"),
    ),
    (
        "polar.js",
        "text/javascript; charset=utf-8",
        include_str!("../../ui/polar.js"),
    ),
    (
        "style.css",
        "text/css; charset=utf-8",
        include_str!("../../ui/style.css"),
    ),
];

/// The page may load only its own origin's scripts and data; niivue compiles
/// WebGL shaders, not JavaScript, so no `unsafe-eval` is needed.
const CSP: &str = "default-src 'self'; script-src 'self'; style-src 'self'; \
img-src 'self' data: blob:; connect-src 'self' data: blob:; worker-src 'self' blob:; \
object-src 'none'; base-uri 'none'; form-action 'self'; frame-ancestors 'none'";

/// The routes of the viewer: `/ui` (redirect), `/ui/`, `/ui/jobs/{id}` (the
/// page; it reads the job id from the address), `/ui/assets/{name}` and the
/// vendored bundle.
pub fn router<S: Clone + Send + Sync + 'static>() -> Router<S> {
    Router::new()
        .route("/ui", get(|| async { Redirect::permanent("/ui/") }))
        .route("/ui/", get(index))
        .route("/ui/jobs/{id}", get(index))
        .route("/ui/assets/{name}", get(asset))
        .route(NIIVUE_PATH, get(niivue))
}

fn page_headers(media_type: &'static str, cache: &'static str) -> [(HeaderName, HeaderValue); 5] {
    [
        (header::CONTENT_TYPE, HeaderValue::from_static(media_type)),
        (header::CACHE_CONTROL, HeaderValue::from_static(cache)),
        (
            header::CONTENT_SECURITY_POLICY,
            HeaderValue::from_static(CSP),
        ),
        (
            header::X_CONTENT_TYPE_OPTIONS,
            HeaderValue::from_static("nosniff"),
        ),
        (
            header::REFERRER_POLICY,
            HeaderValue::from_static("no-referrer"),
        ),
    ]
}

async fn index() -> Response {
    // no-cache: a new binary's page is picked up at once (revalidation is cheap)
    (
        page_headers("text/html; charset=utf-8", "no-cache"),
        INDEX_HTML,
    )
        .into_response()
}

async fn asset(Path(name): Path<String>) -> Response {
    match ASSETS.iter().find(|(n, _, _)| *n == name) {
        Some((_, media_type, body)) => {
            (page_headers(media_type, "no-cache"), *body).into_response()
        }
        None => (StatusCode::NOT_FOUND, "no such asset").into_response(),
    }
}

async fn niivue() -> Response {
    (
        page_headers(
            "text/javascript; charset=utf-8",
            "public, max-age=31536000, immutable",
        ),
        NIIVUE_JS,
    )
        .into_response()
}

/// Why a `--cors-origin` value was refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("--cors-origin {value:?}: {reason}; give an exact origin such as https://viewer.example.org:8443")]
pub struct CorsOriginError {
    /// The value given.
    pub value: String,
    /// What is wrong with it.
    pub reason: &'static str,
}

/// Checks that `value` is one exact origin (`scheme://host[:port]`, http or
/// https, no path, no wildcard) and returns it as browsers send it.
///
/// # Errors
/// [`CorsOriginError`] naming what is wrong.
pub fn parse_origin(value: &str) -> Result<HeaderValue, CorsOriginError> {
    let err = |reason| CorsOriginError {
        value: value.to_owned(),
        reason,
    };
    let rest = value
        .strip_prefix("https://")
        .or_else(|| value.strip_prefix("http://"))
        .ok_or_else(|| err("the scheme must be http:// or https://"))?;
    if rest.is_empty() {
        return Err(err("the host is missing"));
    }
    if rest.contains(['/', '?', '#']) {
        return Err(err(
            "an origin has no path, query or fragment (no trailing slash)",
        ));
    }
    if rest.contains(['*', '@']) || rest.chars().any(|c| c.is_whitespace() || c.is_control()) {
        return Err(err("wildcards, credentials and spaces are not allowed"));
    }
    if rest.chars().any(|c| c.is_ascii_uppercase()) {
        // browsers send the origin lower-cased; an upper-case entry would never match
        return Err(err("write the host in lower case, as browsers send it"));
    }
    let (host, port) = if let Some(v6) = rest.strip_prefix('[') {
        let (addr, after) = v6
            .split_once(']')
            .ok_or_else(|| err("the host is malformed"))?;
        if addr.is_empty() || !addr.chars().all(|c| c.is_ascii_hexdigit() || c == ':') {
            return Err(err("the host is malformed"));
        }
        match after {
            "" => (addr, None),
            p => (
                addr,
                Some(
                    p.strip_prefix(':')
                        .ok_or_else(|| err("the host is malformed"))?,
                ),
            ),
        }
    } else {
        match rest.split_once(':') {
            Some((h, p)) => (h, Some(p)),
            None => (rest, None),
        }
    };
    if host.is_empty() {
        return Err(err("the host is missing"));
    }
    if let Some(p) = port {
        if !p.parse::<u16>().is_ok_and(|n| n != 0) {
            return Err(err("the port must be 1-65535"));
        }
    }
    HeaderValue::from_str(value).map_err(|_| err("not a valid header value"))
}

/// The CORS layer for the configured origins, or `None` when none is
/// configured (CORS off: browsers on other origins cannot call the API).
///
/// Exact origins only; the methods and request headers the API uses; the
/// response headers a client needs to read (Location, ETag, Retry-After,
/// request id, idempotent replay); no credentials (the API takes bearer
/// tokens, not cookies); preflights cached for [`CORS_MAX_AGE`].
///
/// # Errors
/// The first origin [`parse_origin`] refuses.
pub fn cors_layer(origins: &[String]) -> Result<Option<CorsLayer>, CorsOriginError> {
    if origins.is_empty() {
        return Ok(None);
    }
    let list = origins
        .iter()
        .map(|o| parse_origin(o))
        .collect::<Result<Vec<_>, _>>()?;
    Ok(Some(
        CorsLayer::new()
            .allow_origin(AllowOrigin::list(list))
            .allow_methods([Method::GET, Method::POST, Method::DELETE])
            .allow_headers([
                header::AUTHORIZATION,
                header::CONTENT_TYPE,
                header::ACCEPT,
                header::IF_NONE_MATCH,
                header::RANGE,
                header::IF_RANGE,
                HeaderName::from_static("idempotency-key"),
                HeaderName::from_static("last-event-id"),
                HeaderName::from_static(crate::telemetry::REQUEST_ID_HEADER),
            ])
            .expose_headers([
                header::LOCATION,
                header::ETAG,
                header::RETRY_AFTER,
                header::CONTENT_DISPOSITION,
                header::CONTENT_RANGE,
                HeaderName::from_static("idempotent-replayed"),
                HeaderName::from_static(crate::telemetry::REQUEST_ID_HEADER),
            ])
            .max_age(CORS_MAX_AGE),
    ))
}
