//! `--tls-cert/--tls-key`: the service answers HTTPS with the given
//! certificate (a self-signed one made by openssl here) and refuses plain HTTP.

mod common;

use common::*;
use std::process::Command;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_service_serves_https_with_the_configured_certificate() {
    let dir = tempfile::tempdir().unwrap();
    let (ca, ca_key) = (dir.path().join("ca.pem"), dir.path().join("ca.key"));
    let (cert, key) = (dir.path().join("cert.pem"), dir.path().join("key.pem"));
    let csr = dir.path().join("leaf.csr");
    let ext = dir.path().join("leaf.ext");
    std::fs::write(
        &ext,
        "subjectAltName=IP:127.0.0.1\nbasicConstraints=critical,CA:FALSE\n",
    )
    .unwrap();
    let openssl = |args: &[&std::ffi::OsStr]| Command::new("openssl").args(args).output();
    let os = |s: &str| std::ffi::OsString::from(s);
    // a test CA, and a server certificate for 127.0.0.1 it signs
    let steps: Vec<Vec<std::ffi::OsString>> = vec![
        vec![
            os("req"),
            os("-x509"),
            os("-newkey"),
            os("rsa:2048"),
            os("-nodes"),
            os("-days"),
            os("1"),
            os("-subj"),
            os("/CN=cardiofuse test CA"),
            os("-keyout"),
            ca_key.clone().into(),
            os("-out"),
            ca.clone().into(),
        ],
        vec![
            os("req"),
            os("-newkey"),
            os("rsa:2048"),
            os("-nodes"),
            os("-subj"),
            os("/CN=127.0.0.1"),
            os("-keyout"),
            key.clone().into(),
            os("-out"),
            csr.clone().into(),
        ],
        vec![
            os("x509"),
            os("-req"),
            os("-in"),
            csr.into(),
            os("-CA"),
            ca.clone().into(),
            os("-CAkey"),
            ca_key.into(),
            os("-CAcreateserial"),
            os("-days"),
            os("1"),
            os("-extfile"),
            ext.into(),
            os("-out"),
            cert.clone().into(),
        ],
    ];
    for step in &steps {
        let args: Vec<&std::ffi::OsStr> = step.iter().map(|a| a.as_os_str()).collect();
        let Ok(out) = openssl(&args) else {
            eprintln!("SKIP: openssl not installed");
            return;
        };
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
    let data = dir.path().join("data");
    let app = TestApp::start_in(&data, |c| {
        c.auth.tls_cert = Some(cert.clone());
        c.auth.tls_key = Some(key.clone());
    })
    .await;
    let https = app.base.replace("http://", "https://");
    let root = reqwest::Certificate::from_pem(&std::fs::read(&ca).unwrap()).unwrap();
    let client = reqwest::Client::builder()
        .add_root_certificate(root)
        .build()
        .unwrap();
    let r = client.get(format!("{https}/healthz")).send().await.unwrap();
    assert_eq!(r.status().as_u16(), 200);
    let r = client
        .get(format!("{https}/v1/studies"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 200);
    // plain HTTP on the TLS port gets no HTTP answer
    assert!(reqwest::get(app.url("/healthz")).await.is_err());
    // a client that does not trust the certificate is refused
    assert!(reqwest::get(format!("{https}/healthz")).await.is_err());
    app.stop().await;
}
