//! The HTTP server (`docs/api.md`): axum router, handlers, streaming, batch, the inference worker
//! pool, metrics, API key, errors, graceful drain, and the web playground at `/` (`ui`).
//!
//! Library API: build an [`AppState`] (with [`AppState::with_generator`] or [`AppState::new`] +
//! [`AppState::install_generator`]), then [`router`] for in-process use or [`serve`] on a listener
//! with a shutdown future; [`run`] / [`run_with_loader`] do the whole binary's job (bind, load, warm
//! up, serve until SIGTERM or Ctrl-C, drain). The in-process job path is re-exported here too
//! (`prepare`, [`AppState::start_job`], `Chunk`, `encoder_for`), with typed errors (`JobError`,
//! `EncodeError`) that the handlers map onto [`ApiError`].

pub mod connection;
pub mod error;
pub mod fitting;
pub mod generation;
pub mod handlers;
pub mod metrics;
pub mod middleware;
pub mod openapi;
pub mod request;
pub mod request_body;
pub mod schema;
pub mod shutdown;
pub mod state;
pub mod ui;
pub mod workers;

pub use error::{ApiError, ErrorKind, ErrorResponse};
pub use state::{AppState, ServerConfig};
// The in-process job path (what `fc4dfs bench` times without HTTP): a request's fields are
// `prepare`d, [`AppState::start_job`] runs it, and its `Chunk`s carry the encoded bytes or a
// typed `JobError`; `encoder_for` gives a format's `Encoder` alone.
pub use generation::{Chunk, Document, EncodeError, Encoder, JobError, encoder_for};
pub use request::{Format, Prepared, RequestFields, prepare};

use crate::core::Generator;
use anyhow::Context as _;
use axum::Router;
use axum::extract::DefaultBodyLimit;
use axum::routing::{get, post};
use std::future::{Future, IntoFuture};
use std::sync::{Arc, Mutex, PoisonError};
use std::time::Duration;
use tokio::net::TcpListener;
use tokio::sync::Notify;
use tower_http::catch_panic::CatchPanicLayer;
use tower_http::request_id::{MakeRequestUuid, PropagateRequestIdLayer, SetRequestIdLayer};
use tower_http::trace::{DefaultOnResponse, TraceLayer};
use tracing::Level;

/// How often histogram buffers are drained.
const METRICS_UPKEEP: Duration = Duration::from_secs(5);

/// The application's router over `state`, with every layer (request id, tracing, metrics,
/// panic catching, API key, body limit, JSON 404/405).
pub fn router(state: AppState) -> Router {
    let body_limit = state.config().body_limit;
    let routes = Router::new()
        .route("/health", get(handlers::health))
        .route("/ready", get(handlers::ready))
        .route("/metrics", get(handlers::metrics))
        .route("/openapi.json", get(handlers::openapi_json))
        .route("/v1/model", get(handlers::model))
        .route("/v1/template", get(handlers::template))
        .route("/v1/generate", post(handlers::generate))
        .route("/v1/batch", post(handlers::batch));
    // The playground is a client of the API above, not part of it, so it is not in the OpenAPI
    // document; off, its paths are unknown routes (JSON 404).
    let routes = if state.config().ui {
        routes
            .route("/", get(ui::index))
            .route("/ui/{*path}", get(ui::asset))
    } else {
        routes
    };
    routes
        .fallback(handlers::not_found)
        .method_not_allowed_fallback(handlers::method_not_allowed)
        .layer(DefaultBodyLimit::max(body_limit))
        .layer(axum::middleware::from_fn_with_state(state.clone(), middleware::require_api_key))
        .layer(CatchPanicLayer::custom(handlers::panic_response))
        .layer(axum::middleware::from_fn_with_state(state.clone(), middleware::track_metrics))
        .layer(PropagateRequestIdLayer::x_request_id())
        .layer(
            TraceLayer::new_for_http()
                .make_span_with(|request: &axum::http::Request<_>| {
                    let id = request.headers().get("x-request-id").and_then(|v| v.to_str().ok()).unwrap_or("-");
                    tracing::info_span!("request", method = %request.method(), path = %request.uri().path(), request_id = %id)
                })
                .on_response(DefaultOnResponse::new().level(Level::INFO)),
        )
        .layer(SetRequestIdLayer::x_request_id(MakeRequestUuid))
        .with_state(state)
}

/// Serve `state` on `listener` until `shutdown` resolves; then stop accepting, mark the server
/// draining (`/ready` 503), let in-flight requests and streams finish for up to the drain grace,
/// and return.
pub async fn serve(
    listener: TcpListener,
    state: AppState,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    let grace = state.config().drain_grace;
    let draining = Arc::new(Notify::new());
    let signal = {
        let (state, draining) = (state.clone(), draining.clone());
        async move {
            shutdown.await;
            tracing::info!(
                grace_secs = grace.as_secs_f32(),
                "stopping: no new connections; draining in-flight requests"
            );
            state.begin_drain();
            draining.notify_one();
        }
    };
    let upkeep = spawn_metrics_upkeep(&state);
    let listener = connection::TimeoutListener::new(listener, state.config().write_timeout);
    let server = axum::serve(listener, router(state.clone()))
        .with_graceful_shutdown(signal)
        .into_future();
    let result = tokio::select! {
        result = server => result,
        () = async { draining.notified().await; tokio::time::sleep(grace).await } => {
            tracing::warn!("drain grace elapsed with requests still open; closing them");
            Ok(())
        }
    };
    upkeep.abort();
    state.close_workers();
    tracing::info!("server stopped");
    result
}

fn spawn_metrics_upkeep(state: &AppState) -> tokio::task::JoinHandle<()> {
    let metrics = state.metrics().clone();
    tokio::spawn(async move {
        let mut tick = tokio::time::interval(METRICS_UPKEEP);
        loop {
            tick.tick().await;
            metrics.upkeep();
        }
    })
}

/// Bind `config.addr`, warm `generator` up and serve until SIGTERM or Ctrl-C.
pub async fn run(config: ServerConfig, generator: Arc<dyn Generator>) -> anyhow::Result<()> {
    run_with_loader(config, move || Ok(generator)).await
}

/// Load the fitting on a blocking thread and install it; a failure is logged, and the server
/// goes on refusing `neutral.mesh`.
fn spawn_fitting_loader<G>(state: &AppState, generator: Arc<dyn Generator>, load: G)
where
    G: FnOnce(&dyn Generator) -> anyhow::Result<Option<fitting::Fitting>> + Send + 'static,
{
    let state = state.clone();
    tokio::task::spawn_blocking(move || {
        match load(generator.as_ref()) {
            Ok(Some(f)) => match state.install_fitting(f) {
                Ok(()) => tracing::info!("fitting of neutral.mesh requests ready"),
                Err(e) => tracing::warn!(error = %e, "fitting not installed"),
            },
            Ok(None) => {}
            Err(e) => tracing::warn!(error = %e, "no fitting: neutral.mesh requests are refused"),
        }
        state.set_fitting_pending(false);
    });
}

/// Like [`run`], but the generator is loaded (on a blocking thread) after the listener is bound,
/// so `/health` answers and `/ready` says 503 while the bundle loads and warms up. A load or
/// warm-up failure stops the server and is returned.
pub async fn run_with_loader<F>(config: ServerConfig, load: F) -> anyhow::Result<()>
where
    F: FnOnce() -> anyhow::Result<Arc<dyn Generator>> + Send + 'static,
{
    run_with_fitting_loader(config, load, |_| Ok(None)).await
}

/// Like [`run_with_loader`], and once the server is ready, `load_fitting` (on a blocking
/// thread) gives the fitting of `neutral.mesh` requests; until it is installed they answer 503,
/// and if it fails (or gives none) they answer 422.
pub async fn run_with_fitting_loader<F, G>(
    config: ServerConfig,
    load: F,
    load_fitting: G,
) -> anyhow::Result<()>
where
    F: FnOnce() -> anyhow::Result<Arc<dyn Generator>> + Send + 'static,
    G: FnOnce(&dyn Generator) -> anyhow::Result<Option<fitting::Fitting>> + Send + 'static,
{
    let state = AppState::new(config.clone()).context("cannot start the inference workers")?;
    state.metrics().install_global();
    let listener = TcpListener::bind(config.addr)
        .await
        .with_context(|| format!("cannot listen on {}", config.addr))?;
    let local = listener
        .local_addr()
        .context("listener has no local address")?;
    tracing::info!(addr = %local, workers = config.workers, "listening on {local}");
    let failure: Arc<Mutex<Option<anyhow::Error>>> = Arc::default();
    let failed = Arc::new(Notify::new());
    {
        let (state, failure, failed) = (state.clone(), failure.clone(), failed.clone());
        tokio::spawn(async move {
            let outcome = match tokio::task::spawn_blocking(load).await {
                Ok(Ok(generator)) => {
                    state.set_fitting_pending(true);
                    let installed = state.install_generator(generator.clone()).await;
                    if installed.is_ok() {
                        spawn_fitting_loader(&state, generator, load_fitting);
                    }
                    installed
                }
                Ok(Err(error)) => Err(error),
                Err(join) => Err(anyhow::anyhow!("the model loader panicked: {join}")),
            };
            if let Err(error) = outcome {
                *failure.lock().unwrap_or_else(PoisonError::into_inner) = Some(error);
                failed.notify_one();
            }
        });
    }
    let shutdown = async move {
        tokio::select! {
            () = shutdown::signal() => {}
            () = failed.notified() => {}
        }
    };
    serve(listener, state, shutdown)
        .await
        .context("server error")?;
    match failure
        .lock()
        .unwrap_or_else(PoisonError::into_inner)
        .take()
    {
        Some(error) => Err(error),
        None => Ok(()),
    }
}
