//! Access control (issue 18): who is calling ([`Principal`]), how that is
//! established (`--auth none|static|oidc`), what each role may do
//! ([`policy`]), and the hash-chained audit trail ([`audit`]).
//!
//! This is part of the async edge beside `service/`: the domain core never
//! sees a principal. Every route except `/healthz` and `/readyz` goes through
//! [`middleware::guard`], which authenticates, checks the role the route
//! needs, hides other tenants' resources (404) and writes the audit row.

pub mod audit;
pub mod cli;
pub mod middleware;
pub mod oidc;
pub mod policy;
pub mod quota;
pub mod tokens;

use clap::{Args, ValueEnum};
use std::path::PathBuf;

/// The tenant `--auth none` serves, and the one rows written before tenancy belong to.
pub const DEFAULT_TENANT: &str = "default";

/// How requests are authenticated.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum, Default)]
pub enum AuthMode {
    /// No authentication: every caller is an admin of tenant `default`.
    /// Allowed only on a loopback bind unless `--insecure-allow-no-auth`.
    #[default]
    None,
    /// API tokens made with `cardiofuse tokens create` (stored as SHA-256).
    Static,
    /// Bearer JWTs from an OpenID provider, validated as a resource server.
    Oidc,
}

/// What a caller may do; each role includes the ones below it.
#[derive(
    Debug,
    Clone,
    Copy,
    PartialEq,
    Eq,
    PartialOrd,
    Ord,
    Hash,
    ValueEnum,
    serde::Serialize,
    serde::Deserialize,
    utoipa::ToSchema,
)]
#[serde(rename_all = "lowercase")]
pub enum Role {
    /// Reads its tenant's studies, jobs and artifacts.
    Reader,
    /// Also uploads, submits, cancels and deletes its tenant's resources.
    Submitter,
    /// Also reads the audit trail, every tenant's usage and `/metrics`.
    Admin,
}

impl Role {
    /// The stored and claimed name.
    pub fn as_str(self) -> &'static str {
        match self {
            Role::Reader => "reader",
            Role::Submitter => "submitter",
            Role::Admin => "admin",
        }
    }

    /// Parses a stored or claimed name (exact, lower case).
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "reader" => Some(Role::Reader),
            "submitter" => Some(Role::Submitter),
            "admin" => Some(Role::Admin),
            _ => None,
        }
    }
}

/// An authenticated caller, put in the request's extensions by the guard.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Principal {
    /// Who: `token:<id>`, `oidc:<sub>` or `anonymous`.
    pub actor: String,
    /// The tenant whose resources it sees.
    pub tenant: String,
    /// What it may do.
    pub role: Role,
}

impl Principal {
    /// The caller of `--auth none`.
    pub fn anonymous() -> Self {
        Principal {
            actor: "anonymous".into(),
            tenant: DEFAULT_TENANT.into(),
            role: Role::Admin,
        }
    }
}

/// Checks a tenant name: 1–64 of `A-Z a-z 0-9 . _ -` (it appears in paths and logs).
///
/// # Errors
/// The reason, to show the operator.
pub fn check_tenant(t: &str) -> Result<(), String> {
    let ok = !t.is_empty()
        && t.len() <= 64
        && t.bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'.' || b == b'_' || b == b'-');
    if ok {
        Ok(())
    } else {
        Err(format!(
            "tenant `{}` must be 1-64 characters of A-Z a-z 0-9 . _ -",
            t.chars().take(80).collect::<String>()
        ))
    }
}

/// The `serve` settings of authentication (flattened into [`crate::config::Config`]).
#[derive(Debug, Clone, Args)]
pub struct AuthSettings {
    /// How requests are authenticated: `none` (loopback only), `static` API
    /// tokens (`cardiofuse tokens`), or `oidc` bearer JWTs.
    #[arg(long = "auth", env = "CARDIOFUSE_AUTH", value_enum, default_value_t = AuthMode::None)]
    pub mode: AuthMode,

    /// Allow `--auth none` on a non-loopback address (anyone who can reach the port is an admin).
    #[arg(long, env = "CARDIOFUSE_INSECURE_ALLOW_NO_AUTH")]
    pub insecure_allow_no_auth: bool,

    /// OIDC: the issuer (`iss`) tokens must carry; also where discovery looks
    /// (`<issuer>/.well-known/openid-configuration`) when no JWKS is given.
    #[arg(long, env = "CARDIOFUSE_OIDC_ISSUER")]
    pub oidc_issuer: Option<String>,

    /// OIDC: the audience (`aud`) tokens must carry, e.g. `cardiofuse`.
    #[arg(long, env = "CARDIOFUSE_OIDC_AUDIENCE")]
    pub oidc_audience: Option<String>,

    /// OIDC: the provider's JWKS URL (instead of discovery).
    #[arg(long, env = "CARDIOFUSE_OIDC_JWKS_URL")]
    pub oidc_jwks_url: Option<String>,

    /// OIDC: a JWKS file (instead of discovery; re-read on an unknown `kid`).
    #[arg(long, env = "CARDIOFUSE_OIDC_JWKS_FILE")]
    pub oidc_jwks_file: Option<PathBuf>,

    /// OIDC: the claim naming the caller's tenant.
    #[arg(long, env = "CARDIOFUSE_OIDC_TENANT_CLAIM", default_value = "tenant")]
    pub oidc_tenant_claim: String,

    /// OIDC: the claim naming the caller's role (a string or an array; the highest of
    /// `reader`, `submitter`, `admin` found counts).
    #[arg(long, env = "CARDIOFUSE_OIDC_ROLE_CLAIM", default_value = "roles")]
    pub oidc_role_claim: String,

    /// OIDC: clock skew tolerated on `exp` and `nbf`, seconds.
    #[arg(long, env = "CARDIOFUSE_OIDC_CLOCK_SKEW_S", default_value_t = 60)]
    pub oidc_clock_skew_s: u64,

    /// OIDC: least time between two key refreshes forced by unknown `kid`s, ms
    /// (bounds what a flood of forged tokens can make the provider serve).
    #[arg(long, env = "CARDIOFUSE_OIDC_REFRESH_MIN_MS", default_value_t = 10_000)]
    pub oidc_refresh_min_ms: u64,

    /// Keep the uploaded raw files (`studies/<id>/input-NNNN`, DICOM with full
    /// patient headers) after they were decoded; by default they are deleted
    /// once the canonical volume is written.
    #[arg(long, env = "CARDIOFUSE_KEEP_RAW_INPUTS")]
    pub keep_raw_inputs: bool,

    /// Delete studies (with the jobs made from them), finished jobs and failed
    /// imports older than this many days, with their files; 0 keeps everything.
    /// Checked at start and then hourly.
    #[arg(long, env = "CARDIOFUSE_RETENTION_DAYS", default_value_t = 0)]
    pub retention_days: u32,

    /// Serve HTTPS with this PEM certificate chain (with `--tls-key`), for
    /// deployments without a TLS-terminating ingress.
    #[arg(long, env = "CARDIOFUSE_TLS_CERT")]
    pub tls_cert: Option<PathBuf>,

    /// The PEM private key of `--tls-cert`.
    #[arg(long, env = "CARDIOFUSE_TLS_KEY")]
    pub tls_key: Option<PathBuf>,
}

impl AuthSettings {
    /// Checks the combinations clap cannot.
    ///
    /// # Errors
    /// A message naming the flags to change.
    pub fn validate(&self, bind: std::net::SocketAddr) -> Result<(), String> {
        if self.tls_cert.is_some() != self.tls_key.is_some() {
            return Err("give both --tls-cert and --tls-key, or neither".into());
        }
        match self.mode {
            AuthMode::None => {
                if !bind.ip().is_loopback() && !self.insecure_allow_no_auth {
                    return Err(format!(
                        "--auth none on {bind} would let anyone who reaches the port read and delete every study; \
                         bind to 127.0.0.1, choose --auth static|oidc, or pass --insecure-allow-no-auth"
                    ));
                }
            }
            AuthMode::Static => {}
            AuthMode::Oidc => {
                if self.oidc_issuer.is_none() {
                    return Err("--auth oidc needs --oidc-issuer".into());
                }
                if self.oidc_audience.is_none() {
                    return Err("--auth oidc needs --oidc-audience".into());
                }
                if self.oidc_jwks_url.is_some() && self.oidc_jwks_file.is_some() {
                    return Err("give one of --oidc-jwks-url and --oidc-jwks-file".into());
                }
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn roles_are_ordered_reader_submitter_admin() {
        assert!(Role::Reader < Role::Submitter && Role::Submitter < Role::Admin);
        for r in [Role::Reader, Role::Submitter, Role::Admin] {
            assert_eq!(Role::parse(r.as_str()), Some(r));
        }
        assert_eq!(Role::parse("Admin"), None);
    }

    #[test]
    fn tenant_names_are_restricted() {
        assert!(check_tenant("ward-7.cardio_2").is_ok());
        assert!(check_tenant("").is_err());
        assert!(check_tenant("a/b").is_err());
        assert!(check_tenant(&"x".repeat(65)).is_err());
    }
}
