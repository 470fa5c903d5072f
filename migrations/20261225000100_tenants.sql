-- Tenants (issue 18). Every study, import, job and (through its job) artifact
-- and delivery belongs to one tenant; rows written before tenancy belong to
-- the tenant `default`, the one `--auth none` serves.
ALTER TABLE studies ADD COLUMN tenant TEXT NOT NULL DEFAULT 'default';
ALTER TABLE study_imports ADD COLUMN tenant TEXT NOT NULL DEFAULT 'default';
ALTER TABLE jobs ADD COLUMN tenant TEXT NOT NULL DEFAULT 'default';
CREATE INDEX studies_tenant ON studies (tenant, id);
CREATE INDEX study_imports_tenant ON study_imports (tenant, id);
CREATE INDEX jobs_tenant ON jobs (tenant, id);

-- Idempotency keys are scoped per tenant. `jobs.idempotency_key` carries a
-- column-level UNIQUE that SQLite can neither drop nor alter without
-- rebuilding `jobs` (and with it the cascading children), so the key moves to
-- `tenant_idempotency_key`, unique per (tenant, key); the old column stays NULL.
ALTER TABLE jobs ADD COLUMN tenant_idempotency_key TEXT;
UPDATE jobs SET tenant_idempotency_key = idempotency_key, idempotency_key = NULL
 WHERE idempotency_key IS NOT NULL;
CREATE UNIQUE INDEX jobs_tenant_idempotency ON jobs (tenant, tenant_idempotency_key)
 WHERE tenant_idempotency_key IS NOT NULL;
