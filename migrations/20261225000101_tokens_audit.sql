-- Static API tokens (`--auth static`). Only the SHA-256 of each token is
-- stored: the token is 256 random bits, so a fast unsalted hash is enough (no
-- dictionary to attack), and lookup stays one indexed equality.
CREATE TABLE api_tokens (
    id         TEXT PRIMARY KEY,                 -- UUIDv7, what `tokens list|revoke` name
    sha256     TEXT NOT NULL UNIQUE,             -- hex SHA-256 of the token text
    tenant     TEXT NOT NULL,
    role       TEXT NOT NULL CHECK (role IN ('reader', 'submitter', 'admin')),
    label      TEXT,
    created_at INTEGER NOT NULL,
    revoked_at INTEGER
);

-- The audit trail: append-only and hash-chained. `hash` is the SHA-256 of the
-- previous row's hash and this row's fields (src/auth/audit.rs), so an edited
-- or deleted row breaks the chain `cardiofuse audit verify` walks. The
-- triggers refuse UPDATE and DELETE through SQL; the chain catches the rest.
CREATE TABLE audit_log (
    seq        INTEGER PRIMARY KEY AUTOINCREMENT,
    at         INTEGER NOT NULL,                 -- Unix ms
    actor      TEXT NOT NULL,                    -- token id, JWT subject or `anonymous`
    tenant     TEXT NOT NULL,                    -- the actor's tenant (`-` when unauthenticated)
    role       TEXT NOT NULL,
    action     TEXT NOT NULL,                    -- e.g. `GET /v1/studies/{id}`
    resource   TEXT NOT NULL,                    -- the request path (ids, never a query string)
    outcome    TEXT NOT NULL,                    -- allowed | denied | failed
    status     INTEGER NOT NULL,                 -- HTTP status answered
    request_id TEXT NOT NULL,
    client     TEXT NOT NULL,                    -- peer address
    prev_hash  TEXT NOT NULL,
    hash       TEXT NOT NULL
);
CREATE INDEX audit_log_tenant ON audit_log (tenant, seq);
CREATE TRIGGER audit_log_no_update BEFORE UPDATE ON audit_log
BEGIN SELECT RAISE(ABORT, 'audit_log is append-only'); END;
CREATE TRIGGER audit_log_no_delete BEFORE DELETE ON audit_log
BEGIN SELECT RAISE(ABORT, 'audit_log is append-only'); END;
