//! `--auth oidc`: tokens signed in the test against a JWKS file (expired,
//! not yet valid, clock skew, wrong audience or issuer, wrong key, `alg:
//! none`, HMAC, rotated keys, missing claims), and a real mock OpenID
//! provider process on loopback found by issuer discovery.

mod common;

use cardiofuse::auth::AuthMode;
use common::*;
use jsonwebtoken::{encode, Algorithm, EncodingKey, Header};
use serde_json::{json, Value};
use std::io::BufRead;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

const ISSUER: &str = "https://idp.hospital.test/realms/cardio";
const AUDIENCE: &str = "cardiofuse";

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/oidc")
        .join(name)
}

fn now() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_secs() as i64
}

fn claims(tenant: &str, roles: &[&str]) -> Value {
    json!({"iss": ISSUER, "aud": AUDIENCE, "sub": "dr-who", "exp": now() + 600,
           "nbf": now() - 10, "iat": now() - 10, "tenant": tenant, "roles": roles})
}

fn sign(alg: Algorithm, pem: &str, kid: &str, claims: &Value) -> String {
    let bytes = std::fs::read(fixture(pem)).unwrap();
    let key = match alg {
        Algorithm::ES256 => EncodingKey::from_ec_pem(&bytes).unwrap(),
        _ => EncodingKey::from_rsa_pem(&bytes).unwrap(),
    };
    let mut h = Header::new(alg);
    h.kid = Some(kid.into());
    encode(&h, claims, &key).unwrap()
}

fn b64(v: &Value) -> String {
    use base64::Engine;
    base64::engine::general_purpose::URL_SAFE_NO_PAD.encode(v.to_string())
}

async fn status(app: &TestApp, token: &str, path: &str) -> u16 {
    app.client
        .get(app.url(path))
        .bearer_auth(token)
        .send()
        .await
        .unwrap()
        .status()
        .as_u16()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn jwts_are_validated_against_the_providers_keys() {
    let dir = tempfile::tempdir().unwrap();
    let jwks = dir.path().join("jwks.json");
    std::fs::copy(fixture("jwks_initial.json"), &jwks).unwrap();
    let app = TestApp::start_in(dir.path(), |c| {
        c.auth.mode = AuthMode::Oidc;
        c.auth.oidc_issuer = Some(ISSUER.into());
        c.auth.oidc_audience = Some(AUDIENCE.into());
        c.auth.oidc_jwks_file = Some(jwks.clone());
        c.auth.oidc_clock_skew_s = 60;
        c.auth.oidc_refresh_min_ms = 0;
    })
    .await;
    let ok = claims("ward-a", &["reader"]);
    assert_eq!(
        status(
            &app,
            &sign(Algorithm::RS256, "rsa1.pem", "rsa-1", &ok),
            "/v1/studies"
        )
        .await,
        200
    );
    assert_eq!(
        status(
            &app,
            &sign(Algorithm::ES256, "ec1.pem", "ec-1", &ok),
            "/v1/studies"
        )
        .await,
        200
    );

    let with = |k: &str, v: Value| {
        let mut c = ok.clone();
        c[k] = v;
        sign(Algorithm::RS256, "rsa1.pem", "rsa-1", &c)
    };
    assert_eq!(
        status(&app, &with("exp", json!(now() - 120)), "/v1/studies").await,
        401,
        "expired"
    );
    assert_eq!(
        status(&app, &with("exp", json!(now() - 20)), "/v1/studies").await,
        200,
        "within the skew"
    );
    assert_eq!(
        status(&app, &with("nbf", json!(now() + 300)), "/v1/studies").await,
        401,
        "not yet valid"
    );
    assert_eq!(
        status(&app, &with("aud", json!("another-api")), "/v1/studies").await,
        401,
        "wrong audience"
    );
    assert_eq!(
        status(
            &app,
            &with("iss", json!("https://evil.test")),
            "/v1/studies"
        )
        .await,
        401,
        "wrong issuer"
    );
    assert_eq!(
        status(&app, &with("tenant", json!(null)), "/v1/studies").await,
        401,
        "no tenant claim"
    );
    assert_eq!(
        status(&app, &with("roles", json!(["nurse"])), "/v1/studies").await,
        401,
        "no known role"
    );
    let mut no_exp = ok.clone();
    no_exp.as_object_mut().unwrap().remove("exp");
    assert_eq!(
        status(
            &app,
            &sign(Algorithm::RS256, "rsa1.pem", "rsa-1", &no_exp),
            "/v1/studies"
        )
        .await,
        401,
        "no exp"
    );

    // signed by another key under a known kid
    assert_eq!(
        status(
            &app,
            &sign(Algorithm::RS256, "rsa2.pem", "rsa-1", &ok),
            "/v1/studies"
        )
        .await,
        401,
        "wrong key"
    );
    // alg none, and HMAC keyed with the public key (the classic confusion)
    let header = json!({"alg": "none", "typ": "JWT", "kid": "rsa-1"});
    let unsigned = format!("{}.{}.", b64(&header), b64(&ok));
    assert_eq!(
        status(&app, &unsigned, "/v1/studies").await,
        401,
        "alg none"
    );
    let jwk: Value =
        serde_json::from_str(&std::fs::read_to_string(fixture("jwks_initial.json")).unwrap())
            .unwrap();
    let secret = jwk["keys"][0]["n"].as_str().unwrap();
    let mut h = Header::new(Algorithm::HS256);
    h.kid = Some("rsa-1".into());
    let hmac = encode(&h, &ok, &EncodingKey::from_secret(secret.as_bytes())).unwrap();
    assert_eq!(status(&app, &hmac, "/v1/studies").await, 401, "HS256");
    assert_eq!(status(&app, "not.a.jwt", "/v1/studies").await, 401);

    // the provider rotates: a token under the new kid fails until the JWKS has it,
    // then succeeds without a restart (unknown kid refreshes the cache)
    let rotated = sign(Algorithm::RS256, "rsa2.pem", "rsa-2", &ok);
    assert_eq!(
        status(&app, &rotated, "/v1/studies").await,
        401,
        "kid not published yet"
    );
    std::fs::copy(fixture("jwks_rotated.json"), &jwks).unwrap();
    assert_eq!(
        status(&app, &rotated, "/v1/studies").await,
        200,
        "rotated key picked up"
    );

    // the role claim decides what the caller may do
    let reader = sign(Algorithm::RS256, "rsa1.pem", "rsa-1", &ok);
    let r = app
        .client
        .delete(app.url(&format!("/v1/jobs/{}", uuid::Uuid::now_v7())))
        .bearer_auth(&reader)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 403);
    let submitter = sign(
        Algorithm::RS256,
        "rsa1.pem",
        "rsa-1",
        &claims("ward-a", &["reader", "submitter"]),
    );
    let r = app
        .client
        .delete(app.url(&format!("/v1/jobs/{}", uuid::Uuid::now_v7())))
        .bearer_auth(&submitter)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 404);

    // the provider's keys cannot be fetched: a token under an unpublished kid
    // cannot be checked, which is the server's trouble (503, retry), not a 401;
    // tokens under cached keys still pass
    std::fs::remove_file(&jwks).unwrap();
    let unpublished = sign(Algorithm::RS256, "rsa2.pem", "rsa-9", &ok);
    let r = app
        .client
        .get(app.url("/v1/studies"))
        .bearer_auth(&unpublished)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 503, "keys unavailable");
    assert!(r.headers().contains_key("retry-after"));
    let body: Value = r.json().await.unwrap();
    let detail = body["detail"].as_str().unwrap_or_default();
    assert!(detail.contains("identity provider"), "{body}");
    assert!(
        !detail.contains("jwks.json"),
        "no paths in the detail: {body}"
    );
    assert_eq!(
        status(&app, &reader, "/v1/studies").await,
        200,
        "cached key"
    );
    app.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_real_mock_provider_is_found_by_discovery_and_its_tokens_accepted() {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/oidc/mock_provider.mjs");
    let installed =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/oidc/node_modules/oauth2-mock-server");
    if !installed.exists() || Command::new("node").arg("--version").output().is_err() {
        eprintln!("SKIP: node or tests/oidc/node_modules missing; run scripts/setup.sh");
        return;
    }
    let mut child = Command::new("node")
        .arg(&script)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    let mut line = String::new();
    std::io::BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    let issuer = line.trim().to_owned();
    assert!(issuer.starts_with("http://"), "{issuer:?}");

    let dir = tempfile::tempdir().unwrap();
    let app = TestApp::start_in(dir.path(), |c| {
        c.auth.mode = AuthMode::Oidc;
        c.auth.oidc_issuer = Some(issuer.clone());
        c.auth.oidc_audience = Some(AUDIENCE.into());
    })
    .await;
    let token = |aud: &str, roles: &str| {
        // every value is URL-safe as written: no encoding needed
        let body = format!(
            "grant_type=client_credentials&aud={aud}&sub=alice&tenant=ward-a&roles={roles}"
        );
        let url = format!("{issuer}/token");
        async move {
            let v: Value = reqwest::Client::new()
                .post(url)
                .header("content-type", "application/x-www-form-urlencoded")
                .body(body)
                .send()
                .await
                .unwrap()
                .json()
                .await
                .unwrap();
            v["access_token"].as_str().unwrap().to_owned()
        }
    };
    let t = token(AUDIENCE, "submitter").await;
    assert_eq!(status(&app, &t, "/v1/studies").await, 200);
    let form = reqwest::multipart::Form::new().text("modality", "CT").part(
        "file",
        reqwest::multipart::Part::bytes(nifti_gz(&cta_volume())).file_name("c.nii.gz"),
    );
    let r = app
        .client
        .post(app.url("/v1/studies"))
        .bearer_auth(&t)
        .multipart(form)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 201);
    assert_eq!(
        status(
            &app,
            &token("another-api", "submitter").await,
            "/v1/studies"
        )
        .await,
        401
    );
    // the audit row names the provider's subject and the claimed tenant
    let admin = token(AUDIENCE, "admin").await;
    let all: Value = app
        .client
        .get(app.url("/v1/audit?action=POST"))
        .bearer_auth(&admin)
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert!(
        all["items"]
            .as_array()
            .unwrap()
            .iter()
            .any(|r| r["actor"] == "oidc:alice" && r["tenant"] == "ward-a" && r["status"] == 201),
        "{all:#}"
    );
    app.stop().await;
    drop(child.stdin.take());
    let _ = child.kill();
    let _ = child.wait();
}
