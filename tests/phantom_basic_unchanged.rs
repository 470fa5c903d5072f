//! The basic family must stay bit-for-bit what it was before the clinical
//! family was added: the committed evaluation and the trained models were made
//! from it. The digests below were produced by main at 44bcdca.

use cardiofuse::phantom::{self, PhantomConfig, Preset};
use sha2::{Digest, Sha256};

fn digest(bytes: impl IntoIterator<Item = u8>) -> String {
    let mut h = Sha256::new();
    h.update(bytes.into_iter().collect::<Vec<u8>>());
    format!("{:x}", h.finalize())
}

fn digests(seed: u64) -> [String; 5] {
    let p = phantom::generate(&PhantomConfig::preset(Preset::Small, seed)).unwrap();
    [
        digest(p.cta.data.iter().flat_map(|v| v.to_le_bytes())),
        digest(p.cta_labels.data.iter().copied()),
        digest(p.spect.data.iter().flat_map(|v| v.to_le_bytes())),
        digest(p.spect_labels.data.iter().copied()),
        digest(p.truth.to_json().into_bytes()),
    ]
}

#[test]
fn basic_family_regression_small_seed_3_images_and_truth_are_unchanged() {
    let d = digests(3);
    println!("{d:#?}");
    assert_eq!(d, EXPECTED_SEED_3.map(String::from));
}

/// SHA-256 of CTA (f32 LE), CTA labels, SPECT (f32 LE), SPECT labels, truth.json text.
const EXPECTED_SEED_3: [&str; 5] = [
    "4258ae1de964f33f0e1ac7be257efa739d514ea0d4d659642436a42fa2474311",
    "57a134810c92c38d59be68e46cbb8972859bb61a6779d18f819470b94808fa8d",
    "6d6f6006a9f1c38a50d269287fb3a65bc48916ba4aad3d84b5f40fab081c7dde",
    "7c653f032277f8c651ba65b0b388355ddab1032e5d634a216eb1ec89467db532",
    "e0602e5f1be5394bf65852caa707f6dba3b85636608c2ae0ebbd0ee8825650fa",
];
