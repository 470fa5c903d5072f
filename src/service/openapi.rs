//! The OpenAPI document (utoipa) and the router it is generated from.
//!
//! `cardiofuse openapi` writes [`document`] to `openapi/openapi.json`; a test
//! fails when the committed file differs, so the document cannot drift.

use super::{deliver, dicomweb, health, jobs, studies, AppState};
use axum::extract::DefaultBodyLimit;
use std::convert::Infallible;
use tower_http::limit::RequestBodyLimitLayer;
use utoipa::OpenApi;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

/// Where `cardiofuse openapi` writes the document, relative to the repository root.
pub const OPENAPI_PATH: &str = "openapi/openapi.json";

#[derive(OpenApi)]
#[openapi(
    info(
        title = "cardiofuse",
        description = "Fusion of cardiac SPECT myocardial perfusion images with coronary CTA. \
Upload a CTA (modality CT) and a SPECT (modality NM) study, submit a job, follow its progress, \
download the SPECT resampled on the CTA grid with its transform and report. World space is DICOM \
patient LPS in millimetres; every error is application/problem+json.",
        license(name = "Apache-2.0", identifier = "Apache-2.0")
    ),
    tags(
        (name = "studies", description = "Upload and manage studies"),
        (name = "jobs", description = "Fusion jobs: submit, follow, cancel"),
        (name = "artifacts", description = "Results of succeeded jobs"),
        (name = "operations", description = "Health, readiness and metrics"),
        (name = "dicomweb", description = "DICOMweb peer: STOW-RS to push instances, QIDO-RS over what cardiofuse holds"),
    )
)]
struct ApiDoc;

/// Every documented route, with the upload's own body limit (`upload_limit` bytes).
pub fn api_router(upload_limit: usize) -> OpenApiRouter<AppState> {
    let (schemas, paths, upload) = routes!(studies::upload_study);
    let upload = upload
        .layer::<_, Infallible>(DefaultBodyLimit::disable())
        .layer::<_, Infallible>(RequestBodyLimitLayer::new(upload_limit));
    OpenApiRouter::with_openapi(ApiDoc::openapi())
        .routes((schemas, paths, upload))
        .routes(limited(
            routes!(dicomweb::server::stow, dicomweb::server::qido_studies),
            upload_limit,
        ))
        .routes(limited(routes!(dicomweb::server::stow_study), upload_limit))
        .routes(routes!(dicomweb::server::qido_series))
        .routes(routes!(dicomweb::server::qido_instances))
        .routes(routes!(studies::list_studies))
        .routes(routes!(studies::get_study, studies::delete_study))
        .routes(routes!(studies::get_study_volume))
        .routes(routes!(jobs::submit_job, jobs::list_jobs))
        .routes(routes!(jobs::get_job))
        .routes(routes!(jobs::cancel_job))
        .routes(routes!(deliver::get_delivery))
        .routes(routes!(deliver::retry_delivery))
        .routes(routes!(jobs::job_events))
        .routes(routes!(jobs::list_artifacts))
        .routes(routes!(jobs::get_artifact))
        .routes(routes!(health::methods))
        .routes(routes!(health::healthz))
        .routes(routes!(health::readyz))
        .routes(routes!(health::metrics))
}

type Routes = (
    Vec<(
        String,
        utoipa::openapi::RefOr<utoipa::openapi::schema::Schema>,
    )>,
    utoipa::openapi::path::Paths,
    axum::routing::MethodRouter<AppState>,
);

/// Gives routes that take an upload-sized body the upload's limit.
fn limited(routes: Routes, upload_limit: usize) -> Routes {
    let (schemas, paths, router) = routes;
    let router = router
        .layer::<_, Infallible>(DefaultBodyLimit::disable())
        .layer::<_, Infallible>(RequestBodyLimitLayer::new(upload_limit));
    (schemas, paths, router)
}

/// The OpenAPI document of this build.
pub fn document() -> utoipa::openapi::OpenApi {
    api_router(0).into_openapi()
}

/// The document as committed: pretty JSON with a trailing newline.
///
/// # Errors
/// When serialisation fails (it cannot for utoipa's types).
pub fn document_json() -> Result<String, serde_json::Error> {
    let mut text = document().to_pretty_json()?;
    text.push('\n');
    Ok(text)
}
