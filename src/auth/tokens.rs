//! Static API tokens (`--auth static`): made, listed and revoked by
//! `cardiofuse tokens`, looked up by the guard.
//!
//! A token is `cf_` + 32 random bytes (base64url). Only its SHA-256 is stored:
//! with 256 bits of entropy there is no dictionary to attack, so a slow
//! password hash would add latency to every request and no safety, and an
//! unsalted hash keeps the lookup one indexed equality.

use super::audit::{self, AuditEntry};
use super::{check_tenant, Role};
use crate::store::{Store, StoreError};
use base64::Engine;
use rand::RngCore;
use sha2::{Digest, Sha256};
use uuid::Uuid;

/// Prefix of every token (lets secret scanners recognise a leaked one).
pub const TOKEN_PREFIX: &str = "cf_";

/// A stored token, without its secret.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct TokenRecord {
    /// What `tokens revoke` names.
    pub id: Uuid,
    /// Its tenant.
    pub tenant: String,
    /// Its role.
    pub role: Role,
    /// Free text given at creation.
    pub label: Option<String>,
    /// Unix ms.
    pub created_at: i64,
    /// Unix ms, when revoked.
    pub revoked_at: Option<i64>,
}

/// The hex SHA-256 under which a token is stored.
pub fn token_hash(token: &str) -> String {
    hex::encode(Sha256::digest(token.as_bytes()))
}

/// A fresh token text (from the thread-local CSPRNG, seeded by the OS).
pub fn new_token() -> String {
    let mut bytes = [0u8; 32];
    rand::rng().fill_bytes(&mut bytes);
    format!(
        "{TOKEN_PREFIX}{}",
        base64::engine::general_purpose::URL_SAFE_NO_PAD.encode(bytes)
    )
}

#[derive(sqlx::FromRow)]
struct TokenRow {
    id: String,
    tenant: String,
    role: String,
    label: Option<String>,
    created_at: i64,
    revoked_at: Option<i64>,
}

impl TryFrom<TokenRow> for TokenRecord {
    type Error = StoreError;
    fn try_from(r: TokenRow) -> Result<Self, StoreError> {
        Ok(TokenRecord {
            id: Uuid::parse_str(&r.id).map_err(|e| StoreError::Malformed(format!("id: {e}")))?,
            role: Role::parse(&r.role)
                .ok_or_else(|| StoreError::Malformed(format!("role {}", r.role)))?,
            tenant: r.tenant,
            label: r.label,
            created_at: r.created_at,
            revoked_at: r.revoked_at,
        })
    }
}

/// Why a token could not be created.
#[derive(Debug, thiserror::Error)]
pub enum TokenError {
    /// The tenant name is not acceptable; choose another.
    #[error("{0}")]
    Tenant(String),
    /// The database failed.
    #[error(transparent)]
    Store(#[from] StoreError),
}

/// The audit row of a token change made by `actor` (from the command line).
fn token_audit(actor: &str, tenant: &str, action: &str, id: Uuid, now: i64) -> AuditEntry {
    AuditEntry {
        at: now,
        actor: actor.to_owned(),
        tenant: tenant.to_owned(),
        role: "admin".into(),
        action: action.to_owned(),
        resource: format!("token:{id}"),
        outcome: "allowed".into(),
        status: 0,
        request_id: "-".into(),
        client: "cli".into(),
    }
}

/// Creates a token (and its audit row, in the same transaction); returns its
/// record and the secret (shown once, never stored).
///
/// # Errors
/// [`TokenError`].
pub async fn create(
    store: &Store,
    actor: &str,
    tenant: &str,
    role: Role,
    label: Option<&str>,
    now: i64,
) -> Result<(TokenRecord, String), TokenError> {
    check_tenant(tenant).map_err(TokenError::Tenant)?;
    let token = new_token();
    let id = Uuid::now_v7();
    let mut tx = store
        .writer()
        .begin_with("BEGIN IMMEDIATE")
        .await
        .map_err(StoreError::from)?;
    sqlx::query(
        "INSERT INTO api_tokens (id, sha256, tenant, role, label, created_at) VALUES (?1, ?2, ?3, ?4, ?5, ?6)",
    )
    .bind(id.to_string())
    .bind(token_hash(&token))
    .bind(tenant)
    .bind(role.as_str())
    .bind(label)
    .bind(now)
    .execute(&mut *tx)
    .await
    .map_err(StoreError::from)?;
    audit::append(
        &mut tx,
        &token_audit(actor, tenant, "CLI tokens create", id, now),
    )
    .await?;
    tx.commit().await.map_err(StoreError::from)?;
    let record = TokenRecord {
        id,
        tenant: tenant.to_owned(),
        role,
        label: label.map(str::to_owned),
        created_at: now,
        revoked_at: None,
    };
    Ok((record, token))
}

/// Every token, oldest first (revoked ones included, marked).
///
/// # Errors
/// [`StoreError`].
pub async fn list(store: &Store) -> Result<Vec<TokenRecord>, StoreError> {
    let rows: Vec<TokenRow> = sqlx::query_as(
        "SELECT id, tenant, role, label, created_at, revoked_at FROM api_tokens ORDER BY id",
    )
    .fetch_all(store.reader())
    .await?;
    rows.into_iter().map(TokenRecord::try_from).collect()
}

/// Revokes a token (audited in the same transaction); `false` when no
/// unrevoked token has this id.
///
/// # Errors
/// [`StoreError`].
pub async fn revoke(store: &Store, actor: &str, id: Uuid, now: i64) -> Result<bool, StoreError> {
    let mut tx = store.writer().begin_with("BEGIN IMMEDIATE").await?;
    let tenant: Option<String> = sqlx::query_scalar(
        "UPDATE api_tokens SET revoked_at = ?2 WHERE id = ?1 AND revoked_at IS NULL RETURNING tenant",
    )
    .bind(id.to_string())
    .bind(now)
    .fetch_optional(&mut *tx)
    .await?;
    let Some(tenant) = tenant else {
        return Ok(false);
    };
    audit::append(
        &mut tx,
        &token_audit(actor, &tenant, "CLI tokens revoke", id, now),
    )
    .await?;
    tx.commit().await?;
    Ok(true)
}

/// The live token with this secret, if any.
///
/// # Errors
/// [`StoreError`].
pub async fn lookup(store: &Store, token: &str) -> Result<Option<TokenRecord>, StoreError> {
    let row: Option<TokenRow> = sqlx::query_as(
        "SELECT id, tenant, role, label, created_at, revoked_at FROM api_tokens
         WHERE sha256 = ?1 AND revoked_at IS NULL",
    )
    .bind(token_hash(token))
    .fetch_optional(store.reader())
    .await?;
    row.map(TokenRecord::try_from).transpose()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tokens_are_distinct_and_carry_256_bits() {
        let a = new_token();
        let b = new_token();
        assert_ne!(a, b);
        assert!(a.starts_with(TOKEN_PREFIX));
        let raw = base64::engine::general_purpose::URL_SAFE_NO_PAD
            .decode(&a[TOKEN_PREFIX.len()..])
            .unwrap();
        assert_eq!(raw.len(), 32);
        assert_eq!(token_hash(&a).len(), 64);
        assert_ne!(token_hash(&a), token_hash(&b));
    }

    #[tokio::test]
    async fn a_revoked_token_no_longer_authenticates() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(dir.path(), &dir.path().join("db"))
            .await
            .unwrap();
        let (rec, secret) = create(
            &store,
            "cli:test",
            "ward-1",
            Role::Reader,
            Some("router"),
            1,
        )
        .await
        .unwrap();
        assert_eq!(lookup(&store, &secret).await.unwrap().unwrap().id, rec.id);
        assert!(lookup(&store, "cf_guess").await.unwrap().is_none());
        assert!(revoke(&store, "cli:test", rec.id, 2).await.unwrap());
        assert!(!revoke(&store, "cli:test", rec.id, 3).await.unwrap());
        assert!(lookup(&store, &secret).await.unwrap().is_none());
        let all = list(&store).await.unwrap();
        assert_eq!(all.len(), 1);
        assert_eq!(all[0].revoked_at, Some(2));
        assert!(create(&store, "cli:test", "a b", Role::Admin, None, 4)
            .await
            .is_err());
        // both changes are in the audit trail, chained
        let report = audit::verify(&store).await.unwrap();
        assert_eq!(report.rows, 2);
        assert!(report.is_intact());
    }
}
