//! PACS integration against a real Orthanc with its DICOMweb plugin (Debian
//! `orthanc`, `orthanc-dicomweb`; `scripts/setup.sh` installs them).
//!
//! Each test starts its own Orthanc on a loopback port in a temporary
//! directory (remote access off, DICOM server off, its own configuration),
//! pushes a phantom written by `cardiofuse phantom --format dicom --preset
//! small`, and drives a real cardiofuse server on port 0. The fault tests put
//! a small TCP proxy between cardiofuse and Orthanc that passes QIDO-RS
//! through and breaks WADO-RS (HTTP 500, a truncated multipart body, a stall,
//! a dropped connection). Without the packages, each test prints why it
//! skipped; CI installs them.

mod common;

use common::*;
use serde_json::{json, Value};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::{TcpListener, TcpStream};

const ORTHANC_BIN: &str = "/usr/sbin/Orthanc";
const DICOMWEB_PLUGIN: &str = "/usr/share/orthanc/plugins/libOrthancDicomWeb.so";

/// A running Orthanc, killed on drop.
struct Orthanc {
    port: u16,
    child: Child,
    _dir: tempfile::TempDir,
}

impl Drop for Orthanc {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

fn orthanc_available() -> bool {
    let ok = Path::new(ORTHANC_BIN).exists() && Path::new(DICOMWEB_PLUGIN).exists();
    if !ok {
        println!(
            "SKIPPED: {ORTHANC_BIN} or {DICOMWEB_PLUGIN} missing (install the Debian packages orthanc and orthanc-dicomweb: scripts/setup.sh)"
        );
    }
    ok
}

impl Orthanc {
    /// Starts Orthanc on `port`; `peer` is a DICOMweb root it may push to (as server `cardiofuse`).
    async fn start(port: u16, peer: Option<&str>) -> Orthanc {
        let dir = tempfile::tempdir().unwrap();
        let db = dir.path().join("db");
        let mut servers = serde_json::Map::new();
        if let Some(p) = peer {
            servers.insert("cardiofuse".into(), json!([p]));
        }
        let config = json!({
            "Name": "cardiofuse-test",
            "StorageDirectory": db,
            "IndexDirectory": db,
            "HttpPort": port,
            "DicomServerEnabled": false,
            "DicomPort": free_port(),
            "RemoteAccessAllowed": false,
            "AuthenticationEnabled": false,
            "HttpCompressionEnabled": false,
            "Plugins": [DICOMWEB_PLUGIN],
            "DicomWeb": { "Enable": true, "Root": "/dicom-web/", "Servers": servers },
        });
        let path = dir.path().join("orthanc.json");
        std::fs::write(&path, serde_json::to_vec_pretty(&config).unwrap()).unwrap();
        let log = std::fs::File::create(dir.path().join("orthanc.log")).unwrap();
        let child = Command::new(ORTHANC_BIN)
            .arg(&path)
            .stdout(Stdio::null())
            .stderr(log)
            .spawn()
            .expect("Orthanc starts");
        let o = Orthanc {
            port,
            child,
            _dir: dir,
        };
        let client = reqwest::Client::new();
        let start = Instant::now();
        loop {
            if let Ok(r) = client.get(o.url("/system")).send().await {
                if r.status().is_success() {
                    break;
                }
            }
            assert!(
                start.elapsed() < Duration::from_secs(30),
                "Orthanc did not start; log: {}",
                std::fs::read_to_string(o._dir.path().join("orthanc.log")).unwrap_or_default()
            );
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
        o
    }

    /// Orthanc's log so far (for failure messages).
    fn log(&self) -> String {
        std::fs::read_to_string(self._dir.path().join("orthanc.log")).unwrap_or_default()
    }

    fn url(&self, path: &str) -> String {
        format!("http://127.0.0.1:{}{path}", self.port)
    }

    /// Stores each file through Orthanc's REST API.
    async fn push(&self, files: &[PathBuf]) {
        let client = reqwest::Client::new();
        for f in files {
            let r = client
                .post(self.url("/instances"))
                .body(std::fs::read(f).unwrap())
                .send()
                .await
                .unwrap();
            assert!(r.status().is_success(), "Orthanc refused {}", f.display());
        }
    }
}

/// The phantom's DICOM export: CT slices and the NM multi-frame file.
struct PhantomDicom {
    _dir: tempfile::TempDir,
    ct: Vec<PathBuf>,
    nm: PathBuf,
}

fn phantom_dicom(seed: u64) -> PhantomDicom {
    let dir = tempfile::tempdir().unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_cardiofuse"))
        .args(["phantom", "--out"])
        .arg(dir.path())
        .args([
            "--seed",
            &seed.to_string(),
            "--preset",
            "small",
            "--format",
            "dicom",
        ])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let mut ct: Vec<PathBuf> = std::fs::read_dir(dir.path().join("dicom/cta"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    ct.sort();
    let nm = dir.path().join("dicom/spect.dcm");
    assert!(nm.exists() && !ct.is_empty());
    PhantomDicom { _dir: dir, ct, nm }
}

fn uid_of(file: &Path, tag: dicom_core::Tag) -> String {
    let obj = dicom_object::open_file(file).unwrap();
    obj.element(tag)
        .unwrap()
        .to_str()
        .unwrap()
        .trim_end_matches('\0')
        .trim()
        .to_owned()
}

fn study_uid(file: &Path) -> String {
    uid_of(file, dicom_dictionary_std::tags::STUDY_INSTANCE_UID)
}

fn series_uid(file: &Path) -> String {
    uid_of(file, dicom_dictionary_std::tags::SERIES_INSTANCE_UID)
}

/// The value the test cardiofuse gets for `--pacs`.
fn pacs_flag(name: &str, port: u16, extra: &str) -> String {
    format!("{name}=http://127.0.0.1:{port} profile=orthanc timeout-ms=2000 connect-timeout-ms=1000 {extra}")
}

async fn pull(app: &TestApp, body: &Value) -> (u16, Value) {
    let r = app
        .client
        .post(app.url("/v1/studies"))
        .json(body)
        .send()
        .await
        .unwrap();
    let status = r.status().as_u16();
    (status, r.json().await.unwrap_or(Value::Null))
}

/// Polls a study until it leaves `importing`.
async fn wait_study(app: &TestApp, id: &str) -> Value {
    let start = Instant::now();
    loop {
        let (status, v) = app.get_json(&format!("/v1/studies/{id}")).await;
        assert_eq!(status, 200, "{v}");
        if v["state"] != "importing" {
            return v;
        }
        assert!(
            start.elapsed() < Duration::from_secs(120),
            "still importing: {v}"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

/// Data-directory files that are neither the database nor empty directories.
fn stored_files(dir: &Path) -> Vec<PathBuf> {
    files_under(dir)
        .into_iter()
        .filter(|p| {
            !p.to_string_lossy().contains("cardiofuse.db") && p.as_os_str() != "cardiofuse.lock"
        })
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn orthanc_round_trip_pulls_ct_and_nm_by_uid_and_a_job_runs_on_them() {
    if !orthanc_available() {
        return;
    }
    let phantom = phantom_dicom(4101);
    let oport = free_port();
    let orthanc = Orthanc::start(oport, None).await;
    let mut files = phantom.ct.clone();
    files.push(phantom.nm.clone());
    orthanc.push(&files).await;

    let dir = tempfile::tempdir().unwrap();
    let app = TestApp::start_in(dir.path(), |c| {
        c.pacs = vec![pacs_flag("orthanc", oport, "")]
    })
    .await;
    let study = study_uid(&phantom.nm);
    assert_eq!(
        study,
        study_uid(&phantom.ct[0]),
        "the phantom's CT and NM share a study"
    );

    // no series named: the one series of each modality is picked
    let (s, ct) = pull(
        &app,
        &json!({"source": {"pacs": "orthanc", "study_instance_uid": study}, "modality": "CT"}),
    )
    .await;
    assert_eq!(s, 202, "{ct}");
    assert_eq!(ct["state"], "importing");
    assert_eq!(
        ct["source"]["series_instance_uid"],
        series_uid(&phantom.ct[0])
    );
    let (s, nm) = pull(&app, &json!({"source": {"pacs": "orthanc", "study_instance_uid": study, "series_instance_uid": series_uid(&phantom.nm)}, "modality": "NM"})).await;
    assert_eq!(s, 202, "{nm}");

    let ct = wait_study(&app, ct["id"].as_str().unwrap()).await;
    let nm = wait_study(&app, nm["id"].as_str().unwrap()).await;
    assert_eq!(ct["state"], "ready", "{ct}");
    assert_eq!(nm["state"], "ready", "{nm}");
    assert_eq!(ct["format"], "dicom_series");
    assert_eq!(ct["file_count"], phantom.ct.len());
    assert_eq!(nm["format"], "dicom_multi_frame");
    assert_eq!(ct["source"]["pacs"], "orthanc");

    // the pulled volumes are what the same files give when uploaded directly
    let direct = cardiofuse::imaging::load_study(&phantom.ct, &Default::default()).unwrap();
    assert_eq!(ct["dims"], json!(direct.volume.geometry.dims));
    let m = direct.volume.geometry.index_to_world();
    for r in 0..4 {
        for c in 0..4 {
            let got = ct["index_to_lps"][r][c].as_f64().unwrap();
            assert!((got - m[(r, c)]).abs() < 1e-9, "affine [{r}][{c}]");
        }
    }
    let direct_nm =
        cardiofuse::imaging::load_study(std::slice::from_ref(&phantom.nm), &Default::default())
            .unwrap();
    assert_eq!(nm["dims"], json!(direct_nm.volume.geometry.dims));

    // QIDO-RS on cardiofuse lists what it pulled
    let (s, series) = app
        .get_json(&format!("/dicom-web/studies/{study}/series"))
        .await;
    assert_eq!(s, 200);
    let mut counts: Vec<(String, i64)> = series
        .as_array()
        .unwrap()
        .iter()
        .map(|x| {
            (
                x["00080060"]["Value"][0].as_str().unwrap().to_owned(),
                x["00201209"]["Value"][0].as_i64().unwrap(),
            )
        })
        .collect();
    counts.sort();
    assert_eq!(
        counts,
        vec![
            ("CT".to_owned(), phantom.ct.len() as i64),
            ("NM".to_owned(), 1)
        ]
    );

    // a job runs on the pulled studies
    let job = app
        .submit_ok(&scanner_job(
            ct["id"].as_str().unwrap(),
            nm["id"].as_str().unwrap(),
        ))
        .await;
    let done = app
        .wait_for(&job, Duration::from_secs(300), |v| {
            ["succeeded", "failed", "cancelled"].contains(&v["state"].as_str().unwrap_or(""))
        })
        .await;
    assert_eq!(done["state"], "succeeded", "{done:#}");

    // a series the PACS does not hold, and a study it does not hold: 422 before anything exists
    let (s, p) = pull(&app, &json!({"source": {"pacs": "orthanc", "study_instance_uid": study, "series_instance_uid": "1.2.3"}, "modality": "CT"})).await;
    assert_eq!(s, 422, "{p}");
    assert!(
        p["detail"]
            .as_str()
            .unwrap()
            .contains(&series_uid(&phantom.nm)),
        "lists the series: {p}"
    );
    let (s, _) = pull(
        &app,
        &json!({"source": {"pacs": "orthanc", "study_instance_uid": "1.2.3.4"}, "modality": "CT"}),
    )
    .await;
    assert_eq!(s, 422);
    let (s, p) = pull(
        &app,
        &json!({"source": {"pacs": "elsewhere", "study_instance_uid": study}, "modality": "CT"}),
    )
    .await;
    assert_eq!(s, 422);
    assert!(p["detail"].as_str().unwrap().contains("orthanc"), "{p}");
    let (_, list) = app.get_json("/v1/studies").await;
    assert_eq!(list["items"].as_array().unwrap().len(), 2);
    app.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn orthanc_pushes_a_study_to_cardiofuse_stow_rs_and_it_appears_complete() {
    if !orthanc_available() {
        return;
    }
    let phantom = phantom_dicom(4102);
    let dir = tempfile::tempdir().unwrap();
    let app = TestApp::start_in(dir.path(), |_| {}).await;
    let oport = free_port();
    let orthanc = Orthanc::start(oport, Some(&format!("{}/dicom-web/", app.base))).await;
    let mut files = phantom.ct.clone();
    files.push(phantom.nm.clone());
    orthanc.push(&files).await;
    let study = study_uid(&phantom.nm);

    let client = reqwest::Client::new();
    let found: Value = client
        .post(orthanc.url("/tools/find"))
        .json(&json!({"Level": "Study", "Query": {"StudyInstanceUID": study}}))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    let orthanc_id = found[0].as_str().unwrap().to_owned();
    let r = client
        .post(orthanc.url("/dicom-web/servers/cardiofuse/stow"))
        .json(&json!({"Resources": [orthanc_id]}))
        .send()
        .await
        .unwrap();
    let status = r.status();
    let text = r.text().await.unwrap();
    assert!(
        status.is_success(),
        "Orthanc's STOW-RS push failed: {status} {text}\nOrthanc log:\n{}",
        orthanc.log()
    );

    // the study appears, complete: one cardiofuse study per series
    let (s, series) = app
        .get_json(&format!("/dicom-web/studies/{study}/series"))
        .await;
    assert_eq!(s, 200);
    let series = series.as_array().unwrap();
    assert_eq!(series.len(), 2, "{series:?}");
    let (_, list) = app.get_json("/v1/studies").await;
    let items = list["items"].as_array().unwrap();
    assert_eq!(items.len(), 2, "{list:#}");
    for item in items {
        assert_eq!(item["state"], "ready");
        match item["modality"].as_str().unwrap() {
            "CT" => {
                assert_eq!(item["file_count"], phantom.ct.len());
                assert_eq!(item["format"], "dicom_series");
            }
            "NM" => assert_eq!(item["format"], "dicom_multi_frame"),
            other => panic!("modality {other}"),
        }
    }
    let (_, studies) = app.get_json("/dicom-web/studies").await;
    assert_eq!(studies[0]["0020000D"]["Value"][0], study);
    assert_eq!(studies[0]["00201208"]["Value"][0], phantom.ct.len() + 1);
    let (_, instances) = app
        .get_json(&format!(
            "/dicom-web/studies/{study}/series/{}/instances",
            series_uid(&phantom.ct[0])
        ))
        .await;
    assert_eq!(instances.as_array().unwrap().len(), phantom.ct.len());

    // pushing again stores nothing new
    let r = client
        .post(orthanc.url("/dicom-web/servers/cardiofuse/stow"))
        .json(&json!({"Resources": [orthanc_id]}))
        .send()
        .await
        .unwrap();
    assert!(r.status().is_success());
    let (_, list) = app.get_json("/v1/studies").await;
    assert_eq!(list["items"].as_array().unwrap().len(), 2);
    app.stop().await;
}

/// How the proxy treats WADO-RS retrievals (QIDO-RS always passes).
#[derive(Clone, Copy, Debug, PartialEq)]
enum Fault {
    Http500,
    /// Forward only the first this many bytes of the response, then close.
    Truncate(usize),
    /// Send the response head and some bytes, then nothing.
    Stall,
    /// Close the connection without answering.
    Drop,
}

/// A TCP proxy in front of Orthanc; counts WADO-RS requests.
struct Proxy {
    port: u16,
    wado_requests: Arc<AtomicUsize>,
    task: tokio::task::JoinHandle<()>,
}

impl Drop for Proxy {
    fn drop(&mut self) {
        self.task.abort();
    }
}

async fn read_head(s: &mut TcpStream) -> Option<Vec<u8>> {
    let mut head = Vec::new();
    let mut buf = [0u8; 4096];
    while !head.windows(4).any(|w| w == b"\r\n\r\n") {
        let n = s.read(&mut buf).await.ok()?;
        if n == 0 {
            return None;
        }
        head.extend_from_slice(&buf[..n]);
    }
    Some(head)
}

/// A request or response head with `Connection: close`, so each connection carries one exchange.
fn one_shot(head: &[u8]) -> Vec<u8> {
    let text = String::from_utf8_lossy(head);
    let (top, _) = text.split_once("\r\n\r\n").unwrap();
    let mut out: Vec<&str> = top
        .split("\r\n")
        .filter(|l| !l.to_ascii_lowercase().starts_with("connection:"))
        .collect();
    out.push("Connection: close");
    format!("{}\r\n\r\n", out.join("\r\n")).into_bytes()
}

/// Copies at most `limit` bytes of the upstream response to the client.
async fn forward_at_most(up: &mut TcpStream, client: &mut TcpStream, limit: usize) {
    let mut sent = 0usize;
    let mut buf = vec![0u8; 8192];
    while sent < limit {
        let Ok(n) = up.read(&mut buf).await else {
            return;
        };
        if n == 0 {
            return;
        }
        let n = n.min(limit - sent);
        if client.write_all(&buf[..n]).await.is_err() {
            return;
        }
        sent += n;
    }
}

impl Proxy {
    async fn start(upstream: u16, fault: Fault) -> Proxy {
        let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
        let port = listener.local_addr().unwrap().port();
        let wado_requests = Arc::new(AtomicUsize::new(0));
        let count = Arc::clone(&wado_requests);
        let task = tokio::spawn(async move {
            loop {
                let Ok((mut client, _)) = listener.accept().await else {
                    return;
                };
                let count = Arc::clone(&count);
                tokio::spawn(async move {
                    let Some(head) = read_head(&mut client).await else {
                        return;
                    };
                    let line = String::from_utf8_lossy(&head)
                        .lines()
                        .next()
                        .unwrap_or("")
                        .to_owned();
                    let path = line.split(' ').nth(1).unwrap_or("");
                    // WADO-RS series retrieval: /dicom-web/studies/X/series/Y with nothing after
                    let is_wado = path.split('/').filter(|s| !s.is_empty()).count() == 5
                        && path.contains("/series/")
                        && !path.contains('?');
                    let mut up = TcpStream::connect(("127.0.0.1", upstream)).await.unwrap();
                    if !is_wado {
                        up.write_all(&one_shot(&head)).await.unwrap();
                        // the response says `Connection: close` too, so the client never
                        // reuses a connection this task is about to close
                        if let Some(resp) = read_head(&mut up).await {
                            let split = resp.windows(4).position(|w| w == b"\r\n\r\n").unwrap() + 4;
                            let _ = client.write_all(&one_shot(&resp[..split])).await;
                            let _ = client.write_all(&resp[split..]).await;
                            let _ = tokio::io::copy(&mut up, &mut client).await;
                        }
                        return;
                    }
                    count.fetch_add(1, Ordering::SeqCst);
                    match fault {
                        Fault::Http500 => {
                            let _ = client
                                .write_all(b"HTTP/1.1 500 Internal Server Error\r\nContent-Length: 4\r\nConnection: close\r\n\r\noops")
                                .await;
                        }
                        Fault::Drop => {}
                        Fault::Truncate(limit) => {
                            up.write_all(&one_shot(&head)).await.unwrap();
                            forward_at_most(&mut up, &mut client, limit).await;
                        }
                        Fault::Stall => {
                            up.write_all(&one_shot(&head)).await.unwrap();
                            forward_at_most(&mut up, &mut client, 2000).await;
                            // hold the connection open, silent, past the client's read timeout
                            tokio::time::sleep(Duration::from_secs(30)).await;
                        }
                    }
                });
            }
        });
        Proxy {
            port,
            wado_requests,
            task,
        }
    }
}

/// Runs one fault: the pull is accepted, the study ends `failed` with a
/// problem naming the PACS, retries are bounded, nothing is stored.
async fn fault_case(fault: Fault, expect_in_detail: &str) {
    if !orthanc_available() {
        return;
    }
    let phantom = phantom_dicom(4103);
    let oport = free_port();
    let orthanc = Orthanc::start(oport, None).await;
    orthanc.push(&phantom.ct).await;
    let proxy = Proxy::start(oport, fault).await;
    let dir = tempfile::tempdir().unwrap();
    let app = TestApp::start_in(dir.path(), |c| {
        c.pacs = vec![pacs_flag("flaky", proxy.port, "retries=2")];
    })
    .await;
    let study = study_uid(&phantom.ct[0]);
    let (s, v) = pull(
        &app,
        &json!({"source": {"pacs": "flaky", "study_instance_uid": study}, "modality": "CT"}),
    )
    .await;
    assert_eq!(s, 202, "{v}");
    let v = wait_study(&app, v["id"].as_str().unwrap()).await;
    assert_eq!(v["state"], "failed", "{v}");
    assert_eq!(
        v["problem"]["type"], "urn:cardiofuse:problem:pacs-unavailable",
        "{v}"
    );
    let detail = v["problem"]["detail"].as_str().unwrap();
    assert!(
        detail.contains("flaky") && detail.contains(expect_in_detail),
        "{fault:?}: {detail}"
    );
    assert_eq!(v["attempts"], 3, "{v}");
    assert_eq!(
        proxy.wado_requests.load(Ordering::SeqCst),
        3,
        "1 + retries=2 WADO-RS requests"
    );
    // nothing half-stored: no study row, no file
    assert_eq!(
        app.get_json(&format!("/v1/studies/{}/volume", v["id"].as_str().unwrap()))
            .await
            .0,
        404
    );
    let left = stored_files(&app.data_dir);
    assert!(left.is_empty(), "left behind: {left:?}");
    // a failed import can be deleted
    let r = app
        .client
        .delete(app.url(&format!("/v1/studies/{}", v["id"].as_str().unwrap())))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 204);
    app.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn pacs_answering_500_fails_the_study_after_bounded_retries() {
    fault_case(Fault::Http500, "HTTP 500").await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn pacs_truncating_the_multipart_body_fails_the_study_and_keeps_nothing() {
    fault_case(Fault::Truncate(300_000), "cut off").await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn pacs_stalling_past_the_read_timeout_fails_the_study() {
    fault_case(Fault::Stall, "").await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn pacs_dropping_the_connection_fails_the_study() {
    fault_case(Fault::Drop, "").await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn pacs_down_at_request_time_is_502_and_creates_nothing() {
    // no Orthanc needed: nothing listens on the port
    let dir = tempfile::tempdir().unwrap();
    let port = free_port();
    let app = TestApp::start_in(dir.path(), |c| {
        c.pacs = vec![pacs_flag("down", port, "retries=1")]
    })
    .await;
    let (s, p) = pull(
        &app,
        &json!({"source": {"pacs": "down", "study_instance_uid": "1.2.3"}, "modality": "CT"}),
    )
    .await;
    assert_eq!(s, 502, "{p}");
    assert_eq!(p["type"], "urn:cardiofuse:problem:pacs-unavailable");
    let d = p["detail"].as_str().unwrap();
    assert!(
        d.contains("down") && d.contains("2 attempts") && d.contains("cannot reach"),
        "{d}"
    );
    let (_, list) = app.get_json("/v1/studies").await;
    assert_eq!(list["items"], json!([]));
    assert!(stored_files(&app.data_dir).is_empty());
    app.stop().await;
}

/// A job runner standing in for the DICOM result writers: its one artifact is
/// a DICOM object (the phantom's NM file), listed as `application/dicom`, and
/// a NIfTI beside it that delivery must leave alone.
struct DicomArtifactRunner(PathBuf);

impl cardiofuse::jobs::JobRunner for DicomArtifactRunner {
    fn run(
        &self,
        request: &cardiofuse::pipeline::PipelineRequest,
        _: &dyn cardiofuse::pipeline::Progress,
        _: &cardiofuse::cancel::CancelFlag,
    ) -> Result<cardiofuse::pipeline::PipelineOutput, cardiofuse::pipeline::PipelineError> {
        std::fs::copy(&self.0, request.output_dir.join("result.dcm")).unwrap();
        std::fs::write(request.output_dir.join("notes.txt"), b"not DICOM").unwrap();
        Ok(cardiofuse::pipeline::PipelineOutput {
            artifacts: vec![
                cardiofuse::pipeline::ArtifactFile {
                    name: "result.dcm".into(),
                    media_type: "application/dicom".into(),
                },
                cardiofuse::pipeline::ArtifactFile {
                    name: "notes.txt".into(),
                    media_type: "text/plain".into(),
                },
            ],
            stage_seconds: Vec::new(),
            metrics: Vec::new(),
            review: None,
        })
    }
}

async fn wait_delivery(app: &TestApp, job: &str, state: &str) -> Value {
    let start = Instant::now();
    loop {
        let (status, v) = app.get_json(&format!("/v1/jobs/{job}/delivery")).await;
        if status == 200 && v["state"] == state {
            return v;
        }
        assert!(
            start.elapsed() < Duration::from_secs(60),
            "delivery not {state}: {status} {v}"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn delivery_to_a_down_pacs_fails_without_losing_results_and_the_retry_delivers() {
    if !orthanc_available() {
        return;
    }
    let phantom = phantom_dicom(4104);
    let oport = free_port();
    let dir = tempfile::tempdir().unwrap();
    let runner: Arc<dyn cardiofuse::jobs::JobRunner> =
        Arc::new(DicomArtifactRunner(phantom.nm.clone()));
    let app = TestApp::start_with(
        dir.path(),
        |c| c.pacs = vec![pacs_flag("archive", oport, "retries=1")],
        Some(runner),
    )
    .await;
    let (cta, spect) = app.upload_pair().await;
    let mut body = scanner_job(&cta, &spect);
    body["deliver"] = json!({"pacs": "nowhere"});
    let r = app.submit(&body, None).await;
    assert_eq!(
        r.status().as_u16(),
        422,
        "an unknown PACS is refused at submission"
    );
    body["deliver"] = json!({"pacs": "archive"});
    let job = app.submit_ok(&body).await;
    let done = app.wait_for_state(&job, "succeeded").await;
    assert_eq!(done["state"], "succeeded");

    // nothing listens on the port yet: delivery fails after 1 + retries attempts
    let failed = wait_delivery(&app, &job, "failed").await;
    assert_eq!(failed["attempts"], 2, "{failed}");
    assert_eq!(
        failed["problem"]["type"],
        "urn:cardiofuse:problem:pacs-unavailable"
    );
    assert!(failed["problem"]["detail"]
        .as_str()
        .unwrap()
        .contains("archive"));
    let (_, job_now) = app.get_json(&format!("/v1/jobs/{job}")).await;
    assert_eq!(
        job_now["state"], "succeeded",
        "a failed delivery leaves the job as it was"
    );
    let r = app
        .client
        .get(app.url(&format!("/v1/jobs/{job}/artifacts/result.dcm")))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 200);
    assert_eq!(
        r.bytes().await.unwrap().as_ref(),
        std::fs::read(&phantom.nm).unwrap().as_slice()
    );

    // the archive comes up; the retry delivers the DICOM artifact only
    let orthanc = Orthanc::start(oport, None).await;
    let r = app
        .client
        .post(app.url(&format!("/v1/jobs/{job}/deliver")))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 202);
    let delivered = wait_delivery(&app, &job, "delivered").await;
    assert_eq!(delivered["instances"], 1, "{delivered}");
    let sop = uid_of(&phantom.nm, dicom_dictionary_std::tags::SOP_INSTANCE_UID);
    let found: Value = reqwest::Client::new()
        .get(orthanc.url(&format!("/dicom-web/instances?SOPInstanceUID={sop}")))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(
        found.as_array().map(Vec::len),
        Some(1),
        "Orthanc holds the delivered object: {found}"
    );
    let stats: Value = reqwest::Client::new()
        .get(orthanc.url("/statistics"))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(
        stats["CountInstances"], 1,
        "only the application/dicom artifact was sent"
    );

    // a job without `deliver` has nothing to retry
    let plain = app.submit_ok(&scanner_job(&cta, &spect)).await;
    app.wait_for_state(&plain, "succeeded").await;
    let r = app
        .client
        .post(app.url(&format!("/v1/jobs/{plain}/deliver")))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 422);
    app.stop().await;
}
