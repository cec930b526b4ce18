//! Server configuration and shared state: the generator (once loaded), readiness and draining
//! flags, the inference pool, admission limits and metrics.

use super::error::ApiError;
use super::fitting::Fitting;
use super::generation::{CHANNEL_FRAMES, Chunk, GenerationJob, ResponseBudget, encoder_for};
use super::metrics::Metrics;
use super::request::{Format, Prepared, RequestFields, RequestLimits};
use super::workers::WorkerPool;
use crate::core::{Generator, Profile, RequestSpec};
use sha2::{Digest, Sha256};
use std::net::SocketAddr;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, OnceLock};
use std::time::{Duration, Instant};
use tokio::sync::{OwnedSemaphorePermit, Semaphore, mpsc};

/// Everything `serve`'s flags set.
#[derive(Debug, Clone)]
pub struct ServerConfig {
    pub addr: SocketAddr,
    /// Inference worker threads.
    pub workers: usize,
    /// Jobs that may wait for a worker; beyond it, 429.
    pub queue_depth: usize,
    /// Generation requests (generate or batch) served at once; beyond it, 429.
    pub max_concurrent: usize,
    pub max_frames: usize,
    pub max_batch_items: usize,
    /// Largest request body in bytes; beyond it, 413.
    pub body_limit: usize,
    /// Whole-request deadline, queueing included.
    pub request_timeout: Duration,
    /// When set, `/v1/*` needs `Authorization: Bearer <key>`.
    pub api_key: Option<String>,
    /// How long in-flight streams may run after SIGTERM.
    pub drain_grace: Duration,
    /// A connection whose client takes no bytes for this long is closed.
    pub write_timeout: Duration,
    /// Bytes of finished JSON/GLB documents held for their clients at once; a finished document
    /// waits (on its worker, within the deadline) for room.
    pub response_budget: usize,
    /// Serve the web playground at `/` (its files under `/ui/`).
    pub ui: bool,
}

impl Default for ServerConfig {
    fn default() -> Self {
        Self {
            addr: SocketAddr::from(([127, 0, 0, 1], 8080)),
            workers: std::thread::available_parallelism().map_or(2, usize::from),
            queue_depth: 16,
            max_concurrent: 64,
            max_frames: 600,
            max_batch_items: 16,
            body_limit: 16 * 1024 * 1024,
            request_timeout: Duration::from_secs(120),
            api_key: None,
            drain_grace: Duration::from_secs(30),
            write_timeout: Duration::from_secs(30),
            response_budget: 256 * 1024 * 1024,
            ui: true,
        }
    }
}

/// Shared, cheaply cloned server state.
#[derive(Clone)]
pub struct AppState {
    inner: Arc<Inner>,
}

struct Inner {
    config: ServerConfig,
    api_key_digest: Option<[u8; 32]>,
    generator: OnceLock<Arc<dyn Generator>>,
    fitting: OnceLock<Arc<Fitting>>,
    fitting_pending: AtomicBool,
    ready: AtomicBool,
    draining: AtomicBool,
    pool: WorkerPool,
    admission: Arc<Semaphore>,
    budget: Arc<ResponseBudget>,
    metrics: Arc<Metrics>,
}

/// Held while a generation request is being served: an admission slot and the in-flight gauge.
pub struct InFlight {
    metrics: Arc<Metrics>,
    _permit: OwnedSemaphorePermit,
}

impl InFlight {
    pub fn metrics(&self) -> &Arc<Metrics> {
        &self.metrics
    }
}

impl Drop for InFlight {
    fn drop(&mut self) {
        self.metrics.in_flight().decrement(1.0);
    }
}

impl AppState {
    /// State with no generator yet (`/ready` answers 503 until [`AppState::install_generator`]).
    pub fn new(config: ServerConfig) -> std::io::Result<Self> {
        let metrics = Arc::new(Metrics::new());
        let pool = WorkerPool::new(config.workers, config.queue_depth, metrics.clone())?;
        let api_key_digest = config
            .api_key
            .as_deref()
            .map(|k| Sha256::digest(k.as_bytes()).into());
        Ok(Self {
            inner: Arc::new(Inner {
                admission: Arc::new(Semaphore::new(config.max_concurrent.max(1))),
                budget: Arc::new(ResponseBudget::new(config.response_budget)),
                config,
                api_key_digest,
                generator: OnceLock::new(),
                fitting: OnceLock::new(),
                fitting_pending: AtomicBool::new(false),
                ready: AtomicBool::new(false),
                draining: AtomicBool::new(false),
                pool,
                metrics,
            }),
        })
    }

    /// State with `generator` installed and warmed up.
    pub async fn with_generator(
        config: ServerConfig,
        generator: Arc<dyn Generator>,
    ) -> anyhow::Result<Self> {
        let state = Self::new(config)?;
        state.install_generator(generator).await?;
        Ok(state)
    }

    /// Install the generator, run one warm-up generation on the pool, then report ready.
    pub async fn install_generator(&self, generator: Arc<dyn Generator>) -> anyhow::Result<()> {
        if self.inner.generator.set(generator.clone()).is_err() {
            anyhow::bail!("a generator is already installed");
        }
        let started = Instant::now();
        self.warm_up(generator).await?;
        tracing::info!(
            elapsed_ms = started.elapsed().as_millis() as u64,
            "warm-up generation done; ready"
        );
        self.inner.ready.store(true, Ordering::SeqCst);
        Ok(())
    }

    async fn warm_up(&self, generator: Arc<dyn Generator>) -> anyhow::Result<()> {
        let info = generator.info();
        let label = info
            .labels
            .first()
            .cloned()
            .ok_or_else(|| anyhow::anyhow!("the model has no labels"))?;
        let fields = RequestFields {
            spec: RequestSpec {
                label,
                profile: Some(Profile::Return),
                frames: Some(2),
                ..Default::default()
            },
            format: Some(Format::Json),
            ..Default::default()
        };
        let limits = self.request_limits();
        let prepared = super::request::prepare(fields, generator.as_ref(), limits, Format::Json)
            .map_err(|e| anyhow::anyhow!("warm-up request refused: {}", e.message))?;
        let mut receiver = self
            .start_job(generator, &prepared, true, self.deadline())
            .await
            .map_err(|e| anyhow::anyhow!("warm-up could not start: {}", e.message))?;
        match receiver.recv().await {
            Some(Chunk::Data(_) | Chunk::Document(_)) => Ok(()),
            Some(Chunk::Failed(e)) => anyhow::bail!("warm-up generation failed: {e}"),
            None => anyhow::bail!("warm-up generation ended without a result"),
        }
    }

    pub fn config(&self) -> &ServerConfig {
        &self.inner.config
    }

    pub fn metrics(&self) -> &Arc<Metrics> {
        &self.inner.metrics
    }

    pub(crate) fn api_key_digest(&self) -> Option<&[u8; 32]> {
        self.inner.api_key_digest.as_ref()
    }

    pub fn is_ready(&self) -> bool {
        self.inner.ready.load(Ordering::SeqCst) && !self.is_draining()
    }

    pub fn is_draining(&self) -> bool {
        self.inner.draining.load(Ordering::SeqCst)
    }

    /// Stop admitting work: `/ready` and `/v1/*` answer 503 from now on.
    pub fn begin_drain(&self) {
        self.inner.draining.store(true, Ordering::SeqCst);
    }

    /// Stop the inference pool (after the HTTP server has finished).
    pub fn close_workers(&self) {
        self.inner.pool.close();
    }

    /// The generator, or why `/v1/*` cannot serve yet.
    pub fn generator(&self) -> Result<Arc<dyn Generator>, ApiError> {
        if self.is_draining() {
            return Err(ApiError::unavailable("the server is draining"));
        }
        match self.inner.generator.get() {
            Some(generator) if self.inner.ready.load(Ordering::SeqCst) => Ok(generator.clone()),
            Some(_) => Err(ApiError::unavailable("the model is warming up")),
            None => Err(ApiError::unavailable("the model is loading")),
        }
    }

    pub fn request_limits(&self) -> RequestLimits {
        let fitting = self.inner.fitting.get();
        RequestLimits {
            max_frames: self.config().max_frames,
            fit_input: fitting.map(|f| f.limits()),
            fit_loading: self.inner.fitting_pending.load(Ordering::Acquire),
            landmark_count: fitting.map_or(0, |f| f.landmark_count()),
        }
    }

    /// Let requests bring neutrals of any topology (`neutral.mesh`): fitted with `fitting`.
    /// Without it, such a request is a 422 that says the server fits no meshes.
    pub fn install_fitting(&self, fitting: Fitting) -> anyhow::Result<()> {
        self.inner
            .fitting
            .set(Arc::new(fitting))
            .map_err(|_| anyhow::anyhow!("the fitting is already installed"))
    }

    /// Whether the fitting is being loaded (`neutral.mesh` requests answer 503 meanwhile).
    pub fn set_fitting_pending(&self, pending: bool) {
        self.inner.fitting_pending.store(pending, Ordering::Release);
    }

    /// Fits held in the cache now, and fits run so far (0 without fitting).
    pub fn fit_counts(&self) -> (usize, usize) {
        self.inner
            .fitting
            .get()
            .map_or((0, 0), |f| (f.cached(), f.runs()))
    }

    /// The fit of a prepared request's `neutral.mesh` (cached, or run on the worker pool), with
    /// its neutral put into the request's parameters and checked by the generator.
    pub async fn fit_neutral(
        &self,
        generator: &dyn Generator,
        prepared: &mut Prepared,
    ) -> Result<(), ApiError> {
        let Some(request) = &prepared.retarget else {
            return Ok(());
        };
        let fitting =
            self.inner.fitting.get().ok_or_else(|| {
                ApiError::validation("neutral.mesh", "this server fits no meshes")
            })?;
        let fit = fitting.fit(&self.inner.pool, request).await?;
        prepared.params.neutral = Some(fit.neutral.clone());
        generator.validate(&prepared.params)?;
        prepared.fit = Some(fit);
        Ok(())
    }

    /// Admit one generation request (generate or batch), or 429 when `max_concurrent` are being served.
    pub fn admit(&self) -> Result<InFlight, ApiError> {
        let permit = self
            .inner
            .admission
            .clone()
            .try_acquire_owned()
            .map_err(|_| {
                self.metrics().record_rejection("max_concurrent");
                ApiError::overloaded("too many concurrent generation requests; retry shortly")
            })?;
        self.metrics().in_flight().increment(1.0);
        Ok(InFlight {
            metrics: self.metrics().clone(),
            _permit: permit,
        })
    }

    /// The deadline of a request admitted now.
    pub fn deadline(&self) -> Instant {
        Instant::now() + self.config().request_timeout
    }

    /// Queue a generation job; `wait` waits for a queue slot instead of answering 429.
    pub async fn start_job(
        &self,
        generator: Arc<dyn Generator>,
        prepared: &Prepared,
        wait: bool,
        deadline: Instant,
    ) -> Result<mpsc::Receiver<Chunk>, ApiError> {
        let (sender, receiver) = mpsc::channel(CHANNEL_FRAMES);
        let retarget = prepared
            .retarget
            .as_ref()
            .zip(prepared.fit.clone())
            .map(|(r, fit)| (fit, r.mesh.clone()));
        let faces = match &retarget {
            Some((_, mesh)) => mesh.faces.clone(),
            None => generator.template().faces.clone(),
        };
        let job = GenerationJob {
            encoder: encoder_for(prepared, &faces),
            retarget: if prepared.rig.is_some() {
                None
            } else {
                retarget
            },
            generator,
            params: prepared.params.clone(),
            sender,
            output_scale: prepared.output_scale,
            metrics: self.metrics().clone(),
            admitted_at: Instant::now(),
            deadline,
            timeout: self.config().request_timeout,
            runtime: tokio::runtime::Handle::current(),
            budget: self.inner.budget.clone(),
        };
        let job = Box::new(move || job.run());
        if wait {
            self.inner.pool.submit(job).await?
        } else {
            self.inner.pool.try_submit(job)?
        }
        Ok(receiver)
    }
}
