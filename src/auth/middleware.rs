//! The guard every request passes (a layer over the whole router, so it runs
//! after routing and sees the matched route template).
//!
//! In order: public probes pass; the caller is authenticated (401 with
//! `WWW-Authenticate`); its role is checked against the route's rule (403);
//! a `{id}` naming another tenant's study or job is answered exactly like a
//! missing one (404); the [`Principal`] is put in the request's extensions
//! for the handlers; and the outcome is written to the audit trail. A
//! patient-data response whose audit row cannot be written is replaced by a
//! 500: no unaudited access.

use super::audit::{self, AuditEntry};
use super::oidc::{OidcError, OidcVerifier};
use super::policy::{self, Owned};
use super::{tokens, AuthMode, AuthSettings, Principal};
use crate::service::error::AppError;
use crate::service::AppState;
use crate::store::clock::now_ms;
use crate::store::Store;
use crate::telemetry::REQUEST_ID_HEADER;
use axum::extract::{ConnectInfo, MatchedPath, Request, State};
use axum::http::{header, HeaderValue, StatusCode};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use base64::Engine;

/// How this server authenticates, built once at start.
#[derive(Debug)]
pub enum Authenticator {
    /// `--auth none`: everyone is [`Principal::anonymous`].
    None,
    /// `--auth static`: tokens in `api_tokens`.
    Static,
    /// `--auth oidc`.
    Oidc(Box<OidcVerifier>),
}

impl Authenticator {
    /// Builds from the settings; for OIDC, loads the provider's keys once so a
    /// wrong JWKS source fails at start.
    ///
    /// # Errors
    /// A message naming the flag to change.
    pub async fn build(s: &AuthSettings) -> Result<Self, String> {
        Ok(match s.mode {
            AuthMode::None => Authenticator::None,
            AuthMode::Static => Authenticator::Static,
            AuthMode::Oidc => {
                let v = OidcVerifier::new(s)?;
                let n = v.prime().await.map_err(|e| e.to_string())?;
                tracing::info!(keys = n, "OIDC keys loaded");
                Authenticator::Oidc(Box::new(v))
            }
        })
    }
}

/// What the audit row of this request says besides the outcome.
struct Context {
    action: String,
    resource: String,
    request_id: String,
    client: String,
}

impl Context {
    fn entry(&self, p: Option<&Principal>, outcome: &str, status: StatusCode) -> AuditEntry {
        AuditEntry {
            at: now_ms(),
            actor: p.map_or("-".into(), |p| p.actor.clone()),
            tenant: p.map_or("-".into(), |p| p.tenant.clone()),
            role: p.map_or("-".into(), |p| p.role.as_str().into()),
            action: self.action.clone(),
            resource: self.resource.clone(),
            outcome: outcome.into(),
            status: status.as_u16(),
            request_id: self.request_id.clone(),
            client: self.client.clone(),
        }
    }
}

fn is_docs(template: Option<&str>) -> bool {
    template.is_some_and(|t| t == "/openapi.json" || t == "/docs" || t.starts_with("/docs/"))
}

/// The credential the request carries: a bearer token, or (for the docs
/// pages only, which a browser opens without a script) the password of HTTP
/// Basic authentication.
fn credential(req: &Request, docs: bool) -> Option<String> {
    let value = req.headers().get(header::AUTHORIZATION)?.to_str().ok()?;
    let (scheme, rest) = value.split_once(' ')?;
    if scheme.eq_ignore_ascii_case("bearer") {
        return Some(rest.trim().to_owned());
    }
    if docs && scheme.eq_ignore_ascii_case("basic") {
        let raw = base64::engine::general_purpose::STANDARD
            .decode(rest.trim())
            .ok()?;
        let text = String::from_utf8(raw).ok()?;
        return text.split_once(':').map(|(_, pw)| pw.to_owned());
    }
    None
}

/// `credential` is read from the request beforehand: a `&Request` held across
/// an await would make the middleware's future not `Send` (the body is not `Sync`).
/// Why a request could not be authenticated.
#[derive(Debug)]
enum AuthFailure {
    /// The credential is missing or refused: 401, detail for the caller.
    Refused(String),
    /// The credential could not be checked (token store or identity
    /// provider unreachable): 503 with Retry-After, since the caller's
    /// credential may well be good.
    Unavailable(&'static str),
}

async fn authenticate(
    state: &AppState,
    credential: Option<String>,
) -> Result<Principal, AuthFailure> {
    let required = || AuthFailure::Refused("a bearer token is required".into());
    match state.auth.as_ref() {
        Authenticator::None => Ok(Principal::anonymous()),
        Authenticator::Static => {
            let token = credential.ok_or_else(required)?;
            match tokens::lookup(&state.store, &token).await {
                Ok(Some(t)) => Ok(Principal {
                    actor: format!("token:{}", t.id),
                    tenant: t.tenant,
                    role: t.role,
                }),
                Ok(None) => Err(AuthFailure::Refused(
                    "the token is unknown or revoked".into(),
                )),
                Err(e) => {
                    tracing::error!(error = %e, "token lookup failed");
                    Err(AuthFailure::Unavailable(
                        "the token could not be checked right now; retry shortly",
                    ))
                }
            }
        }
        Authenticator::Oidc(v) => {
            let token = credential.ok_or_else(required)?;
            v.verify(&token).await.map_err(|e| match e {
                OidcError::Keys(_) => {
                    tracing::error!(error = %e, "fetching the identity provider's keys failed");
                    AuthFailure::Unavailable(
                        "the identity provider's keys could not be fetched; retry shortly",
                    )
                }
                refused => AuthFailure::Refused(refused.to_string()),
            })
        }
    }
}

/// The tenant owning the study or job `id`, if it exists.
async fn owner(
    store: &Store,
    what: Owned,
    id: &str,
) -> Result<Option<String>, crate::store::StoreError> {
    let sql = match what {
        Owned::Study => {
            "SELECT tenant FROM studies WHERE id = ?1 UNION ALL SELECT tenant FROM study_imports WHERE id = ?1 LIMIT 1"
        }
        Owned::Job => "SELECT tenant FROM jobs WHERE id = ?1",
    };
    Ok(sqlx::query_scalar(sql)
        .bind(id)
        .fetch_optional(store.reader())
        .await?)
}

fn unauthorized(detail: &str, docs: bool) -> Response {
    let mut r = AppError::client(
        StatusCode::UNAUTHORIZED,
        "unauthenticated",
        "Authentication required",
        format!("{detail}; send `Authorization: Bearer <token>`"),
    )
    .into_response();
    let challenge = if docs {
        r#"Basic realm="cardiofuse", charset="UTF-8""#
    } else {
        r#"Bearer realm="cardiofuse""#
    };
    r.headers_mut().insert(
        header::WWW_AUTHENTICATE,
        HeaderValue::from_static(challenge),
    );
    r
}

async fn audit_refusal(state: &AppState, entry: AuditEntry) {
    if let Err(e) = audit::record(&state.store, &entry).await {
        tracing::error!(error = %e, "writing the audit row of a refused request failed");
    }
}

/// The 429 of an upload over its tenant's stored-bytes or upload-rate quota.
async fn upload_quota(
    state: &AppState,
    p: &Principal,
    method: &axum::http::Method,
    template: Option<&str>,
) -> Option<Response> {
    let upload = method == axum::http::Method::POST
        && matches!(
            template,
            Some("/v1/studies" | "/dicom-web/studies" | "/dicom-web/studies/{study}")
        );
    if !upload {
        return None;
    }
    let q = &state.config.quotas;
    if q.quota_stored_bytes > 0 {
        match state.store.tenant_stored_bytes(&p.tenant).await {
            Ok(used) if used >= q.quota_stored_bytes => {
                return Some(super::quota::too_many(
                    format!(
                        "the tenant holds {used} bytes, its quota is {} (--quota-stored-bytes); delete studies or jobs",
                        q.quota_stored_bytes
                    ),
                    std::time::Duration::from_secs(3600),
                ))
            }
            Ok(_) => {}
            Err(e) => return Some(AppError::from(e).into_response()),
        }
    }
    if let Err(wait) = state.upload_rate.take(
        &p.tenant,
        q.quota_uploads_per_minute,
        std::time::Instant::now(),
    ) {
        return Some(super::quota::too_many(
            format!(
                "the tenant may start {} uploads a minute (--quota-uploads-per-minute)",
                q.quota_uploads_per_minute
            ),
            wait,
        ));
    }
    None
}

/// The middleware (see the module docs).
pub async fn guard(State(state): State<AppState>, mut req: Request, next: Next) -> Response {
    let template = req
        .extensions()
        .get::<MatchedPath>()
        .map(|p| p.as_str().to_owned());
    let rule = policy::rule_for(req.method(), template.as_deref());
    let Some(need) = rule.role else {
        return next.run(req).await;
    };
    let docs = is_docs(template.as_deref());
    let ctx = Context {
        action: format!(
            "{} {}",
            req.method(),
            template.as_deref().unwrap_or("(unmatched)")
        ),
        resource: req.uri().path().chars().take(512).collect(),
        request_id: req
            .headers()
            .get(REQUEST_ID_HEADER)
            .and_then(|v| v.to_str().ok())
            .unwrap_or("-")
            .to_owned(),
        client: req
            .extensions()
            .get::<ConnectInfo<crate::service::tls::PeerAddr>>()
            .map_or_else(|| "-".to_owned(), |c| c.0 .0.to_string()),
    };
    let presented = credential(&req, docs);
    let principal = match authenticate(&state, presented).await {
        Ok(p) => p,
        Err(AuthFailure::Refused(why)) => {
            audit_refusal(&state, ctx.entry(None, "denied", StatusCode::UNAUTHORIZED)).await;
            return unauthorized(&why, docs);
        }
        Err(AuthFailure::Unavailable(why)) => {
            let status = StatusCode::SERVICE_UNAVAILABLE;
            audit_refusal(&state, ctx.entry(None, "failed", status)).await;
            return AppError::unavailable(why)
                .with_retry_after(5)
                .into_response();
        }
    };
    if principal.role < need {
        audit_refusal(
            &state,
            ctx.entry(Some(&principal), "denied", StatusCode::FORBIDDEN),
        )
        .await;
        return AppError::client(
            StatusCode::FORBIDDEN,
            "forbidden",
            "Forbidden",
            format!(
                "this needs the role {} or above; the caller is {}",
                need.as_str(),
                principal.role.as_str()
            ),
        )
        .into_response();
    }
    if let Some(what) = rule.owned {
        // both owned templates are /v1/<kind>/{id}…: the id is the fourth segment
        if let Some(id) = ctx.resource.split('/').nth(3).filter(|s| !s.is_empty()) {
            match owner(&state.store, what, id).await {
                Ok(Some(t)) if t != principal.tenant => {
                    audit_refusal(
                        &state,
                        ctx.entry(Some(&principal), "denied", StatusCode::NOT_FOUND),
                    )
                    .await;
                    let kind = match what {
                        Owned::Study => "study",
                        Owned::Job => "job",
                    };
                    return AppError::not_found(kind, id).into_response();
                }
                Ok(_) => {}
                Err(e) => return AppError::from(e).into_response(),
            }
        }
    }
    if let Some(refused) = upload_quota(&state, &principal, req.method(), template.as_deref()).await
    {
        audit_refusal(
            &state,
            ctx.entry(Some(&principal), "denied", refused.status()),
        )
        .await;
        return refused;
    }
    req.extensions_mut().insert(principal.clone());
    let response = next.run(req).await;
    if rule.audited {
        let status = response.status();
        let outcome = if status.is_client_error() || status.is_server_error() {
            "failed"
        } else {
            "allowed"
        };
        if let Err(e) =
            audit::record(&state.store, &ctx.entry(Some(&principal), outcome, status)).await
        {
            // fail closed: patient data is not handed out unaudited
            return AppError::internal(format!("writing the audit row failed: {e}"))
                .into_response();
        }
    }
    response
}

#[cfg(test)]
mod tests {
    use super::*;

    fn req(auth: &str) -> Request {
        Request::builder()
            .header(header::AUTHORIZATION, auth)
            .body(axum::body::Body::empty())
            .unwrap()
    }

    #[test]
    fn bearer_everywhere_basic_only_on_the_docs() {
        assert_eq!(
            credential(&req("Bearer abc"), false).as_deref(),
            Some("abc")
        );
        assert_eq!(
            credential(&req("bearer abc "), true).as_deref(),
            Some("abc")
        );
        // "user:cf_x"
        let basic = format!(
            "Basic {}",
            base64::engine::general_purpose::STANDARD.encode("user:cf_x")
        );
        assert_eq!(credential(&req(&basic), true).as_deref(), Some("cf_x"));
        assert_eq!(credential(&req(&basic), false), None);
        assert_eq!(credential(&req("Token abc"), false), None);
    }
}
