//! The OpenAPI document (utoipa) and the router it is generated from.
//!
//! `cardiofuse openapi` writes [`document`] to `openapi/openapi.json`; a test
//! fails when the committed file differs, so the document cannot drift.

use super::{deliver, dicomweb, governance, health, jobs, studies, AppState};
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
        (name = "governance", description = "Audit trail and tenants' usage (admins)"),
    )
)]
struct ApiDoc;

/// Declares the bearer scheme (a static API token or an OIDC access token,
/// both sent as `Authorization: Bearer`) and requires it on every operation
/// except the health probes, with the 401 and 403 every guarded operation can answer.
struct Security;

impl utoipa::Modify for Security {
    fn modify(&self, openapi: &mut utoipa::openapi::OpenApi) {
        use utoipa::openapi::path::Operation;
        use utoipa::openapi::security::{
            HttpAuthScheme, HttpBuilder, SecurityRequirement, SecurityScheme,
        };
        use utoipa::openapi::{ContentBuilder, Ref, ResponseBuilder};
        let components = openapi.components.get_or_insert_with(Default::default);
        components.add_security_scheme(
            BEARER,
            SecurityScheme::Http(
                HttpBuilder::new()
                    .scheme(HttpAuthScheme::Bearer)
                    .bearer_format("cardiofuse API token (cf_…) or OIDC JWT")
                    .description(Some(
                        "`--auth static`: a token from `cardiofuse tokens create`; `--auth oidc`: an access token \
of the configured issuer (RS256/ES256, with the tenant and role claims). Not needed with `--auth none`.",
                    ))
                    .build(),
            ),
        );
        let problem = |what: &str| {
            ResponseBuilder::new()
                .description(what)
                .content(
                    super::error::PROBLEM_JSON,
                    ContentBuilder::new()
                        .schema(Some(Ref::from_schema_name("Problem")))
                        .build(),
                )
                .build()
        };
        let guard = |op: &mut Operation| {
            op.security = Some(vec![SecurityRequirement::new(BEARER, Vec::<String>::new())]);
            op.responses
                .responses
                .entry("401".into())
                .or_insert_with(|| {
                    problem("No valid credentials (with `WWW-Authenticate`)").into()
                });
            op.responses
                .responses
                .entry("403".into())
                .or_insert_with(|| problem("The caller's role does not allow this").into());
        };
        for (path, item) in openapi.paths.paths.iter_mut() {
            let public = path == "/healthz" || path == "/readyz";
            for op in [
                item.get.as_mut(),
                item.post.as_mut(),
                item.put.as_mut(),
                item.delete.as_mut(),
                item.patch.as_mut(),
            ]
            .into_iter()
            .flatten()
            {
                if public {
                    op.security = Some(Vec::new());
                } else {
                    guard(op);
                }
            }
        }
    }
}

/// Name of the security scheme in the document.
pub const BEARER: &str = "bearer";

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
        .routes(routes!(jobs::get_job, governance::delete_job))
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
        .routes(routes!(governance::list_audit))
        .routes(routes!(governance::usage))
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
    secured(api_router(0).into_openapi())
}

/// Adds the security scheme and requirements (run on the assembled
/// document: the routes' paths are only there once the router is built).
pub fn secured(mut doc: utoipa::openapi::OpenApi) -> utoipa::openapi::OpenApi {
    use utoipa::Modify;
    Security.modify(&mut doc);
    doc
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
