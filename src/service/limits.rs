//! Connection and request limits that `axum::serve` does not offer: the accept
//! loop (connection cap, header-read/idle timeout, a shutdown that a slow
//! client cannot hold), the whole-request timeout and the minimum body rate,
//! and the panic catcher that turns a handler panic into an opaque 500.

use super::error::{problem_response, Problem};
use crate::config::Config;
use axum::body::Body;
use axum::extract::{ConnectInfo, Request, State};
use axum::http::{header, HeaderValue, StatusCode};
use axum::middleware::Next;
use axum::response::Response;
use axum::Router;
use bytes::Bytes;
use hyper::body::{Body as HttpBody, Frame, SizeHint};
use hyper_util::rt::{TokioIo, TokioTimer};
use hyper_util::service::TowerToHyperService;
use std::future::Future;
use std::pin::Pin;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::task::{Context, Poll};
use std::time::Duration;
use tokio::io::AsyncWriteExt;
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::Semaphore;
use tokio::task::JoinSet;
use tokio::time::{Instant, Sleep};
use tokio_rustls::rustls::ServerConfig;
use tokio_rustls::TlsAcceptor;
use tokio_util::sync::CancellationToken;
use tower::ServiceExt;

/// The connection-level settings of [`serve`].
#[derive(Debug, Clone, Copy)]
pub struct ConnectionLimits {
    /// Time allowed for a request head, and for an idle kept-alive connection.
    pub header_read_timeout: Duration,
    /// Most open connections.
    pub max_connections: usize,
    /// After shutdown begins, how long open connections may finish.
    pub drain: Duration,
}

impl ConnectionLimits {
    /// The limits `config` sets.
    pub fn of(config: &Config) -> Self {
        ConnectionLimits {
            header_read_timeout: Duration::from_millis(config.header_read_timeout_ms),
            max_connections: config.max_connections,
            drain: Duration::from_millis(config.shutdown_drain_ms),
        }
    }
}

/// Serves `router` on `listener` (over TLS with `tls`) until `token` is cancelled, then stops
/// accepting, asks every connection to finish its request and, after
/// `limits.drain`, cuts the ones still open.
///
/// # Errors
/// None at present (accept errors are logged and retried); the `Result`
/// matches `axum::serve`.
pub async fn serve(
    listener: TcpListener,
    router: Router,
    limits: ConnectionLimits,
    tls: Option<Arc<ServerConfig>>,
    token: CancellationToken,
) -> std::io::Result<()> {
    let permits = Arc::new(Semaphore::new(limits.max_connections));
    let acceptor = tls.map(TlsAcceptor::from);
    let mut connections = JoinSet::new();
    loop {
        let (stream, peer) = tokio::select! {
            _ = token.cancelled() => break,
            // reap finished connection tasks so the set stays small
            Some(_) = connections.join_next(), if !connections.is_empty() => continue,
            accepted = listener.accept() => match accepted {
                Ok(accepted) => accepted,
                Err(e) => {
                    // EMFILE and the like: back off instead of spinning
                    tracing::warn!(error = %e, "accept failed");
                    tokio::time::sleep(Duration::from_millis(50)).await;
                    continue;
                }
            },
        };
        let Ok(permit) = Arc::clone(&permits).try_acquire_owned() else {
            connections.spawn(refuse(stream));
            continue;
        };
        let _ = stream.set_nodelay(true);
        // the peer address goes into the audit trail
        let service = TowerToHyperService::new(router.clone().map_request(
            move |mut request: Request<hyper::body::Incoming>| {
                request
                    .extensions_mut()
                    .insert(ConnectInfo(super::tls::PeerAddr(peer)));
                request
            },
        ));
        let (token, acceptor) = (token.clone(), acceptor.clone());
        connections.spawn(async move {
            let _permit = permit;
            match acceptor {
                None => serve_connection(stream, service, limits, token).await,
                // the handshake runs on this connection's task, under its own
                // timeout: a silent client never stalls the accept loop
                Some(acceptor) => match super::tls::handshake(&acceptor, stream).await {
                    Some(tls) => serve_connection(tls, service, limits, token).await,
                    None => tracing::debug!(%peer, "TLS handshake failed or timed out"),
                },
            }
        });
    }
    drop(listener);
    let deadline = tokio::time::sleep(limits.drain);
    tokio::pin!(deadline);
    loop {
        tokio::select! {
            next = connections.join_next() => if next.is_none() { break },
            _ = &mut deadline => {
                tracing::warn!(open = connections.len(), "cutting connections still open after the drain period");
                connections.abort_all();
                while connections.join_next().await.is_some() {}
                break;
            }
        }
    }
    Ok(())
}

/// One HTTP/1 connection over `io` (plain or TLS), with the header-read
/// timeout, until it ends or `token` asks it to finish its request.
async fn serve_connection<I, S>(
    io: I,
    service: S,
    limits: ConnectionLimits,
    token: CancellationToken,
) where
    I: tokio::io::AsyncRead + tokio::io::AsyncWrite + Unpin + Send + 'static,
    S: hyper::service::Service<
            Request<hyper::body::Incoming>,
            Response = Response,
            Error = std::convert::Infallible,
        > + Send
        + 'static,
    S::Future: Send + 'static,
{
    let mut builder = hyper::server::conn::http1::Builder::new();
    builder
        .timer(TokioTimer::new())
        .header_read_timeout(limits.header_read_timeout);
    let connection = builder
        .serve_connection(TokioIo::new(io), service)
        .with_upgrades();
    tokio::pin!(connection);
    tokio::select! {
        result = connection.as_mut() => {
            if let Err(e) = result {
                tracing::debug!(error = %e, "connection ended with an error");
            }
        }
        _ = token.cancelled() => {
            connection.as_mut().graceful_shutdown();
            let _ = connection.await;
        }
    }
}

/// The body of the 503 sent to a connection over the cap.
fn over_capacity_response() -> Vec<u8> {
    let body = serde_json::to_vec(&Problem {
        kind: "urn:cardiofuse:problem:too-many-connections".into(),
        title: "Too many connections".into(),
        status: 503,
        detail: Some("the server holds its maximum of open connections; retry shortly".into()),
    })
    .unwrap_or_default();
    let mut out = format!(
        "HTTP/1.1 503 Service Unavailable\r\ncontent-type: application/problem+json\r\n\
         retry-after: 1\r\nconnection: close\r\ncontent-length: {}\r\n\r\n",
        body.len()
    )
    .into_bytes();
    out.extend_from_slice(&body);
    out
}

/// Answers a connection over the cap with 503 and closes it, never waiting
/// on the client for long.
async fn refuse(mut stream: TcpStream) {
    let reply = over_capacity_response();
    let _ = tokio::time::timeout(Duration::from_secs(1), async {
        stream.write_all(&reply).await?;
        stream.shutdown().await
    })
    .await;
}

/// The request-level settings of [`enforce`].
#[derive(Debug, Clone, Copy)]
pub struct RequestLimits {
    /// Whole request (body and handler).
    pub timeout: Duration,
    /// Bytes a body must deliver in each window (0: no minimum).
    pub min_bytes_per_window: u64,
    /// The window.
    pub window: Duration,
}

impl RequestLimits {
    /// The limits `config` sets.
    pub fn of(config: &Config) -> Self {
        let window = Duration::from_millis(config.body_rate_window_ms);
        RequestLimits {
            timeout: Duration::from_millis(config.request_timeout_ms),
            min_bytes_per_window: (config.min_body_rate as u128 * window.as_millis() / 1000)
                .try_into()
                .unwrap_or(u64::MAX),
            window,
        }
    }
}

/// Middleware: the whole-request timeout and the minimum body rate, both
/// answered `408` problem+json with `Connection: close`.
pub async fn enforce(
    State(limits): State<RequestLimits>,
    request: Request,
    next: Next,
) -> Response {
    let starved = Arc::new(AtomicBool::new(false));
    let request = if limits.min_bytes_per_window > 0 {
        let flag = Arc::clone(&starved);
        request.map(|body| Body::new(RateBody::new(body, limits, flag)))
    } else {
        request
    };
    match tokio::time::timeout(limits.timeout, next.run(request)).await {
        Ok(response) if !starved.load(Ordering::Relaxed) => response,
        Ok(_) => request_timeout(format!(
            "the request body arrived slower than {} bytes per {} ms",
            limits.min_bytes_per_window,
            limits.window.as_millis()
        )),
        Err(_) => request_timeout(format!(
            "the request took longer than {} ms",
            limits.timeout.as_millis()
        )),
    }
}

fn request_timeout(detail: String) -> Response {
    let mut r = problem_response(
        StatusCode::REQUEST_TIMEOUT,
        &Problem {
            kind: "urn:cardiofuse:problem:request-timeout".into(),
            title: "Request timeout".into(),
            status: 408,
            detail: Some(detail),
        },
    );
    r.headers_mut()
        .insert(header::CONNECTION, HeaderValue::from_static("close"));
    r
}

/// A request body that fails once a window passes with fewer than the
/// minimum bytes received (a slow-body client), setting `starved`.
struct RateBody {
    inner: Body,
    min_bytes: u64,
    window: Duration,
    in_window: u64,
    deadline: Pin<Box<Sleep>>,
    starved: Arc<AtomicBool>,
}

impl RateBody {
    fn new(inner: Body, limits: RequestLimits, starved: Arc<AtomicBool>) -> Self {
        RateBody {
            inner,
            min_bytes: limits.min_bytes_per_window,
            window: limits.window,
            in_window: 0,
            deadline: Box::pin(tokio::time::sleep(limits.window)),
            starved,
        }
    }

    /// At a window's end: too few bytes fails the body, else a new window starts.
    fn window_ended(&mut self) -> Result<(), axum::Error> {
        if self.in_window < self.min_bytes {
            self.starved.store(true, Ordering::Relaxed);
            return Err(axum::Error::new("request body below the minimum rate"));
        }
        self.in_window = 0;
        let next = Instant::now() + self.window;
        self.deadline.as_mut().reset(next);
        Ok(())
    }
}

impl HttpBody for RateBody {
    type Data = Bytes;
    type Error = axum::Error;

    fn poll_frame(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<Frame<Bytes>, axum::Error>>> {
        let this = &mut *self;
        match Pin::new(&mut this.inner).poll_frame(cx) {
            Poll::Ready(Some(Ok(frame))) => {
                if let Some(data) = frame.data_ref() {
                    this.in_window += data.len() as u64;
                }
                // a client dribbling a byte per poll still has its windows checked
                if this.deadline.is_elapsed() {
                    if let Err(e) = this.window_ended() {
                        return Poll::Ready(Some(Err(e)));
                    }
                }
                Poll::Ready(Some(Ok(frame)))
            }
            Poll::Ready(other) => Poll::Ready(other),
            Poll::Pending => {
                while this.deadline.as_mut().poll(cx).is_ready() {
                    if let Err(e) = this.window_ended() {
                        return Poll::Ready(Some(Err(e)));
                    }
                }
                Poll::Pending
            }
        }
    }

    fn is_end_stream(&self) -> bool {
        self.inner.is_end_stream()
    }

    fn size_hint(&self) -> SizeHint {
        self.inner.size_hint()
    }
}

/// The response to a handler panic: an opaque 500 problem (the panic message
/// is logged, never sent).
pub fn panic_response(panic: Box<dyn std::any::Any + Send + 'static>) -> Response {
    let message = panic
        .downcast_ref::<String>()
        .map(String::as_str)
        .or_else(|| panic.downcast_ref::<&str>().copied())
        .unwrap_or("(not a string)");
    tracing::error!(panic = %message, "a request handler panicked");
    problem_response(
        StatusCode::INTERNAL_SERVER_ERROR,
        &Problem {
            kind: "urn:cardiofuse:problem:internal".into(),
            title: "Internal server error".into(),
            status: 500,
            detail: Some(
                "an internal error occurred; it has been logged with this request's x-request-id"
                    .into(),
            ),
        },
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_over_capacity_reply_is_a_complete_http_response_with_retry_after() {
        let reply = over_capacity_response();
        let text = String::from_utf8(reply).unwrap();
        let (head, body) = text.split_once("\r\n\r\n").unwrap();
        assert!(head.starts_with("HTTP/1.1 503 "));
        assert!(head.contains("retry-after: 1"));
        assert!(head.contains(&format!("content-length: {}", body.len())));
        let p: serde_json::Value = serde_json::from_str(body).unwrap();
        assert_eq!(p["status"], 503);
    }

    #[tokio::test]
    async fn a_handler_panic_becomes_an_opaque_500_problem() {
        use tower::ServiceExt;
        let app = Router::new()
            .route(
                "/boom",
                axum::routing::get(|| async {
                    if std::hint::black_box(true) {
                        panic!("secret detail from /srv/cardiofuse");
                    }
                    "unreachable"
                }),
            )
            .layer(tower_http::catch_panic::CatchPanicLayer::custom(
                panic_response,
            ));
        let request = axum::http::Request::builder()
            .uri("/boom")
            .body(Body::empty())
            .unwrap();
        let r = app.oneshot(request).await.unwrap();
        assert_eq!(r.status(), StatusCode::INTERNAL_SERVER_ERROR);
        assert_eq!(
            r.headers()[header::CONTENT_TYPE],
            "application/problem+json"
        );
        let body = axum::body::to_bytes(r.into_body(), 1 << 16).await.unwrap();
        let text = String::from_utf8_lossy(&body);
        assert!(!text.contains("secret") && !text.contains("/srv"), "{text}");
    }

    #[test]
    fn the_body_rate_is_the_configured_rate_times_the_window() {
        let mut c = Config::with_data_dir("d", "127.0.0.1:0".parse().unwrap());
        c.min_body_rate = 1000;
        c.body_rate_window_ms = 2500;
        assert_eq!(RequestLimits::of(&c).min_bytes_per_window, 2500);
    }
}
