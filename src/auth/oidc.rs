//! `--auth oidc`: bearer JWTs from the hospital's OpenID provider, validated
//! as a resource server with `jsonwebtoken` (signature, `iss`, `aud`, `exp`,
//! `nbf` with clock skew). Only RS256 and ES256 are accepted; `alg: none`
//! and HMAC tokens are refused before any key is looked at.
//!
//! Keys come from a JWKS file, a JWKS URL, or the issuer's discovery
//! document. They are cached; a token naming an unknown `kid` refreshes the
//! cache once (at most every `--oidc-refresh-min-ms`), which is how a key
//! rotation at the provider is picked up without a restart.

use super::{check_tenant, AuthSettings, Principal, Role};
use jsonwebtoken::jwk::{AlgorithmParameters, Jwk, JwkSet};
use jsonwebtoken::{Algorithm, DecodingKey, Validation};
use std::path::PathBuf;
use std::time::{Duration, Instant};
use tokio::sync::RwLock;

/// Why a bearer token was refused (the 401's detail; never echoes the token).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum OidcError {
    /// Not a JWT, or its header is unreadable (`alg: none` lands here too).
    #[error("the bearer token is not a signed JWT: {0}")]
    Malformed(String),
    /// A JWT signed with an algorithm other than RS256/ES256.
    #[error("algorithm {0} is not accepted (RS256 or ES256 only)")]
    Algorithm(String),
    /// No key of the provider verifies it.
    #[error("no key of the identity provider matches the token (kid {0})")]
    UnknownKey(String),
    /// Signature, issuer, audience or time checks failed.
    #[error("the token is not valid: {0}")]
    Invalid(String),
    /// The tenant or role claim is missing or unusable.
    #[error("{0}")]
    Claims(String),
    /// The provider's keys could not be fetched; the caller may retry.
    #[error("the identity provider's keys are unavailable: {0}")]
    Keys(String),
}

#[derive(Debug, Clone)]
enum KeySource {
    File(PathBuf),
    Url(String),
    Discovery(String),
}

#[derive(Debug, Default)]
struct KeyCache {
    keys: Vec<Jwk>,
    fetched: Option<Instant>,
}

/// Validates bearer JWTs; shared by every request.
#[derive(Debug)]
pub struct OidcVerifier {
    issuer: String,
    audience: String,
    tenant_claim: String,
    role_claim: String,
    skew_s: u64,
    refresh_min: Duration,
    source: KeySource,
    http: reqwest::Client,
    cache: RwLock<KeyCache>,
}

impl OidcVerifier {
    /// Builds from the `serve` settings (validated: issuer and audience present).
    ///
    /// # Errors
    /// When the settings lack issuer or audience, or the HTTP client cannot be built.
    pub fn new(s: &AuthSettings) -> Result<Self, String> {
        let issuer = s.oidc_issuer.clone().ok_or("--oidc-issuer is required")?;
        let audience = s
            .oidc_audience
            .clone()
            .ok_or("--oidc-audience is required")?;
        let source = match (&s.oidc_jwks_file, &s.oidc_jwks_url) {
            (Some(f), _) => KeySource::File(f.clone()),
            (None, Some(u)) => KeySource::Url(u.clone()),
            (None, None) => KeySource::Discovery(issuer.clone()),
        };
        let http = reqwest::Client::builder()
            .timeout(Duration::from_secs(10))
            .build()
            .map_err(|e| format!("OIDC HTTP client: {e}"))?;
        Ok(OidcVerifier {
            issuer,
            audience,
            tenant_claim: s.oidc_tenant_claim.clone(),
            role_claim: s.oidc_role_claim.clone(),
            skew_s: s.oidc_clock_skew_s,
            refresh_min: Duration::from_millis(s.oidc_refresh_min_ms),
            source,
            http,
            cache: RwLock::new(KeyCache::default()),
        })
    }

    async fn get_json(&self, url: &str) -> Result<serde_json::Value, OidcError> {
        let r = self
            .http
            .get(url)
            .send()
            .await
            .map_err(|e| OidcError::Keys(format!("GET {url}: {e}")))?;
        if !r.status().is_success() {
            return Err(OidcError::Keys(format!("GET {url}: HTTP {}", r.status())));
        }
        r.json()
            .await
            .map_err(|e| OidcError::Keys(format!("GET {url}: {e}")))
    }

    async fn fetch_keys(&self) -> Result<Vec<Jwk>, OidcError> {
        let value = match &self.source {
            KeySource::File(p) => {
                let text = tokio::fs::read_to_string(p)
                    .await
                    .map_err(|e| OidcError::Keys(format!("{}: {e}", p.display())))?;
                serde_json::from_str(&text)
                    .map_err(|e| OidcError::Keys(format!("{}: {e}", p.display())))?
            }
            KeySource::Url(u) => self.get_json(u).await?,
            KeySource::Discovery(issuer) => {
                let url = format!(
                    "{}/.well-known/openid-configuration",
                    issuer.trim_end_matches('/')
                );
                let doc = self.get_json(&url).await?;
                if doc.get("issuer").and_then(|v| v.as_str()) != Some(issuer.as_str()) {
                    return Err(OidcError::Keys(format!(
                        "the discovery document at {url} names another issuer"
                    )));
                }
                let jwks = doc
                    .get("jwks_uri")
                    .and_then(|v| v.as_str())
                    .ok_or_else(|| {
                        OidcError::Keys(format!("the discovery document at {url} has no jwks_uri"))
                    })?;
                self.get_json(jwks).await?
            }
        };
        // keys of a type jsonwebtoken cannot read are skipped, not fatal
        let keys = value
            .get("keys")
            .and_then(|k| k.as_array())
            .ok_or_else(|| OidcError::Keys("the JWKS has no `keys` array".into()))?;
        Ok(keys
            .iter()
            .filter_map(|k| serde_json::from_value::<Jwk>(k.clone()).ok())
            .collect())
    }

    /// Refreshes the cache unless it was refreshed within the minimum interval.
    async fn refresh(&self, force: bool) -> Result<(), OidcError> {
        let mut cache = self.cache.write().await;
        let recent = cache
            .fetched
            .is_some_and(|t| t.elapsed() < self.refresh_min);
        if recent && (force || !cache.keys.is_empty()) {
            return Ok(());
        }
        cache.keys = self.fetch_keys().await?;
        cache.fetched = Some(Instant::now());
        Ok(())
    }

    /// Loads the keys once at start (a wrong JWKS source fails loudly early).
    ///
    /// # Errors
    /// [`OidcError::Keys`].
    pub async fn prime(&self) -> Result<usize, OidcError> {
        self.refresh(false).await?;
        Ok(self.cache.read().await.keys.len())
    }

    async fn candidates(&self, kid: Option<&str>, alg: Algorithm) -> Vec<Jwk> {
        let cache = self.cache.read().await;
        cache
            .keys
            .iter()
            .filter(|k| match kid {
                Some(kid) => k.common.key_id.as_deref() == Some(kid),
                None => true,
            })
            .filter(|k| key_fits(k, alg))
            .cloned()
            .collect()
    }

    /// Validates a bearer JWT and maps its claims to a principal.
    ///
    /// # Errors
    /// [`OidcError`] saying why it was refused.
    pub async fn verify(&self, token: &str) -> Result<Principal, OidcError> {
        let header =
            jsonwebtoken::decode_header(token).map_err(|e| OidcError::Malformed(e.to_string()))?;
        if !matches!(header.alg, Algorithm::RS256 | Algorithm::ES256) {
            return Err(OidcError::Algorithm(format!("{:?}", header.alg)));
        }
        let kid = header.kid.as_deref();
        let mut keys = self.candidates(kid, header.alg).await;
        if keys.is_empty() {
            // a rotation at the provider: look again (rate-limited)
            self.refresh(true).await?;
            keys = self.candidates(kid, header.alg).await;
        }
        if keys.is_empty() {
            return Err(OidcError::UnknownKey(kid.unwrap_or("none").to_owned()));
        }
        let mut validation = Validation::new(header.alg);
        validation.set_issuer(&[&self.issuer]);
        validation.set_audience(&[&self.audience]);
        validation.set_required_spec_claims(&["exp", "iss", "aud", "sub"]);
        validation.validate_nbf = true;
        validation.leeway = self.skew_s;
        let mut last = None;
        for k in &keys {
            let key = match DecodingKey::from_jwk(k) {
                Ok(key) => key,
                Err(e) => {
                    last = Some(e.to_string());
                    continue;
                }
            };
            match jsonwebtoken::decode::<serde_json::Value>(token, &key, &validation) {
                Ok(data) => return self.principal(&data.claims),
                Err(e) => last = Some(e.to_string()),
            }
        }
        Err(OidcError::Invalid(last.unwrap_or_default()))
    }

    fn principal(&self, claims: &serde_json::Value) -> Result<Principal, OidcError> {
        let sub = claims
            .get("sub")
            .and_then(|v| v.as_str())
            .ok_or_else(|| OidcError::Claims("the token has no `sub`".into()))?;
        let tenant = claims
            .get(&self.tenant_claim)
            .and_then(|v| v.as_str())
            .ok_or_else(|| {
                OidcError::Claims(format!(
                    "the token has no string claim `{}` naming the tenant",
                    self.tenant_claim
                ))
            })?;
        check_tenant(tenant).map_err(OidcError::Claims)?;
        let role = match claims.get(&self.role_claim) {
            Some(serde_json::Value::String(s)) => Role::parse(s),
            Some(serde_json::Value::Array(a)) => a
                .iter()
                .filter_map(|v| v.as_str().and_then(Role::parse))
                .max(),
            _ => None,
        }
        .ok_or_else(|| {
            OidcError::Claims(format!(
                "the token's claim `{}` names none of reader, submitter, admin",
                self.role_claim
            ))
        })?;
        Ok(Principal {
            actor: format!("oidc:{}", sub.chars().take(128).collect::<String>()),
            tenant: tenant.to_owned(),
            role,
        })
    }
}

/// Whether a JWK can verify `alg` (RSA for RS256, P-256 for ES256).
fn key_fits(k: &Jwk, alg: Algorithm) -> bool {
    match (&k.algorithm, alg) {
        (AlgorithmParameters::RSA(_), Algorithm::RS256) => true,
        (AlgorithmParameters::EllipticCurve(ec), Algorithm::ES256) => {
            ec.curve == jsonwebtoken::jwk::EllipticCurve::P256
        }
        _ => false,
    }
}

/// A JWKS as `jsonwebtoken` reads it (re-exported for tests and tools).
pub type KeySet = JwkSet;
