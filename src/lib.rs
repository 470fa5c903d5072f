//! cardiofuse: fusion of cardiac SPECT myocardial perfusion images with coronary CTA.
//!
//! The domain core (`imaging`, `registration`, …) is pure library code: it never
//! imports axum, sqlx or tokio. The HTTP service is layered on top of it.
#![warn(missing_docs)]

pub mod auth;
pub mod cancel;
pub mod cli;
pub mod config;
pub mod evaluation;
pub mod fusion;
pub mod imaging;
pub mod jobs;
pub mod landmarks;
pub mod metrics;
pub mod phantom;
pub mod pipeline;
pub mod pointcloud;
pub mod registration;
pub mod segmentation;
pub mod service;
pub mod store;
pub mod telemetry;
