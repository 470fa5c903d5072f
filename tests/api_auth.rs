//! Access control over HTTP (`--auth static`): the route × role × tenant
//! matrix generated from the OpenAPI document, token lifecycle through the
//! CLI, tenant-scoped idempotency keys, the audit trail of a run, and the
//! files deletion removes.

mod common;

use cardiofuse::auth::policy::rule_for;
use cardiofuse::auth::{tokens, AuthMode, Role};
use cardiofuse::store::Store;
use common::*;
use serde_json::Value;
use std::collections::BTreeMap;
use std::path::Path;
use std::process::Command;
use std::time::Duration;

fn client_with(token: &str) -> reqwest::Client {
    let mut h = reqwest::header::HeaderMap::new();
    h.insert(
        reqwest::header::AUTHORIZATION,
        format!("Bearer {token}").parse().unwrap(),
    );
    reqwest::Client::builder()
        .default_headers(h)
        .build()
        .unwrap()
}

/// Makes a token through the library (the CLI's own test is below).
async fn token(data_dir: &Path, tenant: &str, role: Role) -> String {
    let store = Store::open(data_dir, &data_dir.join("cardiofuse.db"))
        .await
        .unwrap();
    let (_, t) = tokens::create(&store, "test", tenant, role, None, 1)
        .await
        .unwrap();
    store.close().await;
    t
}

async fn static_app(dir: &Path) -> TestApp {
    static_app_with(dir, 1).await
}

async fn static_app_with(dir: &Path, workers: usize) -> TestApp {
    TestApp::start_in(dir, |c| {
        c.auth.mode = AuthMode::Static;
        c.max_concurrent_jobs = workers;
        // a PACS that refuses connections: deliveries fail fast, and can be retried
        c.pacs = vec!["dead=http://127.0.0.1:9 retries=0 timeout-ms=500".into()];
    })
    .await
}

/// The NM phantom as one DICOM file (for STOW-RS).
fn phantom_nm() -> (tempfile::TempDir, Vec<u8>) {
    let dir = tempfile::tempdir().unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_cardiofuse"))
        .args(["phantom", "--out"])
        .arg(dir.path())
        .args(["--seed", "31", "--preset", "small", "--format", "dicom"])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let nm = std::fs::read(dir.path().join("dicom/spect.dcm")).unwrap();
    (dir, nm)
}

fn related(bytes: &[u8]) -> (String, Vec<u8>) {
    let boundary = "auth-test-boundary";
    let mut body = format!("--{boundary}\r\nContent-Type: application/dicom\r\n\r\n").into_bytes();
    body.extend_from_slice(bytes);
    body.extend_from_slice(format!("\r\n--{boundary}--\r\n").as_bytes());
    (
        format!(r#"multipart/related; type="application/dicom"; boundary={boundary}"#),
        body,
    )
}

/// Tenant A's resources the matrix's requests name.
struct Ctx {
    base: String,
    study: String,
    cta: String,
    spect: String,
    victim_study: String,
    job: String,
    victim_job: String,
    queued_job: String,
    dicom_study: String,
    dicom_series: String,
    nm: Vec<u8>,
}

impl Ctx {
    fn url(&self, method: &str, template: &str) -> String {
        let study = if method == "DELETE" {
            &self.victim_study
        } else {
            &self.study
        };
        let job = if method == "DELETE" {
            &self.victim_job
        } else {
            &self.job
        };
        let path = if template.starts_with("/v1/studies/") {
            template.replace("{id}", study)
        } else if template.ends_with("/cancel") {
            template.replace("{id}", &self.queued_job)
        } else {
            template.replace("{id}", job)
        };
        let path = path
            .replace("{name}", "transform.json")
            .replace("{study}", &self.dicom_study)
            .replace("{series}", &self.dicom_series);
        format!("{}{path}", self.base)
    }

    /// The request of one operation, ready to send with any client.
    fn request(
        &self,
        c: &reqwest::Client,
        method: &str,
        template: &str,
    ) -> reqwest::RequestBuilder {
        let url = self.url(method, template);
        match (method, template) {
            ("POST", "/v1/studies") => {
                let form = reqwest::multipart::Form::new().text("modality", "CT").part(
                    "file",
                    reqwest::multipart::Part::bytes(nifti_gz(&cta_volume()))
                        .file_name("cta.nii.gz"),
                );
                c.post(url).multipart(form)
            }
            ("POST", "/v1/jobs") => c.post(url).json(&scanner_job(&self.cta, &self.spect)),
            ("POST", p) if p.starts_with("/dicom-web/") => {
                let (ct, body) = related(&self.nm);
                c.post(url)
                    .header("content-type", ct)
                    .header("accept", "application/dicom+json")
                    .body(body)
            }
            ("POST", _) => c.post(url),
            ("DELETE", _) => c.delete(url),
            _ => c.get(url),
        }
    }
}

fn operations() -> Vec<(String, String)> {
    let doc = serde_json::to_value(cardiofuse::service::openapi::document()).unwrap();
    let mut ops = Vec::new();
    for (path, item) in doc["paths"].as_object().unwrap() {
        for m in ["get", "post", "put", "delete", "patch"] {
            if item.get(m).is_some() {
                ops.push((m.to_uppercase(), path.clone()));
            }
        }
    }
    ops
}

fn lower(r: Role) -> Option<Role> {
    match r {
        Role::Reader => None,
        Role::Submitter => Some(Role::Reader),
        Role::Admin => Some(Role::Submitter),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_operation_refuses_no_token_wrong_role_and_other_tenants() {
    let dir = tempfile::tempdir().unwrap();
    let mut app = static_app(dir.path()).await;
    let mut a = BTreeMap::new();
    for r in [Role::Reader, Role::Submitter, Role::Admin] {
        a.insert(r, client_with(&token(dir.path(), "ward-a", r).await));
    }
    let b_admin = client_with(&token(dir.path(), "ward-b", Role::Admin).await);
    let anonymous = reqwest::Client::new();

    // tenant A's resources, made through the API with A's submitter
    app.client = a[&Role::Submitter].clone();
    let (cta, spect) = app.upload_pair().await;
    let victim_study = app.upload_ok(nifti_gz(&cta_volume()), "CT").await;
    let mut body = scanner_job(&cta, &spect);
    body["deliver"] = serde_json::json!({"pacs": "dead"});
    let job = app.submit_ok(&body).await;
    app.wait_for_state(&job, "succeeded").await;
    let victim_job = app.submit_ok(&scanner_job(&cta, &spect)).await;
    app.wait_for_state(&victim_job, "succeeded").await;
    // the delivery to the dead PACS settles before the matrix retries it
    for _ in 0..400 {
        let (s, d) = app.get_json(&format!("/v1/jobs/{job}/delivery")).await;
        if s == 200 && (d["state"] == "failed" || d["state"] == "delivered") {
            break;
        }
        tokio::time::sleep(Duration::from_millis(25)).await;
    }
    let (_nm_dir, nm) = phantom_nm();
    let (ct, stow_body) = related(&nm);
    let r = app
        .client
        .post(app.url("/dicom-web/studies"))
        .header("content-type", ct)
        .header("accept", "application/dicom+json")
        .body(stow_body)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 200);
    let (_, series) = app.get_json("/dicom-web/studies").await;
    let dicom_study = series[0]["0020000D"]["Value"][0]
        .as_str()
        .unwrap()
        .to_owned();
    let (_, s) = app
        .get_json(&format!("/dicom-web/studies/{dicom_study}/series"))
        .await;
    let dicom_series = s[0]["0020000E"]["Value"][0].as_str().unwrap().to_owned();
    // a job that stays queued, to cancel: the same data directory without workers
    let client = app.client.clone();
    app.stop().await;
    let mut app = static_app_with(dir.path(), 0).await;
    app.client = client;
    let queued_job = app.submit_ok(&scanner_job(&cta, &spect)).await;
    let ctx = Ctx {
        base: app.base.clone(),
        queued_job,
        study: cta.clone(),
        cta: cta.clone(),
        spect: spect.clone(),
        victim_study: victim_study.clone(),
        job: job.clone(),
        victim_job: victim_job.clone(),
        dicom_study,
        dicom_series,
        nm,
    };

    let ops = operations();
    assert!(ops.len() >= 25, "{ops:?}");
    let mut checked = 0;
    for (method, template) in &ops {
        let m: axum::http::Method = method.parse().unwrap();
        let rule = rule_for(&m, Some(template));
        let Some(need) = rule.role else {
            // the probes stay open
            let r = ctx
                .request(&anonymous, method, template)
                .send()
                .await
                .unwrap();
            assert!(
                r.status().is_success() || r.status().as_u16() == 503,
                "{method} {template}"
            );
            continue;
        };
        let op = format!("{method} {template}");

        let r = ctx
            .request(&anonymous, method, template)
            .send()
            .await
            .unwrap();
        assert_eq!(r.status().as_u16(), 401, "{op} without a token");
        assert!(r.headers().contains_key("www-authenticate"), "{op}");
        let r = ctx
            .request(&client_with("cf_not-a-token"), method, template)
            .send()
            .await
            .unwrap();
        assert_eq!(r.status().as_u16(), 401, "{op} with an unknown token");

        if let Some(low) = lower(need) {
            let r = ctx
                .request(&a[&low], method, template)
                .send()
                .await
                .unwrap();
            assert_eq!(r.status().as_u16(), 403, "{op} as {low:?}");
        }

        if rule.owned.is_some() {
            let r = ctx
                .request(&b_admin, method, template)
                .send()
                .await
                .unwrap();
            assert_eq!(r.status().as_u16(), 404, "{op} by another tenant");
            let v: Value = r.json().await.unwrap();
            assert_eq!(v["type"], "urn:cardiofuse:problem:not-found", "{op}");
        }

        let r = ctx
            .request(&a[&need], method, template)
            .send()
            .await
            .unwrap();
        let status = r.status();
        let text = r.text().await.unwrap_or_default();
        assert!(
            status.is_success(),
            "{op} as {need:?} of the owner: {status} {text}"
        );
        checked += 1;
    }
    assert_eq!(
        checked,
        ops.len() - 2,
        "every operation but the two probes is guarded"
    );

    // lists show only one's own
    let list = |c: reqwest::Client, path: &str| {
        let url = format!("{}{path}", app.base);
        async move { c.get(url).send().await.unwrap().text().await.unwrap() }
    };
    for path in ["/v1/studies", "/v1/jobs", "/dicom-web/studies"] {
        let mine = list(a[&Role::Reader].clone(), path).await;
        let theirs = list(b_admin.clone(), path).await;
        assert!(
            mine.contains(&cta) || mine.contains(&job) || path.starts_with("/dicom"),
            "{path}: {mine}"
        );
        assert!(
            !theirs.contains(&cta) && !theirs.contains(&job),
            "{path} leaks: {theirs}"
        );
        if path.starts_with("/dicom") {
            assert_eq!(theirs.trim(), "[]", "{path}");
        }
    }
    // another tenant cannot use A's studies in a job either
    let r = b_admin
        .post(app.url("/v1/jobs"))
        .json(&scanner_job(&cta, &spect))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 404);

    // deleting removed the files, not only the rows
    assert!(!dir.path().join("studies").join(&victim_study).exists());
    assert!(!dir.path().join("jobs").join(&victim_job).exists());
    assert!(dir.path().join("jobs").join(&job).exists());

    // every refusal and every served patient-data request left its row; the chain holds
    let admin = &a[&Role::Admin];
    let page: Value = admin
        .get(app.url("/v1/audit?outcome=denied&limit=500"))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    let denied = page["items"].as_array().unwrap();
    assert!(denied.len() >= 2 * checked, "{} denied rows", denied.len());
    assert!(denied
        .iter()
        .any(|r| r["status"] == 401 && r["actor"] == "-"));
    assert!(
        denied
            .iter()
            .all(|r| r["client"].as_str().unwrap().starts_with("127.0.0.1:")),
        "the peer address is recorded"
    );
    assert!(denied
        .iter()
        .any(|r| r["status"] == 404 && r["tenant"] == "ward-b"));
    let deletes: Value = admin
        .get(app.url(&format!(
            "/v1/audit?resource={victim_study}&outcome=allowed"
        )))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    let rows = deletes["items"].as_array().unwrap();
    assert!(
        rows.iter().any(|r| r["action"] == "DELETE /v1/studies/{id}"
            && r["status"] == 204
            && r["tenant"] == "ward-a"),
        "{deletes:#}"
    );
    app.stop().await;
    let out = Command::new(env!("CARGO_BIN_EXE_cardiofuse"))
        .args(["audit", "verify", "--data-dir"])
        .arg(dir.path())
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stdout)
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tokens_made_by_the_cli_work_until_revoked_and_are_stored_as_hashes() {
    let dir = tempfile::tempdir().unwrap();
    let app = static_app(dir.path()).await;
    let cli = |args: &[&str]| {
        let out = Command::new(env!("CARGO_BIN_EXE_cardiofuse"))
            .args(args)
            .arg("--data-dir")
            .arg(dir.path())
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        String::from_utf8(out.stdout).unwrap()
    };
    let stdout = cli(&[
        "tokens", "create", "--tenant", "ward-c", "--role", "reader", "--label", "router",
    ]);
    let lines: Vec<&str> = stdout.lines().collect();
    assert_eq!(lines.len(), 1, "the token alone on stdout: {stdout:?}");
    let secret = lines[0].to_owned();
    assert!(secret.starts_with("cf_"));
    let listed = cli(&["tokens", "list"]);
    assert!(!listed.contains(&secret), "list shows no secret");
    let row: Value = serde_json::from_str(listed.lines().next().unwrap()).unwrap();
    assert_eq!(row["tenant"], "ward-c");
    assert_eq!(row["role"], "reader");
    let db = std::fs::read(dir.path().join("cardiofuse.db")).unwrap();
    assert!(
        !db.windows(secret.len()).any(|w| w == secret.as_bytes()),
        "the secret is not stored"
    );

    let c = client_with(&secret);
    let r = c.get(app.url("/v1/studies")).send().await.unwrap();
    assert_eq!(r.status().as_u16(), 200);
    // a reader may not upload
    let r = c
        .delete(app.url(&format!("/v1/studies/{}", uuid::Uuid::now_v7())))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 403);
    let id = row["id"].as_str().unwrap();
    cli(&["tokens", "revoke", id]);
    let r = c.get(app.url("/v1/studies")).send().await.unwrap();
    assert_eq!(r.status().as_u16(), 401);
    // health probes stay open; the docs take the token as a Basic password (browsers)
    assert_eq!(
        reqwest::get(app.url("/healthz"))
            .await
            .unwrap()
            .status()
            .as_u16(),
        200
    );
    let r = reqwest::get(app.url("/openapi.json")).await.unwrap();
    assert_eq!(r.status().as_u16(), 401);
    assert!(r.headers()["www-authenticate"]
        .to_str()
        .unwrap()
        .starts_with("Basic"));
    let live = cli(&["tokens", "create", "--tenant", "ward-c", "--role", "reader"]);
    let r = reqwest::Client::new()
        .get(app.url("/openapi.json"))
        .basic_auth("any", Some(live.trim()))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 200);
    let doc: Value = r.json().await.unwrap();
    assert_eq!(
        doc["components"]["securitySchemes"]["bearer"]["scheme"],
        "bearer"
    );
    assert_eq!(
        doc["paths"]["/healthz"]["get"]["security"],
        serde_json::json!([])
    );
    app.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn idempotency_keys_are_scoped_per_tenant() {
    let dir = tempfile::tempdir().unwrap();
    let mut app = static_app(dir.path()).await;
    let a = client_with(&token(dir.path(), "ward-a", Role::Submitter).await);
    let b = client_with(&token(dir.path(), "ward-b", Role::Submitter).await);
    app.client = a.clone();
    let (a_cta, a_spect) = app.upload_pair().await;
    app.client = b.clone();
    let (b_cta, b_spect) = app.upload_pair().await;
    let submit = |c: &reqwest::Client, body: Value| {
        c.post(app.url("/v1/jobs"))
            .header("Idempotency-Key", "same-key")
            .json(&body)
            .send()
    };
    let ra: Value = submit(&a, scanner_job(&a_cta, &a_spect))
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    // the same key in another tenant is another job, not A's (nor a 422)
    let rb = submit(&b, scanner_job(&b_cta, &b_spect)).await.unwrap();
    assert_eq!(rb.status().as_u16(), 202);
    let rb: Value = rb.json().await.unwrap();
    assert_ne!(ra["id"], rb["id"]);
    let again: Value = submit(&b, scanner_job(&b_cta, &b_spect))
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(again["id"], rb["id"]);
    app.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn deleting_a_study_deletes_the_finished_jobs_made_from_it_with_their_files() {
    let dir = tempfile::tempdir().unwrap();
    let mut app = static_app(dir.path()).await;
    app.client = client_with(&token(dir.path(), "ward-a", Role::Submitter).await);
    let (cta, spect) = app.upload_pair().await;
    let job = app.submit_ok(&scanner_job(&cta, &spect)).await;
    app.wait_for_state(&job, "succeeded").await;
    let artifacts = dir.path().join("jobs").join(&job).join("artifacts");
    assert!(artifacts.join("spect_on_cta.nii.gz").exists());
    let r = app
        .client
        .delete(app.url(&format!("/v1/studies/{spect}")))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 204);
    assert!(!dir.path().join("studies").join(&spect).exists());
    assert!(
        !dir.path().join("jobs").join(&job).exists(),
        "the fused volume went with its source"
    );
    assert_eq!(app.get_json(&format!("/v1/jobs/{job}")).await.0, 404);
    // the other study of the pair is untouched
    assert_eq!(app.get_json(&format!("/v1/studies/{cta}")).await.0, 200);
    // a live job still blocks deletion (409), and DELETE /v1/jobs refuses a live job
    let client = app.client.clone();
    app.stop().await;
    let mut app2 = TestApp::start_in(dir.path(), |c| {
        c.auth.mode = AuthMode::Static;
        c.max_concurrent_jobs = 0;
    })
    .await;
    app2.client = client;
    let spect2 = app2.upload_ok(nifti_gz(&spect_volume()), "NM").await;
    let queued = app2.submit_ok(&scanner_job(&cta, &spect2)).await;
    let r = app2
        .client
        .delete(app2.url(&format!("/v1/studies/{cta}")))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 409);
    let r = app2
        .client
        .delete(app2.url(&format!("/v1/jobs/{queued}")))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 409);
    app2.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn raw_inputs_are_deleted_once_decoded_unless_kept() {
    for keep in [false, true] {
        let dir = tempfile::tempdir().unwrap();
        let app = TestApp::start_in(dir.path(), |c| c.auth.keep_raw_inputs = keep).await;
        let id = app.upload_ok(nifti_gz(&cta_volume()), "CT").await;
        let study = dir.path().join("studies").join(&id);
        assert!(study.join("volume.nii.gz").exists());
        assert_eq!(
            study.join("input-0000").exists(),
            keep,
            "keep_raw_inputs = {keep}"
        );
        // the study still serves its volume
        assert_eq!(app.get_json(&format!("/v1/studies/{id}")).await.0, 200);
        app.stop().await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn retention_purges_old_studies_and_jobs_with_their_files() {
    let dir = tempfile::tempdir().unwrap();
    let app = TestApp::start_in(dir.path(), |_| {}).await;
    let (old_cta, old_spect) = app.upload_pair().await;
    let old_job = app.submit_ok(&scanner_job(&old_cta, &old_spect)).await;
    app.wait_for_state(&old_job, "succeeded").await;
    let fresh = app.upload_ok(nifti_gz(&cta_volume()), "CT").await;
    app.stop().await;
    // age the first three by 40 days, as if uploaded then
    {
        use sqlx::Connection;
        let mut c = sqlx::SqliteConnection::connect(&format!(
            "sqlite://{}",
            dir.path().join("cardiofuse.db").display()
        ))
        .await
        .unwrap();
        let forty_days = 40 * 86_400_000i64;
        for id in [&old_cta, &old_spect] {
            sqlx::query("UPDATE studies SET created_at = created_at - ?2 WHERE id = ?1")
                .bind(id)
                .bind(forty_days)
                .execute(&mut c)
                .await
                .unwrap();
        }
        c.close().await.unwrap();
    }
    // the first pass runs before the server answers
    let app = TestApp::start_in(dir.path(), |c| c.auth.retention_days = 30).await;
    for id in [&old_cta, &old_spect] {
        assert_eq!(app.get_json(&format!("/v1/studies/{id}")).await.0, 404);
        assert!(
            !dir.path().join("studies").join(id).exists(),
            "{id} files remain"
        );
    }
    assert_eq!(app.get_json(&format!("/v1/jobs/{old_job}")).await.0, 404);
    assert!(!dir.path().join("jobs").join(&old_job).exists());
    assert_eq!(app.get_json(&format!("/v1/studies/{fresh}")).await.0, 200);
    assert!(dir
        .path()
        .join("studies")
        .join(&fresh)
        .join("volume.nii.gz")
        .exists());
    app.stop().await;
}

async fn expect_429(r: reqwest::Response) {
    assert_eq!(r.status().as_u16(), 429);
    let wait: u64 = r.headers()["retry-after"]
        .to_str()
        .unwrap()
        .parse()
        .unwrap();
    assert!(wait >= 1);
    let v: Value = r.json().await.unwrap();
    assert_eq!(v["type"], "urn:cardiofuse:problem:quota-exceeded");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn quotas_answer_429_with_retry_after_per_tenant_and_admins_see_usage() {
    let dir = tempfile::tempdir().unwrap();
    let mut app = TestApp::start_in(dir.path(), |c| {
        c.auth.mode = AuthMode::Static;
        c.max_concurrent_jobs = 0;
        c.quotas.quota_queued_jobs = 1;
        c.quotas.quota_uploads_per_minute = 3;
    })
    .await;
    let a = client_with(&token(dir.path(), "ward-a", Role::Submitter).await);
    let b = client_with(&token(dir.path(), "ward-b", Role::Submitter).await);
    let admin = client_with(&token(dir.path(), "ops", Role::Admin).await);
    app.client = a.clone();
    let (cta, spect) = app.upload_pair().await;
    app.submit_ok(&scanner_job(&cta, &spect)).await;
    // a second queued job is over ward-a's quota of one
    expect_429(app.submit(&scanner_job(&cta, &spect), None).await).await;
    // the third upload of the minute passes, the fourth does not; ward-b is unaffected
    app.upload_ok(nifti_gz(&cta_volume()), "CT").await;
    expect_429(app.upload(nifti_gz(&cta_volume()), "CT", "c.nii.gz").await).await;
    app.client = b.clone();
    let (b_cta, b_spect) = app.upload_pair().await;
    app.submit_ok(&scanner_job(&b_cta, &b_spect)).await;
    let usage: Value = admin
        .get(app.url("/v1/admin/usage"))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(usage["quotas"]["quota_queued_jobs"], 1);
    let wa = usage["tenants"]
        .as_array()
        .unwrap()
        .iter()
        .find(|t| t["tenant"] == "ward-a")
        .unwrap();
    assert_eq!(wa["studies"], 3);
    assert_eq!(wa["jobs_queued"], 1);
    assert!(wa["study_bytes"].as_i64().unwrap() > 0);
    app.stop().await;

    // stored bytes: at or above the quota, uploads are refused until something is deleted
    let dir = tempfile::tempdir().unwrap();
    let mut app = TestApp::start_in(dir.path(), |c| {
        c.auth.mode = AuthMode::Static;
        c.quotas.quota_stored_bytes = 1;
    })
    .await;
    app.client = client_with(&token(dir.path(), "ward-a", Role::Submitter).await);
    let first = app.upload_ok(nifti_gz(&cta_volume()), "CT").await;
    expect_429(app.upload(nifti_gz(&cta_volume()), "CT", "c.nii.gz").await).await;
    let r = app
        .client
        .delete(app.url(&format!("/v1/studies/{first}")))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 204);
    app.upload_ok(nifti_gz(&cta_volume()), "CT").await;
    app.stop().await;
}
