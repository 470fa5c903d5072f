//! Memory drill: hostile uploads (NIfTI headers declaring gigabytes, deflated
//! DICOM parts that inflate to tens of megabytes each, a zip bomb) sent in
//! parallel to a server whose decode gate is sized to a memory budget. Every
//! one must end in a 4xx/503 problem+json, and the process's peak resident
//! memory must grow by less than the configured decode budget. One test in
//! its own binary, so the peak (VmHWM) is this drill's alone.

mod common;
mod imaging_support;

use common::*;
use std::io::Write;

const MAX_DECOMPRESSED: u64 = 64 << 20;
const MAX_VOXELS: u64 = 8 << 20;
const SLOTS: usize = 2;

/// Peak and current resident set of this process, bytes.
fn rss() -> (u64, u64) {
    let status = std::fs::read_to_string("/proc/self/status").unwrap();
    let field = |name: &str| -> u64 {
        status
            .lines()
            .find(|l| l.starts_with(name))
            .and_then(|l| l.split_whitespace().nth(1))
            .and_then(|v| v.parse::<u64>().ok())
            .map_or(0, |kb| kb * 1024)
    };
    (field("VmHWM:"), field("VmRSS:"))
}

fn gzip(bytes: &[u8]) -> Vec<u8> {
    let mut e = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::fast());
    e.write_all(bytes).unwrap();
    e.finish().unwrap()
}

/// A NIfTI-1 header (from the imaging writer) declaring `dims` of float64,
/// followed by `tail` zero bytes, gzipped.
fn nifti_declaring(dims: [i16; 3], tail: usize) -> Vec<u8> {
    let mut header = nifti_plain(&spect_volume())[..352].to_vec();
    for (i, d) in dims.iter().enumerate() {
        header[42 + 2 * i..44 + 2 * i].copy_from_slice(&d.to_le_bytes());
    }
    header[70..72].copy_from_slice(&64i16.to_le_bytes()); // DT_FLOAT64
    header[72..74].copy_from_slice(&64i16.to_le_bytes()); // bitpix
    header.resize(352 + tail, 0);
    gzip(&header)
}

/// A valid CT slice of `side`² zero pixels (2 bytes each) in the deflated
/// transfer syntax: a few hundred kilobytes that inflate to `2 × side²` bytes.
fn deflated_dicom(side: u16, z: f64) -> Vec<u8> {
    let mut s = imaging_support::fixture::CtSlice::at(z, "2.25.4242");
    s.rows = side;
    s.cols = side;
    s.pixels = vec![0; side as usize * side as usize];
    s.bytes_in("1.2.840.10008.1.2.1.99")
}

/// A zip holding one member of `bytes` zeros.
fn zip_bomb(bytes: usize) -> Vec<u8> {
    let mut w = zip::ZipWriter::new(std::io::Cursor::new(Vec::new()));
    w.start_file::<_, ()>(
        "a.dcm",
        zip::write::SimpleFileOptions::default()
            .compression_method(zip::CompressionMethod::Deflated),
    )
    .unwrap();
    let zeros = vec![0u8; 1 << 20];
    for _ in 0..bytes >> 20 {
        w.write_all(&zeros).unwrap();
    }
    w.finish().unwrap().into_inner()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn hostile_uploads_in_parallel_stay_within_the_decode_budget() {
    let budget = SLOTS as u64 * (MAX_DECOMPRESSED + 4 * MAX_VOXELS);
    let dir = tempfile::tempdir().unwrap();
    let app = TestApp::start_in(dir.path(), |c| {
        c.max_decompressed_bytes = MAX_DECOMPRESSED;
        c.max_voxels = MAX_VOXELS;
        c.decode_slots = SLOTS;
        c.decode_memory_budget_bytes = budget;
    })
    .await;
    let mut uploads: Vec<(&str, Vec<Vec<u8>>)> = Vec::new();
    for _ in 0..3 {
        uploads.push((
            "nifti-2GiB-declared",
            vec![nifti_declaring([2047, 2047, 64], 1 << 20)],
        ));
        uploads.push((
            "nifti-13M-voxels",
            vec![nifti_declaring([240, 240, 240], 1 << 20)],
        ));
        // each part alone fits the limit; three together inflate to 3 × 32 MiB
        uploads.push((
            "dicom-deflate-x3",
            (0..3)
                .map(|k| deflated_dicom(4096, 2.0 * k as f64))
                .collect(),
        ));
        uploads.push(("zip-256MiB", vec![zip_bomb(256 << 20)]));
    }
    let sent: u64 = uploads
        .iter()
        .flat_map(|(_, f)| f)
        .map(|f| f.len() as u64)
        .sum();
    // reset the peak to the current resident set (Linux clear_refs "5")
    std::fs::write("/proc/self/clear_refs", "5").unwrap();
    let (_, rss_before) = rss();
    let server = &app;
    let results =
        futures_util::future::join_all(uploads.into_iter().map(|(kind, files)| async move {
            let mut form = reqwest::multipart::Form::new().text("modality", "CT");
            for (i, f) in files.into_iter().enumerate() {
                form = form.part(
                    "file",
                    reqwest::multipart::Part::bytes(f).file_name(format!("f{i}")),
                );
            }
            let r = server
                .client
                .post(server.url("/v1/studies"))
                .multipart(form)
                .send()
                .await
                .unwrap();
            let status = r.status().as_u16();
            let media = r.headers()["content-type"].to_str().unwrap().to_owned();
            let body: serde_json::Value = r.json().await.unwrap();
            (kind, status, media, body)
        }))
        .await;
    let (peak, _) = rss();
    let mut by_status = std::collections::BTreeMap::<(u16, &str), usize>::new();
    for (kind, status, media, body) in &results {
        assert!(
            (400..500).contains(status) || *status == 503,
            "{kind}: {status} {body}"
        );
        assert_eq!(media, "application/problem+json", "{kind}");
        *by_status.entry((*status, *kind)).or_default() += 1;
    }
    let grown = peak.saturating_sub(rss_before);
    eprintln!(
        "memory drill: {} hostile uploads ({} MiB sent) -> {:?}; RSS before {} MiB, peak {} MiB \
         (+{} MiB); decode budget {} MiB ({SLOTS} slots)",
        results.len(),
        sent >> 20,
        by_status,
        rss_before >> 20,
        peak >> 20,
        grown >> 20,
        budget >> 20
    );
    assert!(
        grown < budget,
        "peak RSS grew by {grown} bytes, over the {budget}-byte budget"
    );
    // one of each alone (the gate free): each is refused as too large by its own limit
    for (kind, files) in [
        (
            "nifti-2GiB-declared",
            vec![nifti_declaring([2047, 2047, 64], 1 << 20)],
        ),
        (
            "dicom-deflate-x3",
            (0..3)
                .map(|k| deflated_dicom(4096, 2.0 * k as f64))
                .collect(),
        ),
        ("zip-256MiB", vec![zip_bomb(256 << 20)]),
    ] {
        let mut form = reqwest::multipart::Form::new().text("modality", "CT");
        for (i, f) in files.into_iter().enumerate() {
            form = form.part(
                "file",
                reqwest::multipart::Part::bytes(f).file_name(format!("f{i}")),
            );
        }
        let r = app
            .client
            .post(app.url("/v1/studies"))
            .multipart(form)
            .send()
            .await
            .unwrap();
        let status = r.status().as_u16();
        let body: serde_json::Value = r.json().await.unwrap();
        assert_eq!(status, 413, "{kind}: {body}");
    }
    let (peak, _) = rss();
    eprintln!(
        "memory drill: after one of each alone, peak {} MiB",
        peak >> 20
    );
    assert!(peak.saturating_sub(rss_before) < budget);
    let (_, list) = app.get_json("/v1/studies").await;
    assert_eq!(list["items"].as_array().unwrap().len(), 0);
    app.stop().await;
}
