//! The HTTP service: axum routes over the store and the job system.
//!
//! [`Application::build`] opens the store, starts the workers and binds the
//! listener (port 0 picks a free one, for tests); [`Application::run_until_stopped`]
//! serves until SIGTERM/Ctrl-C or [`ShutdownHandle::shutdown`], then stops
//! accepting, lets running jobs finish for the grace period, releases the
//! rest to the queue and closes the database.

pub mod admission;
pub mod datadir;
pub mod deliver;
pub mod dicomweb;
pub mod dto;
pub mod error;
pub mod files;
pub mod governance;
pub mod health;
pub mod jobs;
pub mod limits;
mod multipart_guard;
pub mod openapi;
pub mod pull;
pub mod retention;
pub mod studies;
pub mod sweeper;
pub mod tls;
pub mod ui;

use crate::config::Config;
use crate::jobs::{JobRunner, JobSystem, PipelineRunner};
use crate::pipeline::SegmentationModels;
use crate::store::{Store, StoreError};
use crate::telemetry::prometheus::Registry;
use crate::telemetry::REQUEST_ID_HEADER;
use axum::extract::{DefaultBodyLimit, MatchedPath, Request, State};
use axum::http::HeaderName;
use axum::middleware::{self, Next};
use axum::response::Response;
use axum::Router;
use std::sync::Arc;
use std::time::Duration;
use tokio::net::TcpListener;
use tokio::task::JoinHandle;
use tokio_util::sync::CancellationToken;
use tower_http::request_id::{MakeRequestUuid, PropagateRequestIdLayer, SetRequestIdLayer};
use tower_http::trace::TraceLayer;

/// What every handler can reach.
#[derive(Clone, Debug)]
pub struct AppState {
    /// Rows and blobs.
    pub store: Store,
    /// The queue and workers.
    pub jobs: Arc<JobSystem>,
    /// Settings.
    pub config: Arc<Config>,
    /// Prometheus registry.
    pub metrics: Arc<Registry>,
    /// Cancelled when the server stops (ends SSE streams so shutdown completes).
    pub shutdown: CancellationToken,
    /// The segmentation models, when this application loaded them (`None`
    /// with a custom job runner: the runner decides).
    pub models: Option<Arc<SegmentationModels>>,
    /// The configured PACS (`--pacs`).
    pub pacs: Arc<dicomweb::client::PacsRegistry>,
    /// The decode admission gate and the other per-process resource limits.
    pub admission: Arc<admission::Admission>,
    /// How requests are authenticated (`--auth`).
    pub auth: Arc<crate::auth::middleware::Authenticator>,
    /// Per-tenant upload rate buckets (`--quota-uploads-per-minute`).
    pub upload_rate: Arc<crate::auth::quota::UploadRate>,
}

/// Why the application could not start.
#[derive(Debug, thiserror::Error)]
pub enum BuildError {
    /// The settings are inconsistent; change the named flags.
    #[error(transparent)]
    Config(#[from] crate::config::ConfigError),
    /// The database or data directory could not be opened.
    #[error(transparent)]
    Store(#[from] StoreError),
    /// The compute pool could not start.
    #[error(transparent)]
    Pool(#[from] crate::jobs::worker::PoolError),
    /// Another process holds the data directory, or it cannot be locked.
    #[error(transparent)]
    DataDir(#[from] datadir::LockError),
    /// The listen address is unavailable.
    #[error("cannot listen on {addr}: {source}")]
    Bind {
        /// Address asked for.
        addr: std::net::SocketAddr,
        /// Why.
        source: std::io::Error,
    },
}

/// Stops a running [`Application`] (what a signal does).
#[derive(Debug, Clone)]
pub struct ShutdownHandle(CancellationToken);

impl ShutdownHandle {
    /// Begins graceful shutdown.
    pub fn shutdown(&self) {
        self.0.cancel();
    }
}

/// A built, bound, not yet serving service.
#[derive(Debug)]
pub struct Application {
    listener: TcpListener,
    port: u16,
    router: Router,
    state: AppState,
    dispatcher: Option<JoinHandle<()>>,
    lock: datadir::DataDirLock,
    tls: Option<Arc<tokio_rustls::rustls::ServerConfig>>,
}

impl Application {
    /// Builds the production application.
    ///
    /// # Errors
    /// [`BuildError`].
    pub async fn build(config: Config) -> Result<Self, BuildError> {
        config.validate()?;
        let models_config = config.models();
        let models = tokio::task::spawn_blocking(move || load_models(&models_config))
            .await
            .unwrap_or_else(|e| SegmentationModels::Unavailable(format!("loading panicked: {e}")));
        let runner = Arc::new(PipelineRunner::new(models.clone()));
        Self::build_inner(config, runner, Some(Arc::new(models))).await
    }

    /// Builds with another job runner (queue tests use runners that panic or hang).
    ///
    /// # Errors
    /// [`BuildError`].
    pub async fn build_with_runner(
        config: Config,
        runner: Arc<dyn JobRunner>,
    ) -> Result<Self, BuildError> {
        Self::build_inner(config, runner, None).await
    }

    async fn build_inner(
        config: Config,
        runner: Arc<dyn JobRunner>,
        models: Option<Arc<SegmentationModels>>,
    ) -> Result<Self, BuildError> {
        config.validate()?;
        let pacs = dicomweb::client::PacsRegistry::new(config.pacs_endpoints()?).map_err(|e| {
            crate::config::ConfigError(format!("--pacs: cannot build the HTTP client: {e}"))
        })?;
        // before anything touches the directory: a second process must not sweep it
        let lock = datadir::lock(&config.data_dir)?;
        let tls = match (&config.auth.tls_cert, &config.auth.tls_key) {
            (Some(c), Some(k)) => {
                Some(tls::server_config(c, k).map_err(crate::config::ConfigError)?)
            }
            _ => None,
        };
        let auth = crate::auth::middleware::Authenticator::build(&config.auth)
            .await
            .map_err(crate::config::ConfigError)?;
        let store = Store::open(&config.data_dir, &config.database_path()).await?;
        sweep_orphans(&store).await?;
        let config = Arc::new(config);
        let metrics = Arc::new(Registry::default());
        let (jobs, dispatcher) = JobSystem::start(
            store.clone(),
            Arc::clone(&config),
            runner,
            Arc::clone(&metrics),
        )?;
        let listener = TcpListener::bind(config.bind)
            .await
            .map_err(|source| BuildError::Bind {
                addr: config.bind,
                source,
            })?;
        let port = listener
            .local_addr()
            .map_err(|source| BuildError::Bind {
                addr: config.bind,
                source,
            })?
            .port();
        let admission = Arc::new(admission::Admission::new(&config));
        let state = AppState {
            store,
            jobs,
            config,
            metrics,
            shutdown: CancellationToken::new(),
            models,
            pacs: Arc::new(pacs),
            admission,
            auth: Arc::new(auth),
            upload_rate: Arc::default(),
        };
        let router = router(state.clone());
        // deliveries of succeeded jobs to their PACS; stops with the server
        tokio::spawn(deliver::run_deliveries(state.clone()));
        tokio::spawn(sweeper::run(
            state.clone(),
            Duration::from_millis(state.config.orphan_sweep_interval_ms),
        ));
        // --retention-days: the first purge before serving, then hourly until stopped
        retention::pass(&state).await;
        tokio::spawn(retention::run_retention(state.clone()));
        tracing::info!(port, data_dir = %state.config.data_dir.display(), "cardiofuse built");
        Ok(Application {
            listener,
            port,
            router,
            state,
            dispatcher,
            lock,
            tls,
        })
    }

    /// The bound port.
    pub fn port(&self) -> u16 {
        self.port
    }

    /// A handle that stops the server like a signal does.
    pub fn shutdown_handle(&self) -> ShutdownHandle {
        ShutdownHandle(self.state.shutdown.clone())
    }

    /// Serves until SIGTERM, Ctrl-C or the shutdown handle; then shuts down gracefully.
    ///
    /// # Errors
    /// When serving fails at the socket level.
    pub async fn run_until_stopped(self) -> std::io::Result<()> {
        let token = self.state.shutdown.clone();
        let signal_token = token.clone();
        tokio::spawn(async move {
            tokio::select! {
                _ = shutdown_signal() => {
                    tracing::info!("shutdown signal received");
                    signal_token.cancel();
                }
                _ = signal_token.cancelled() => {}
            }
        });
        let serve_token = token.clone();
        let served = limits::serve(
            self.listener,
            self.router,
            limits::ConnectionLimits::of(&self.state.config),
            self.tls,
            serve_token,
        )
        .await;
        tracing::info!("stopped accepting requests; stopping workers");
        self.state
            .jobs
            .shutdown(Duration::from_millis(self.state.config.shutdown_grace_ms))
            .await;
        if let Some(d) = self.dispatcher {
            let _ = d.await;
        }
        self.state.store.close().await;
        // only now may another process take the directory
        drop(self.lock);
        tracing::info!("shutdown complete");
        served
    }
}

/// Loads ONNX Runtime and the model pool; a failure is logged once, loudly,
/// and kept as the reason `/readyz` and automatic job submissions report.
fn load_models(config: &crate::segmentation::ModelsConfig) -> SegmentationModels {
    let loaded = crate::segmentation::OrtRuntime::load(config.ort_dylib_path.as_deref()).and_then(
        |runtime| {
            let pool = crate::segmentation::ModelPool::load(&runtime, config)?;
            Ok((runtime, pool))
        },
    );
    match loaded {
        Ok((runtime, pool)) => {
            let versions: Vec<String> = pool
                .versions()
                .iter()
                .map(|v| format!("{} {}", v.name, v.version))
                .collect();
            tracing::info!(
                onnxruntime = %runtime.version(),
                library = %runtime.library().display(),
                models = ?versions,
                sessions = config.sessions,
                threads_per_session = config.intra_threads,
                "segmentation models loaded"
            );
            SegmentationModels::Loaded(Arc::new(pool))
        }
        Err(e) => {
            tracing::error!(error = %e, "segmentation models NOT loaded: the automatic methods are unavailable and /readyz fails");
            SegmentationModels::Unavailable(e.to_string())
        }
    }
}

async fn shutdown_signal() {
    let ctrl_c = async {
        if tokio::signal::ctrl_c().await.is_err() {
            std::future::pending::<()>().await;
        }
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => {}
        _ = term => {}
    }
}

/// Removes what a crashed process left: staged uploads, and study directories
/// whose row was never committed.
async fn sweep_orphans(store: &Store) -> Result<(), StoreError> {
    let ids = store.study_ids().await?;
    let layout = store.layout().clone();
    tokio::task::spawn_blocking(move || -> std::io::Result<()> {
        layout.clear_tmp()?;
        for entry in std::fs::read_dir(layout.studies_dir())? {
            let entry = entry?;
            let name = entry.file_name();
            let known = name
                .to_str()
                .and_then(|n| uuid::Uuid::parse_str(n).ok())
                .is_some_and(|id| ids.contains(&id));
            if !known {
                tracing::warn!(dir = ?name, "removing a study directory without a database row");
                std::fs::remove_dir_all(entry.path())?;
            }
        }
        Ok(())
    })
    .await
    .map_err(|e| StoreError::Io(std::io::Error::other(e)))??;
    // a pull under way when the process stopped lost its staged files above
    let problem = serde_json::json!({
        "type": "urn:cardiofuse:problem:interrupted",
        "title": "Import interrupted",
        "status": 503,
        "detail": "the server stopped while this study was importing; POST the pull again",
    });
    let n = store.fail_interrupted_imports(&problem).await?;
    if n > 0 {
        tracing::warn!(
            imports = n,
            "marked imports interrupted by a restart as failed"
        );
    }
    Ok(())
}

/// Counts every response by method, route template and status.
async fn observe_http(
    State(metrics): State<Arc<Registry>>,
    request: Request,
    next: Next,
) -> Response {
    // a client may invent any method name: the label set stays bounded
    let method: &'static str = match request.method().as_str() {
        "GET" => "GET",
        "HEAD" => "HEAD",
        "POST" => "POST",
        "PUT" => "PUT",
        "PATCH" => "PATCH",
        "DELETE" => "DELETE",
        "OPTIONS" => "OPTIONS",
        _ => "other",
    };
    let route = request
        .extensions()
        .get::<MatchedPath>()
        .map_or_else(|| "unmatched".to_owned(), |p| p.as_str().to_owned());
    let response = next.run(request).await;
    metrics.observe_http(method, &route, response.status().as_u16());
    response
}

/// The full router: API, OpenAPI document, Swagger UI, middleware.
pub fn router(state: AppState) -> Router {
    let request_id = HeaderName::from_static(REQUEST_ID_HEADER);
    let upload_limit = usize::try_from(state.config.max_upload_bytes).unwrap_or(usize::MAX);
    let (api, doc) = openapi::api_router(upload_limit).split_for_parts();
    let doc = openapi::secured(doc);
    let metrics = Arc::clone(&state.metrics);
    let json_limit = state.config.max_json_bytes;
    // validated at build; an invalid origin cannot reach here
    let cors = ui::cors_layer(&state.config.cors_origin).unwrap_or_default();
    let request_limits = limits::RequestLimits::of(&state.config);
    let router = Router::new()
        .merge(api)
        .merge(utoipa_swagger_ui::SwaggerUi::new("/docs").url("/openapi.json", doc))
        .merge(ui::router())
        .layer(middleware::from_fn_with_state(
            state.clone(),
            crate::auth::middleware::guard,
        ))
        .with_state(state)
        .layer(DefaultBodyLimit::max(json_limit))
        .layer(tower_http::catch_panic::CatchPanicLayer::custom(
            limits::panic_response,
        ))
        .layer(middleware::from_fn_with_state(request_limits, limits::enforce))
        .layer(middleware::from_fn_with_state(metrics, observe_http))
        .layer(middleware::map_response(error::problem_for_bare_errors))
        .layer(PropagateRequestIdLayer::new(request_id.clone()))
        .layer(
            TraceLayer::new_for_http().make_span_with(|req: &Request| {
                // path only (ids, no query string): never patient data
                let id = req
                    .headers()
                    .get(REQUEST_ID_HEADER)
                    .and_then(|v| v.to_str().ok())
                    .unwrap_or("-");
                tracing::info_span!("http", method = %req.method(), path = %req.uri().path(), request_id = %id)
            }),
        )
        .layer(SetRequestIdLayer::new(request_id, MakeRequestUuid));
    // outermost: a preflight is answered before any other layer (auth included) sees it
    match cors {
        Some(cors) => router.layer(cors),
        None => router,
    }
}
