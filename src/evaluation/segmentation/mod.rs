//! Segmentation tooling against the phantom's truth: training samples for the
//! U-Nets and the models' own evaluation. It lives here, not in
//! `segmentation/`, so the segmentation stage the jobs run never imports the
//! phantom.
//!
//! - [`dataset`]: labelled cases (cohort folders or generated in memory) and
//!   their network-ready samples (`.npy`).
//! - [`cohort`]: training export and the per-case evaluation over a cohort.
//! - [`evaluate`]: Dice and epicardial surface distance against the truth.

pub mod cohort;
pub mod dataset;
pub mod evaluate;
