//! The audit trail: one row per access to patient data and per refused
//! request, append-only (triggers refuse UPDATE and DELETE) and hash-chained:
//! each row's `hash` is the SHA-256 of the previous row's hash and this row's
//! fields, so [`verify`] finds an edited row (its hash no longer matches), a
//! deleted row (a gap in `seq`, or a `prev_hash` that names another row) and
//! a cut tail (the last `seq` is behind SQLite's AUTOINCREMENT counter).
//! Export [`VerifyReport::head`] elsewhere to anchor the chain against a
//! rewrite of the whole table.

use crate::store::{Store, StoreError};
use sha2::{Digest, Sha256};
use sqlx::{Sqlite, Transaction};

/// `prev_hash` of the first row.
pub const GENESIS: &str = "0000000000000000000000000000000000000000000000000000000000000000";

/// What happened, before it is chained.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct AuditEntry {
    /// Unix ms.
    pub at: i64,
    /// `token:<id>`, `oidc:<sub>`, `anonymous`, or `-` when unauthenticated.
    pub actor: String,
    /// The actor's tenant (`-` when unauthenticated).
    pub tenant: String,
    /// The actor's role (`-` when unauthenticated).
    pub role: String,
    /// `METHOD /route/{template}`.
    pub action: String,
    /// The request path (ids only; the query string is never recorded).
    pub resource: String,
    /// `allowed` (2xx/3xx), `denied` (401/403/404 by the guard, 429) or `failed` (any other error).
    pub outcome: String,
    /// HTTP status answered.
    pub status: u16,
    /// The request's `x-request-id`.
    pub request_id: String,
    /// The peer address.
    pub client: String,
}

/// A stored row.
#[derive(Debug, Clone, PartialEq, Eq, sqlx::FromRow, serde::Serialize, utoipa::ToSchema)]
pub struct AuditRow {
    /// Position in the chain (1, 2, …).
    pub seq: i64,
    /// Unix ms.
    pub at: i64,
    /// Who.
    pub actor: String,
    /// The actor's tenant.
    pub tenant: String,
    /// The actor's role.
    pub role: String,
    /// What.
    pub action: String,
    /// On what.
    pub resource: String,
    /// `allowed`, `denied` or `failed`.
    pub outcome: String,
    /// HTTP status.
    pub status: i64,
    /// Request id.
    pub request_id: String,
    /// Peer address.
    pub client: String,
    /// Hash of the row before.
    pub prev_hash: String,
    /// This row's hash.
    pub hash: String,
}

/// The chained hash of a row (a JSON array: unambiguous field boundaries).
fn row_hash(prev: &str, seq: i64, e: &AuditEntry) -> String {
    let fields = serde_json::json!([
        prev,
        seq,
        e.at,
        e.actor,
        e.tenant,
        e.role,
        e.action,
        e.resource,
        e.outcome,
        e.status,
        e.request_id,
        e.client
    ]);
    hex::encode(Sha256::digest(fields.to_string().as_bytes()))
}

/// Appends a row inside the caller's write transaction (`BEGIN IMMEDIATE`
/// holds the one writer, so no other row can slip in between reading the
/// chain's head and writing the next link).
///
/// # Errors
/// [`StoreError::Database`].
pub async fn append(tx: &mut Transaction<'_, Sqlite>, e: &AuditEntry) -> Result<i64, StoreError> {
    let head: Option<(i64, String)> =
        sqlx::query_as("SELECT seq, hash FROM audit_log ORDER BY seq DESC LIMIT 1")
            .fetch_optional(&mut **tx)
            .await?;
    // AUTOINCREMENT never reuses a number: the next seq is the counter + 1
    let counter: Option<i64> =
        sqlx::query_scalar("SELECT seq FROM sqlite_sequence WHERE name = 'audit_log'")
            .fetch_optional(&mut **tx)
            .await?;
    let seq = counter.unwrap_or(0).max(head.as_ref().map_or(0, |h| h.0)) + 1;
    let prev = head.map_or_else(|| GENESIS.to_owned(), |h| h.1);
    let hash = row_hash(&prev, seq, e);
    sqlx::query(
        "INSERT INTO audit_log (seq, at, actor, tenant, role, action, resource, outcome, status, request_id, client, prev_hash, hash)
         VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9, ?10, ?11, ?12, ?13)",
    )
    .bind(seq)
    .bind(e.at)
    .bind(&e.actor)
    .bind(&e.tenant)
    .bind(&e.role)
    .bind(&e.action)
    .bind(&e.resource)
    .bind(&e.outcome)
    .bind(i64::from(e.status))
    .bind(&e.request_id)
    .bind(&e.client)
    .bind(&prev)
    .bind(&hash)
    .execute(&mut **tx)
    .await?;
    Ok(seq)
}

/// Appends a row in its own transaction (reads and refusals, which change nothing else).
///
/// # Errors
/// [`StoreError::Database`].
pub async fn record(store: &Store, e: &AuditEntry) -> Result<i64, StoreError> {
    let mut tx = store.writer().begin_with("BEGIN IMMEDIATE").await?;
    let seq = append(&mut tx, e).await?;
    tx.commit().await?;
    Ok(seq)
}

/// Which rows [`list`] returns.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct AuditFilter {
    /// Only this tenant's.
    pub tenant: Option<String>,
    /// Only this actor's.
    pub actor: Option<String>,
    /// Only this outcome.
    pub outcome: Option<String>,
    /// Only actions starting with this (e.g. `DELETE`, `GET /v1/studies`).
    pub action_prefix: Option<String>,
    /// Only rows with `resource` containing this (an id).
    pub resource: Option<String>,
    /// Only rows at or after (Unix ms).
    pub since: Option<i64>,
    /// Only rows before (Unix ms).
    pub until: Option<i64>,
    /// Only rows with a smaller `seq` (the page cursor; newest first).
    pub before_seq: Option<i64>,
}

/// Rows newest first, at most `limit`.
///
/// # Errors
/// [`StoreError::Database`].
pub async fn list(store: &Store, f: &AuditFilter, limit: u32) -> Result<Vec<AuditRow>, StoreError> {
    Ok(sqlx::query_as(
        "SELECT seq, at, actor, tenant, role, action, resource, outcome, status, request_id, client, prev_hash, hash
         FROM audit_log
         WHERE (?1 IS NULL OR tenant = ?1) AND (?2 IS NULL OR actor = ?2) AND (?3 IS NULL OR outcome = ?3)
           AND (?4 IS NULL OR substr(action, 1, length(?4)) = ?4) AND (?5 IS NULL OR instr(resource, ?5) > 0)
           AND (?6 IS NULL OR at >= ?6) AND (?7 IS NULL OR at < ?7) AND (?8 IS NULL OR seq < ?8)
         ORDER BY seq DESC LIMIT ?9",
    )
    .bind(&f.tenant)
    .bind(&f.actor)
    .bind(&f.outcome)
    .bind(&f.action_prefix)
    .bind(&f.resource)
    .bind(f.since)
    .bind(f.until)
    .bind(f.before_seq)
    .bind(i64::from(limit))
    .fetch_all(store.reader())
    .await?)
}

/// What [`verify`] found.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct VerifyReport {
    /// Rows checked.
    pub rows: u64,
    /// The last row's hash (record it elsewhere to detect a rewritten table).
    pub head: String,
    /// Every break found: `(seq, what is wrong)`.
    pub problems: Vec<(i64, String)>,
}

impl VerifyReport {
    /// No break found.
    pub fn is_intact(&self) -> bool {
        self.problems.is_empty()
    }
}

/// Walks the whole chain.
///
/// # Errors
/// [`StoreError::Database`].
pub async fn verify(store: &Store) -> Result<VerifyReport, StoreError> {
    use futures_util::TryStreamExt;
    let mut rows = sqlx::query_as::<_, AuditRow>(
        "SELECT seq, at, actor, tenant, role, action, resource, outcome, status, request_id, client, prev_hash, hash
         FROM audit_log ORDER BY seq",
    )
    .fetch(store.reader());
    let mut report = VerifyReport {
        rows: 0,
        head: GENESIS.to_owned(),
        problems: Vec::new(),
    };
    let mut last_seq = 0;
    while let Some(r) = rows.try_next().await? {
        report.rows += 1;
        if r.seq != last_seq + 1 {
            report.problems.push((
                r.seq,
                format!("rows {}..{} are missing", last_seq + 1, r.seq - 1),
            ));
        }
        if r.prev_hash != report.head {
            report
                .problems
                .push((r.seq, "prev_hash does not name the row before".into()));
        }
        let entry = AuditEntry {
            at: r.at,
            actor: r.actor.clone(),
            tenant: r.tenant.clone(),
            role: r.role.clone(),
            action: r.action.clone(),
            resource: r.resource.clone(),
            outcome: r.outcome.clone(),
            status: u16::try_from(r.status).unwrap_or(u16::MAX),
            request_id: r.request_id.clone(),
            client: r.client.clone(),
        };
        if row_hash(&r.prev_hash, r.seq, &entry) != r.hash {
            report.problems.push((
                r.seq,
                "the row's content does not match its hash (edited)".into(),
            ));
        }
        report.head = r.hash;
        last_seq = r.seq;
    }
    drop(rows);
    let counter: Option<i64> =
        sqlx::query_scalar("SELECT seq FROM sqlite_sequence WHERE name = 'audit_log'")
            .fetch_optional(store.reader())
            .await?;
    if let Some(c) = counter {
        if c > last_seq {
            report.problems.push((
                last_seq + 1,
                format!("rows {}..{c} were removed from the end", last_seq + 1),
            ));
        }
    }
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn entry(i: i64) -> AuditEntry {
        AuditEntry {
            at: 1_000 + i,
            actor: "token:x".into(),
            tenant: "ward-1".into(),
            role: "reader".into(),
            action: "GET /v1/studies/{id}".into(),
            resource: format!("/v1/studies/{i}"),
            outcome: "allowed".into(),
            status: 200,
            request_id: format!("req-{i}"),
            client: "127.0.0.1:5000".into(),
        }
    }

    async fn store_with_rows(n: i64) -> (tempfile::TempDir, Store) {
        let dir = tempfile::tempdir().unwrap();
        let db = dir.path().join("db");
        let store = Store::open(dir.path(), &db).await.unwrap();
        for i in 1..=n {
            assert_eq!(record(&store, &entry(i)).await.unwrap(), i);
        }
        (dir, store)
    }

    /// Opens the same database file without the triggers' protection, as an
    /// attacker with file access would.
    async fn raw(dir: &tempfile::TempDir, sql: &[&str]) {
        use sqlx::Connection;
        let mut c = sqlx::SqliteConnection::connect(&format!(
            "sqlite://{}",
            dir.path().join("db").display()
        ))
        .await
        .unwrap();
        for s in sql {
            sqlx::query(sqlx::AssertSqlSafe(s.to_string()))
                .execute(&mut c)
                .await
                .unwrap();
        }
    }

    #[tokio::test]
    async fn an_untouched_chain_verifies() {
        let (_d, store) = store_with_rows(5).await;
        let r = verify(&store).await.unwrap();
        assert!(r.is_intact(), "{:?}", r.problems);
        assert_eq!(r.rows, 5);
        assert_ne!(r.head, GENESIS);
    }

    #[tokio::test]
    async fn updates_and_deletes_through_sql_are_refused() {
        let (_d, store) = store_with_rows(2).await;
        assert!(sqlx::query("UPDATE audit_log SET outcome = 'allowed'")
            .execute(store.writer())
            .await
            .is_err());
        assert!(sqlx::query("DELETE FROM audit_log")
            .execute(store.writer())
            .await
            .is_err());
    }

    #[tokio::test]
    async fn verify_catches_an_edited_row() {
        let (d, store) = store_with_rows(4).await;
        raw(
            &d,
            &[
                "DROP TRIGGER audit_log_no_update",
                "UPDATE audit_log SET actor = 'token:someone-else' WHERE seq = 2",
            ],
        )
        .await;
        let r = verify(&store).await.unwrap();
        assert_eq!(r.problems.len(), 1, "{:?}", r.problems);
        assert_eq!(r.problems[0].0, 2);
    }

    #[tokio::test]
    async fn verify_catches_a_deleted_row_in_the_middle_and_at_the_end() {
        let (d, store) = store_with_rows(5).await;
        raw(
            &d,
            &[
                "DROP TRIGGER audit_log_no_delete",
                "DELETE FROM audit_log WHERE seq = 3",
                "DELETE FROM audit_log WHERE seq = 5",
            ],
        )
        .await;
        let r = verify(&store).await.unwrap();
        let seqs: Vec<i64> = r.problems.iter().map(|p| p.0).collect();
        assert!(seqs.contains(&4), "{:?}", r.problems);
        assert!(seqs.contains(&5), "{:?}", r.problems);
    }

    #[tokio::test]
    async fn filters_select_rows_and_pages_go_newest_first() {
        let (_d, store) = store_with_rows(5).await;
        let all = list(&store, &AuditFilter::default(), 2).await.unwrap();
        assert_eq!(all.iter().map(|r| r.seq).collect::<Vec<_>>(), vec![5, 4]);
        let next = list(
            &store,
            &AuditFilter {
                before_seq: Some(4),
                ..AuditFilter::default()
            },
            10,
        )
        .await
        .unwrap();
        assert_eq!(
            next.iter().map(|r| r.seq).collect::<Vec<_>>(),
            vec![3, 2, 1]
        );
        let one = list(
            &store,
            &AuditFilter {
                resource: Some("/v1/studies/3".into()),
                tenant: Some("ward-1".into()),
                ..AuditFilter::default()
            },
            10,
        )
        .await
        .unwrap();
        assert_eq!(one.len(), 1);
        let none = list(
            &store,
            &AuditFilter {
                tenant: Some("ward-2".into()),
                ..AuditFilter::default()
            },
            10,
        )
        .await
        .unwrap();
        assert!(none.is_empty());
    }
}
