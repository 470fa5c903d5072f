//! The viewer's files: the vendored niivue bundle is byte-for-byte the file of
//! the npm package `ui/package-lock.json` pins (npm ci checks the tarball
//! against the lock file's integrity, so the chain is lock → installed
//! package → vendored copy), and the server serves the embedded page without
//! a token, with its security headers.

mod common;

use common::*;
use serde_json::Value;
use std::path::PathBuf;

fn ui_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("ui")
}

fn json(path: PathBuf) -> Value {
    let bytes = std::fs::read(&path).unwrap_or_else(|e| {
        panic!(
            "{}: {e} (run scripts/setup.sh: it runs npm ci in ui/)",
            path.display()
        )
    });
    serde_json::from_slice(&bytes).unwrap()
}

#[test]
fn vendored_niivue_is_the_file_of_the_locked_package() {
    let version = cardiofuse::service::ui::NIIVUE_VERSION;
    let lock = json(ui_dir().join("package-lock.json"));
    let locked = &lock["packages"]["node_modules/@niivue/niivue"];
    assert_eq!(
        locked["version"], version,
        "package-lock.json pins another niivue"
    );
    let integrity = locked["integrity"].as_str().unwrap();
    assert!(integrity.starts_with("sha512-"), "{integrity}");
    assert_eq!(
        lock["packages"][""]["dependencies"]["@niivue/niivue"], version,
        "package.json must pin the exact version the bundle's name carries"
    );
    // what npm ci installed, and the integrity it verified the tarball against
    let installed = json(ui_dir().join("node_modules/.package-lock.json"));
    assert_eq!(
        installed["packages"]["node_modules/@niivue/niivue"]["integrity"], integrity,
        "ui/node_modules was not installed from this lock file: run scripts/setup.sh"
    );
    let package = json(ui_dir().join("node_modules/@niivue/niivue/package.json"));
    assert_eq!(package["version"], version);
    let upstream =
        std::fs::read(ui_dir().join("node_modules/@niivue/niivue/dist/niivue.umd.js")).unwrap();
    let vendored = std::fs::read(ui_dir().join(format!("vendor/niivue-{version}.umd.js"))).unwrap();
    assert!(
        upstream == vendored,
        "ui/vendor/niivue-{version}.umd.js differs from the npm package's dist/niivue.umd.js: copy it again (scripts/setup.sh says how)"
    );
}

#[tokio::test]
async fn the_page_and_its_assets_are_served_without_a_token_with_security_headers() {
    let dir = tempfile::tempdir().unwrap();
    let app = TestApp::start_in(dir.path(), |_| {}).await;
    let no_redirect = reqwest::Client::builder()
        .redirect(reqwest::redirect::Policy::none())
        .build()
        .unwrap();
    let r = no_redirect.get(app.url("/ui")).send().await.unwrap();
    assert_eq!(r.status(), 308);
    assert_eq!(r.headers()["location"], "/ui/");

    let index = std::fs::read_to_string(ui_dir().join("index.html")).unwrap();
    for path in ["/ui/", "/ui/jobs/0190a3a0-0000-7000-8000-000000000000"] {
        let r = app.client.get(app.url(path)).send().await.unwrap();
        assert_eq!(r.status(), 200, "{path}");
        assert_eq!(r.headers()["content-type"], "text/html; charset=utf-8");
        let csp = r.headers()["content-security-policy"]
            .to_str()
            .unwrap()
            .to_owned();
        assert!(
            csp.contains("default-src 'self'") && csp.contains("script-src 'self'"),
            "{csp}"
        );
        assert!(!csp.contains("unsafe-eval"), "{csp}");
        assert_eq!(r.headers()["x-content-type-options"], "nosniff");
        assert_eq!(
            r.text().await.unwrap(),
            index,
            "{path} serves the embedded page"
        );
    }
    for name in ["app.js", "api.js", "viewer.js", "polar.js", "style.css"] {
        let r = app
            .client
            .get(app.url(&format!("/ui/assets/{name}")))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 200, "{name}");
        let body = r.text().await.unwrap();
        assert_eq!(
            body,
            std::fs::read_to_string(ui_dir().join(name)).unwrap(),
            "{name}"
        );
    }
    let r = app
        .client
        .get(app.url("/ui/assets/../Cargo.toml"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 404);
    let r = app
        .client
        .get(app.url("/ui/assets/secret.js"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 404);

    let r = app
        .client
        .get(app.url(cardiofuse::service::ui::NIIVUE_PATH))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    assert!(r.headers()["cache-control"]
        .to_str()
        .unwrap()
        .contains("immutable"));
    assert_eq!(
        r.headers()["content-type"],
        "text/javascript; charset=utf-8"
    );
    let bytes = r.bytes().await.unwrap();
    let vendored = std::fs::read(ui_dir().join(format!(
        "vendor/niivue-{}.umd.js",
        cardiofuse::service::ui::NIIVUE_VERSION
    )))
    .unwrap();
    assert!(bytes.as_ref() == vendored.as_slice());
    app.stop().await;
}

#[test]
fn every_asset_the_page_names_is_one_the_server_embeds() {
    let index = std::fs::read_to_string(ui_dir().join("index.html")).unwrap();
    let ui_rs = std::fs::read_to_string(ui_dir().join("../src/service/ui.rs")).unwrap();
    let named: Vec<&str> = index
        .split("/ui/assets/")
        .skip(1)
        .map(|s| s.split('"').next().unwrap())
        .collect();
    assert_eq!(named, ["style.css", "app.js"]);
    // the modules app.js imports
    let app = std::fs::read_to_string(ui_dir().join("app.js")).unwrap();
    let imports: Vec<&str> = app
        .lines()
        .filter_map(|l| {
            l.strip_prefix("import ")?
                .split("\"./")
                .nth(1)?
                .split('"')
                .next()
        })
        .collect();
    assert_eq!(imports, ["api.js", "viewer.js", "polar.js"]);
    for name in named.iter().chain(&imports) {
        assert!(
            ui_rs.contains(&format!("include_str!(\"../../ui/{name}\")")),
            "{name} is not embedded in src/service/ui.rs"
        );
    }
    assert!(index.contains(cardiofuse::service::ui::NIIVUE_PATH));
    assert!(cardiofuse::service::ui::NIIVUE_PATH.contains(cardiofuse::service::ui::NIIVUE_VERSION));
}
