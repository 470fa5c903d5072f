//! Disk-full drill: the data directory on a small tmpfs. Uploads that hit
//! ENOSPC (or that the free-space check refuses) end in 507 problem+json with
//! nothing half-written, everything already stored still downloads
//! byte-identical, the database stays consistent with the directory, and
//! uploads succeed again once DELETEs free space. Needs root (CI runs as
//! root); where mounting is impossible the test says so and skips.

mod common;

use cardiofuse::imaging::{Geometry, Volume};
use common::*;
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::Command;

/// A tmpfs mounted for the test's life.
struct Tmpfs {
    path: PathBuf,
    _dir: tempfile::TempDir,
}

impl Tmpfs {
    /// Mounts `bytes` of tmpfs, or says why not.
    fn mount(bytes: u64) -> Result<Self, String> {
        let dir = tempfile::tempdir().map_err(|e| e.to_string())?;
        let out = Command::new("mount")
            .args(["-t", "tmpfs", "-o", &format!("size={bytes}"), "tmpfs"])
            .arg(dir.path())
            .output()
            .map_err(|e| format!("cannot run mount: {e}"))?;
        if !out.status.success() {
            return Err(String::from_utf8_lossy(&out.stderr).trim().to_owned());
        }
        Ok(Tmpfs {
            path: dir.path().join("data"),
            _dir: dir,
        })
    }
}

impl Drop for Tmpfs {
    fn drop(&mut self) {
        if let Some(mount) = self.path.parent() {
            let _ = Command::new("umount").arg("-l").arg(mount).status();
        }
    }
}

/// A volume of incompressible values (an LCG), `.nii` bytes of about `4 × n³`.
fn noisy_nifti(n: usize, seed: u32) -> Vec<u8> {
    let g = Geometry::axis_aligned([n, n, n], [1.0, 1.0, 1.0], [0.0, 0.0, 0.0]).unwrap();
    let mut x = seed.wrapping_mul(2_654_435_761).wrapping_add(1);
    let data = (0..g.voxel_count())
        .map(|_| {
            x = x.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
            (x >> 8) as f32
        })
        .collect();
    nifti_plain(&Volume::new(g, data).unwrap())
}

fn study_dirs(data: &Path) -> usize {
    std::fs::read_dir(data.join("studies"))
        .map(|d| d.count())
        .unwrap_or(0)
}

#[tokio::test]
async fn a_full_disk_is_507_with_nothing_half_written_and_recovers_when_space_returns() {
    let fs = match Tmpfs::mount(12 << 20) {
        Ok(fs) => fs,
        Err(why) => {
            eprintln!("SKIPPED disk-full drill: cannot mount a tmpfs ({why}); run as root");
            return;
        }
    };
    let app = TestApp::start_in(&fs.path, |c| {
        c.disk_reserve_bytes = 0;
        c.min_free_disk_bytes = 0;
    })
    .await;
    let mut stored: Vec<(String, String)> = Vec::new();
    let mut refused: Option<Value> = None;
    for seed in 0..40 {
        let r = app.upload(noisy_nifti(56, seed), "CT", "v.nii").await;
        let status = r.status().as_u16();
        let body: Value = r.json().await.unwrap();
        if status == 201 {
            stored.push((
                body["id"].as_str().unwrap().to_owned(),
                body["volume"]["sha256"].as_str().unwrap().to_owned(),
            ));
            continue;
        }
        assert_eq!(status, 507, "{body}");
        refused = Some(body);
        break;
    }
    let problem = refused.expect("the 12 MiB file system never filled");
    assert_eq!(
        problem["type"],
        "urn:cardiofuse:problem:insufficient-storage"
    );
    assert!(
        problem["detail"].as_str().unwrap().contains("storage"),
        "{problem}"
    );
    assert!(!stored.is_empty(), "not even one upload fitted");
    eprintln!(
        "disk-full drill: {} uploads stored on 12 MiB, then 507: {}",
        stored.len(),
        problem["detail"]
    );

    // nothing half-written: no staged files, one directory per row
    assert!(files_under(&fs.path.join("tmp")).is_empty());
    let (status, list) = app.get_json("/v1/studies?limit=100").await;
    assert_eq!(status, 200);
    assert_eq!(list["items"].as_array().unwrap().len(), stored.len());
    assert_eq!(study_dirs(&fs.path), stored.len());
    // everything stored still downloads, byte-identical
    for (id, sha) in &stored {
        let r = app
            .client
            .get(app.url(&format!("/v1/studies/{id}/volume")))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 200);
        assert_eq!(&sha256_hex(&r.bytes().await.unwrap()), sha);
    }
    // readiness is not admission: the replica stays in its Service
    let (status, ready) = app.get_json("/readyz").await;
    assert_eq!(status, 200, "{ready}");

    // DELETEs free space; uploads then succeed again
    for (id, _) in stored.iter().take(2) {
        let r = app
            .client
            .delete(app.url(&format!("/v1/studies/{id}")))
            .send()
            .await
            .unwrap();
        assert!(r.status().is_success(), "{}", r.status());
    }
    let r = app.upload(noisy_nifti(56, 999), "CT", "v.nii").await;
    assert_eq!(r.status().as_u16(), 201);
    app.stop().await;
}
