//! `fc4dfs bench` (`docs/performance.md`): FC-LSTM rollout, MIADNet encode and decode at several
//! batch sizes against the same run's matmul roofline, the in-process pipeline and server job, the
//! response encoders, and the real server over loopback HTTP with 1, 4 and 16 concurrent clients;
//! every figure is a median (or percentile) of several runs, gathered into one [`BenchReport`].
//!
//! [`run`] does the whole job synchronously (it starts its own async runtime for the HTTP part).
//! The server is the library's own ([`crate::server::AppState`] + [`crate::server::serve`]) on
//! `127.0.0.1:0`; nothing here is a second server.

use crate::bundle::model::{BundleError, Decoder};
use crate::core::{Frame, GenerateParams, Generator, OutputKind, Profile, RequestSpec};
use crate::export::fc4d::{self, Fc4dHeader};
use crate::nn::decoders::IdentityFeatures;
use crate::nn::ops::Precision;
use crate::pipeline::{BundleGenerator, ChunkPlan, DECODE_CHUNK};
use crate::server::{
    self, AppState, Chunk, Document, EncodeError, Format, Prepared, RequestFields, ServerConfig,
    encoder_for, prepare,
};
use candle_core::{Device, Tensor};
use serde::Serialize;
use std::collections::BTreeMap;
use std::net::SocketAddr;
use std::ops::ControlFlow;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

pub mod ort_peer;

/// Frames of the end-to-end request (in-process and HTTP).
pub const REQUEST_FRAMES: usize = 30;
/// Frame rate of every benchmarked request.
pub const REQUEST_FPS: f32 = 30.0;
/// Rollout lengths timed.
pub const ROLLOUT_FRAMES: [usize; 2] = [30, 120];
/// Decode batch sizes timed (frames per `decode` call).
pub const DECODE_BATCHES: [usize; 3] = [1, 8, 32];
/// Concurrent HTTP clients per cell.
pub const HTTP_CLIENTS: [usize; 3] = [1, 4, 16];
/// Streaming formats driven over HTTP.
pub const HTTP_FORMATS: [Format; 2] = [Format::Ndjson, Format::Fc4d];
/// Side of the roofline matmul.
pub const MATMUL_N: usize = 2048;
/// Per-frame decode speed-up of batch 32 over batch 8 above which batching decode work across
/// requests is judged worth building.
pub const BATCHING_WORTH_IT: f64 = 1.15;
/// Requests a latency cell needs before its 99th percentile is reported (else its maximum).
pub const MIN_P99_SAMPLES: usize = 100;

/// Why the benchmark could not finish.
#[derive(Debug, thiserror::Error)]
pub enum BenchError {
    #[error("model bundle {} refused", dir.display())]
    Bundle {
        dir: PathBuf,
        #[source]
        source: BundleError,
    },
    #[error("{stage}: {message}")]
    Model {
        stage: &'static str,
        message: String,
    },
    #[error("in-process server, {stage}: {message}")]
    Server {
        stage: &'static str,
        message: String,
    },
    #[error("HTTP benchmark: {0}")]
    Http(String),
    #[error("cannot start the async runtime: {0}")]
    Runtime(#[source] std::io::Error),
}

fn model_err<E: std::fmt::Display>(stage: &'static str) -> impl FnOnce(E) -> BenchError {
    move |e| BenchError::Model {
        stage,
        message: e.to_string(),
    }
}

fn server_err<E: std::fmt::Display>(stage: &'static str) -> impl FnOnce(E) -> BenchError {
    move |e| BenchError::Server {
        stage,
        message: e.to_string(),
    }
}

/// How much work each measurement does.
#[derive(Debug, Clone)]
pub struct BenchPlan {
    /// Timed runs (after one warm-up) of the rollout, encode and decode measurements.
    pub reps: usize,
    /// Timed runs of whole 30-frame requests (pipeline, server job, response encoding).
    pub request_reps: usize,
    /// Timed runs of the roofline matmul.
    pub matmul_reps: usize,
    /// Each HTTP cell runs at least this long...
    pub http_cell: Duration,
    /// ...and at least this many requests per client...
    pub http_min_per_client: usize,
    /// ...and at least this many in all (so that its p99 is one).
    pub http_min_per_cell: usize,
}

impl BenchPlan {
    /// The figures to publish (run on a release build on a quiet machine).
    pub fn full() -> Self {
        Self {
            reps: 9,
            request_reps: 7,
            matmul_reps: 5,
            http_cell: Duration::from_secs(8),
            http_min_per_client: 3,
            http_min_per_cell: MIN_P99_SAMPLES,
        }
    }

    /// Few repetitions, one request per HTTP client: for tests and CI; noisy.
    pub fn quick() -> Self {
        Self {
            reps: 2,
            request_reps: 1,
            matmul_reps: 2,
            http_cell: Duration::ZERO,
            http_min_per_client: 1,
            http_min_per_cell: 1,
        }
    }
}

/// What to benchmark.
#[derive(Debug, Clone)]
pub struct BenchConfig {
    pub bundle: PathBuf,
    pub quick: bool,
    pub plan: BenchPlan,
    /// What the decoder streams its large matrices in ([`ModelBundle::with_decode_precision`]).
    pub decode_precision: Precision,
}

impl BenchConfig {
    pub fn new(bundle: impl Into<PathBuf>, quick: bool) -> Self {
        Self {
            bundle: bundle.into(),
            quick,
            plan: if quick {
                BenchPlan::quick()
            } else {
                BenchPlan::full()
            },
            decode_precision: Precision::F16,
        }
    }

    /// The same bench decoding in `precision` (f16 by default, as `fc4dfs serve` does).
    pub fn with_decode_precision(self, precision: Precision) -> Self {
        Self {
            decode_precision: precision,
            ..self
        }
    }
}

/// The whole report (`fc4dfs bench --json`).
#[derive(Debug, Clone, Serialize)]
pub struct BenchReport {
    pub meta: Meta,
    /// Reasons to distrust these figures (debug build, quick mode, busy machine, failed requests).
    pub warnings: Vec<String>,
    /// The decoder's FLOPs per frame as it runs (work that grows with the frames only; 2 per
    /// multiply-add); `null` for the PCA decoder.
    pub decode_flops_per_frame: Option<u64>,
    /// The same for the layers' maths as written (`decoder.dense_decode_flops_per_frame`).
    pub dense_decode_flops_per_frame: Option<u64>,
    /// FLOPs done once per neutral (`encode`: the identity encoder and the skip joins'
    /// identity shares), counted apart.
    pub encode_flops: Option<u64>,
    /// Time to the first *generated* frame (frame 1) of a 30-frame request on the template.
    pub ttff_first_generated_ms: FirstGenerated,
    pub matmul: Matmul,
    pub rollout: Rollout,
    pub decoder: DecoderReport,
    pub in_process: InProcess,
    pub encoding: Encoding,
    pub http: Http,
    pub breakdown: BTreeMap<String, Breakdown>,
    /// The ARKit curves (when the bundle ships an ARKit basis).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub arkit: Option<ArkitBench>,
}

/// The ARKit rig: building a new neutral's basis, and the per-frame solve.
#[derive(Debug, Clone, Serialize)]
pub struct ArkitBench {
    /// Frames of the generated sequence the solve is timed on.
    pub frames: usize,
    pub runs: usize,
    /// Deformation transfer of the 53 ICT shapes onto a new neutral, plus its Gram matrix (median).
    pub basis_build_ms: f64,
    /// Per frame, projection `B^T D` and bounded solve, frames solved one by one (warm-started).
    pub solve_us_per_frame: f64,
    /// Per frame, the same with the sequence's projections done in one matrix product.
    pub solve_sequence_us_per_frame: f64,
    /// Per frame, the bounded solve alone on precomputed projections (warm-started).
    pub bounded_solve_us_per_frame: f64,
    /// Mean and worst per-frame residual (mm) of the timed sequence.
    pub residual_mm_mean: f64,
    pub residual_mm_max: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct Meta {
    pub bundle: String,
    pub bundle_dir: String,
    pub vertex_count: usize,
    pub landmark_count: usize,
    pub decoder_variant: String,
    /// What the decoder streamed its large matrices in: `f16` (the default) or `f32`
    /// (`--decode-precision`).
    pub decode_precision: String,
    pub label: String,
    pub threads: Threads,
    pub cpus: usize,
    /// 1-minute load average when the bench started (Linux only).
    pub load_average_1m: Option<f64>,
    /// `debug` or `release`.
    pub build_profile: String,
    pub quick: bool,
    pub version: String,
    /// The commit of the checkout the bench ran in (its working directory).
    pub git_commit: Option<String>,
    /// The commit the binary was built from (`build.rs`); a warning says when it is not
    /// `git_commit`.
    pub binary_git_commit: Option<String>,
    /// Uncommitted changes to tracked files when the bench ran.
    pub git_dirty: Option<bool>,
    /// UTC start time, RFC 3339.
    pub timestamp: String,
    pub unix_time_s: u64,
    /// Wall time of the whole bench.
    pub elapsed_s: f64,
}

/// Time to frame 1 (the first frame the networks make), medians.
#[derive(Debug, Clone, Serialize)]
pub struct FirstGenerated {
    /// `BundleGenerator::generate` on this thread.
    pub in_process: f64,
    /// `ndjson` over HTTP on loopback, 1 client (send to the end of frame 1's line).
    pub http: Option<f64>,
}

/// Thread counts, read from the runtimes the figures ran on.
#[derive(Debug, Clone, Serialize)]
pub struct Threads {
    pub rayon: usize,
    pub candle: usize,
    pub inference_workers: usize,
    pub tokio_workers: usize,
}

/// Candle f32 matmul on a `MATMUL_N`^3 product: the roofline.
#[derive(Debug, Clone, Serialize)]
pub struct Matmul {
    pub n: usize,
    pub runs: usize,
    pub ms: f64,
    pub gflops: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct Rollout {
    pub batch: usize,
    pub runs: usize,
    pub cases: Vec<RolloutCase>,
    /// Per frame, of the 30-frame rollout.
    pub ms_per_frame: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct RolloutCase {
    pub frames: usize,
    pub ms_per_call: f64,
    pub ms_per_frame: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct DecoderReport {
    pub variant: String,
    /// `MiadNet::decode_flops_per_frame`: per-frame work only (2 per multiply-add); `null`
    /// for the PCA decoder.
    pub decode_flops_per_frame: Option<u64>,
    /// `MiadNet::encode_flops`: once per neutral; `null` for the PCA decoder.
    pub encode_flops: Option<u64>,
    /// `MiadNet::dense_decode_flops_per_frame`: the layers' maths as written (every conv a
    /// gather, then a product over the fine rows), what the training path and a plain ONNX graph
    /// do; the frozen decoder's slot-first up-sampling does `decode_flops_per_frame`.
    pub dense_decode_flops_per_frame: Option<u64>,
    pub runs: usize,
    /// `encode` and `bind_landmarks` of one new neutral, as the pipeline makes its features
    /// (once per neutral: the template's and recent custom neutrals' features are cached).
    pub encode_ms: f64,
    pub batches: Vec<DecodeBatch>,
    /// Frames per `decode` call in the pipeline: 1, then doubling up to this (`DECODE_CHUNK`).
    pub pipeline_chunk: usize,
    /// The decode of a 30-frame request's 29 frames in the pipeline's chunks (1, 2, 4, 8, ...).
    pub pipeline_decode_ms: f64,
    /// The same 29 frames in fixed chunks of `pipeline_chunk` (the decode before the ramp).
    pub fixed_chunk_decode_ms: f64,
    /// Per-frame decode time at batch 1 over batch 8 (the two batches' medians).
    pub batch8_speedup_over_1: f64,
    /// The same ratio taken within each round of [`back_to_back_rounds`] (batch 1's timed call
    /// and batch 8's a few milliseconds apart, so that the VM's drift between rounds cancels),
    /// its median and quartiles over the rounds.
    pub batch1_over_8_rounds: Spread,
    /// Per-frame decode time at batch 8 over batch 32: what batching decode work across
    /// requests (chunks of 8 from several requests into one call of 32) would gain.
    pub batch32_speedup_over_8: f64,
    /// Whether `batch32_speedup_over_8` exceeds `BATCHING_WORTH_IT`.
    pub cross_request_batching_worth_it: bool,
    /// Batch 1 and 8 decoded one decode per thread, side by side, against batch 8 over the whole
    /// pool; `null` with fewer than 2 rayon threads.
    pub side_by_side: Option<SideBySide>,
}

/// One decode per rayon thread at once, each on a one-thread pool of its own, so that no frame
/// is split between threads: how much of batch 1's cost per frame comes from splitting one
/// frame's decode over the threads (each thread then reads what the other wrote, from its cache
/// rather than its own) and how much from batch 1 itself. Per frame of all the decodes together.
#[derive(Debug, Clone, Serialize)]
pub struct SideBySide {
    /// Decodes run at once (the rayon thread count), each on one thread.
    pub decodes: usize,
    /// Frames each decode makes in a timed block (after one untimed call).
    pub frames_per_block: usize,
    /// Medians over the rounds.
    pub batch1_ms_per_frame: f64,
    pub batch8_ms_per_frame: f64,
    /// Per frame, over one batch-8 decode on the whole pool timed in the same round (the
    /// pooled block makes as many frames as the side-by-side ones together).
    pub batch1_over_pooled_8: Spread,
    pub batch8_over_pooled_8: Spread,
}

#[derive(Debug, Clone, Serialize)]
pub struct DecodeBatch {
    pub batch: usize,
    /// Median of calls made back to back ([`back_to_back_rounds`]: each after an untimed call
    /// of the same size, as the ONNX Runtime peer is timed); `interleaved.ms_per_frame` has the
    /// same decode from cold calls.
    pub ms_per_call: f64,
    pub ms_per_frame: f64,
    /// The lower and upper quartiles of `ms_per_frame` over the rounds (nearest rank).
    pub ms_per_frame_quartiles: [f64; 2],
    pub frames_per_s: f64,
    pub gflops: Option<f64>,
    /// `gflops` over the matmul roofline.
    pub fraction_of_matmul: Option<f64>,
    /// The layers' maths as written (`dense_decode_flops_per_frame`) per second: the effective
    /// rate, what a decoder without the slot-first rewrite would need to reach the same time.
    pub dense_gflops: Option<f64>,
    /// `dense_gflops` over the matmul roofline (issue #17's measure of batch 8).
    pub dense_fraction_of_matmul: Option<f64>,
    /// The roofline taken beside this batch's decode: each timed decode call followed by one
    /// matmul of the same product as `matmul`, so that both see the machine at the same moment
    /// (on a shared VM the matmul alone moved between 81 and 176 GFLOP/s within minutes).
    pub interleaved: Option<InterleavedRoofline>,
}

/// A figure's median and quartiles (nearest rank) over a run's rounds.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Spread {
    pub median: f64,
    pub quartile_low: f64,
    pub quartile_high: f64,
    pub rounds: usize,
}

impl Spread {
    /// The spread of `values` (NaN figures and 0 rounds when empty).
    pub fn of(values: &[f64]) -> Self {
        Self {
            median: median(values),
            quartile_low: percentile(values, 25.0),
            quartile_high: percentile(values, 75.0),
            rounds: values.len(),
        }
    }
}

/// Round by round, `numerator[i] / denominator[i]` with each per-call time over its batch
/// size: the per-frame ratio of two batches timed in the same round.
fn per_frame_round_ratios(numerator: (&[f64], usize), denominator: (&[f64], usize)) -> Vec<f64> {
    let per_frame = |ms: f64, batch: usize| ms / batch.max(1) as f64;
    numerator
        .0
        .iter()
        .zip(denominator.0)
        .map(|(&a, &b)| per_frame(a, numerator.1) / per_frame(b, denominator.1))
        .collect()
}

/// A decode batch against matmuls run between its calls.
#[derive(Debug, Clone, Serialize)]
pub struct InterleavedRoofline {
    /// Decode-call and matmul pairs.
    pub pairs: usize,
    /// Median ms per frame of these decode calls: each starts right after a 2048^3 matmul,
    /// with the caches holding the matmul's operands, not the decoder's weights (a cold call;
    /// the batch's `ms_per_frame` is timed back to back).
    pub ms_per_frame: f64,
    /// Median GFLOP/s of the interleaved matmuls.
    pub matmul_gflops: f64,
    /// Median over the pairs of (decode GFLOP/s as run) / (that pair's matmul GFLOP/s).
    pub fraction_of_matmul: f64,
    /// The same with the maths as written (`dense_decode_flops_per_frame`): issue #17's goal
    /// of batch 8, measured against the matmul of the same moment.
    pub dense_fraction_of_matmul: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct InProcess {
    pub frames: usize,
    pub runs: usize,
    /// `BundleGenerator::generate` with a sink, on this thread.
    pub pipeline: Timing,
    /// The server's job path without HTTP: prepare, worker pool, encoder, channel; per format.
    pub server_job: BTreeMap<String, Timing>,
}

/// Times from the start of a request, medians over the runs.
#[derive(Debug, Clone, Serialize)]
pub struct Timing {
    /// Frame 0: the neutral itself, which needs no model (sent after the rollout).
    pub neutral_frame_ms: f64,
    /// Frame 1, the first generated frame: time to first frame.
    pub ttff_ms: f64,
    pub total_ms: f64,
    /// Response bytes (server job only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub bytes: Option<usize>,
}

#[derive(Debug, Clone, Serialize)]
pub struct Encoding {
    pub frames: usize,
    pub runs: usize,
    /// The server's encoder per format, 30 frames: header, frames, end.
    pub formats: BTreeMap<String, EncodingCase>,
}

#[derive(Debug, Clone, Serialize)]
pub struct EncodingCase {
    pub ms: f64,
    pub ms_per_frame: f64,
    pub bytes: usize,
    pub mb_per_s: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct Http {
    pub addr: String,
    pub frames: usize,
    pub workers: usize,
    pub cell_seconds: f64,
    pub min_requests_per_client: usize,
    pub cells: Vec<HttpCell>,
}

#[derive(Debug, Clone, Serialize)]
pub struct HttpCell {
    pub format: String,
    pub clients: usize,
    /// Completed requests (status 200, whole stream read and well terminated).
    pub requests: usize,
    pub errors: usize,
    pub wall_s: f64,
    pub requests_per_s: f64,
    pub frames_per_s: f64,
    /// Send to last byte of the body.
    pub latency_ms_p50: f64,
    /// `null` when the cell has fewer than `MIN_P99_SAMPLES` requests (see `latency_ms_max`).
    pub latency_ms_p99: Option<f64>,
    pub latency_ms_max: f64,
    /// Send to the first body byte (the stream header, sent before any model work).
    pub ttfb_ms_p50: f64,
    /// Send to the end of frame 1's bytes (the first generated frame; frame 0 is the neutral).
    pub ttff_ms_p50: f64,
    pub response_bytes: usize,
}

/// What a single (1-client) request's time goes to, per format.
#[derive(Debug, Clone, Serialize)]
pub struct Breakdown {
    /// HTTP latency p50 at 1 client.
    pub http_total_ms: f64,
    /// rollout, decode: isolated medians (no identity encode: the template's features are
    /// cached at load, so the request does none); frame_assembly: pipeline total minus those two; response_encoding: the encoder alone; server_job_overhead: server job total
    /// minus pipeline total minus encoding (pool queue, channel); network: HTTP total minus
    /// server job total. Residuals can come out slightly negative from noise.
    pub components_ms: BTreeMap<String, f64>,
    pub dominant: String,
    /// `dominant`'s share of `http_total_ms`.
    pub dominant_share: f64,
}

/// Run every measurement on the bundle in `config.bundle`.
pub fn run(config: &BenchConfig) -> Result<BenchReport, BenchError> {
    let started = Instant::now();
    let unix_time_s = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_secs());
    let load_average_1m = load_average();
    let cpus = std::thread::available_parallelism().map_or(1, usize::from);
    let plan = &config.plan;
    let generator = Arc::new(
        BundleGenerator::load_with_decode_precision(&config.bundle, config.decode_precision)
            .map_err(|source| BenchError::Bundle {
                dir: config.bundle.clone(),
                source,
            })?,
    );
    let label = pick_label(generator.info().labels.as_slice())?;
    tracing::info!(bundle = %config.bundle.display(), quick = config.quick, "bench: starting");

    let probe = MatmulProbe::new()?;
    let matmul = bench_matmul(&probe, plan.matmul_reps)?;
    tracing::info!(gflops = matmul.gflops, "bench: matmul roofline");
    let components = Components::new(&generator, &label)?;
    let rollout = components.bench_rollout(plan.reps)?;
    tracing::info!(ms_per_frame = rollout.ms_per_frame, "bench: rollout");
    let decoder = components.bench_decoder(plan.reps, &probe, matmul.gflops)?;
    tracing::info!(encode_ms = decoder.encode_ms, "bench: decoder");
    let pipeline = bench_pipeline(&generator, &label, plan.request_reps)?;
    tracing::info!(total_ms = pipeline.total_ms, "bench: in-process pipeline");
    let arkit = bench_arkit(&generator, &label, plan.reps)?;
    if let Some(a) = &arkit {
        tracing::info!(
            basis_build_ms = a.basis_build_ms,
            solve_us_per_frame = a.solve_us_per_frame,
            "bench: ARKit curves"
        );
    }

    let server_config = ServerConfig {
        addr: SocketAddr::from(([127, 0, 0, 1], 0)),
        workers: ServerConfig::default().workers,
        queue_depth: 64,
        drain_grace: Duration::from_secs(2),
        ..ServerConfig::default()
    };
    let workers = server_config.workers;
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .thread_name("fc4dfs-bench")
        .build()
        .map_err(BenchError::Runtime)?;
    let tokio_workers = runtime.metrics().num_workers();
    let dyn_generator: Arc<dyn Generator> = generator.clone();
    let (server_job, encoding, http) =
        runtime.block_on(bench_server(server_config, dyn_generator, &label, plan))?;
    drop(runtime);
    let http_ttff = http
        .cells
        .iter()
        .find(|c| c.format == Format::Ndjson.as_str() && c.clients == 1)
        .map(|c| c.ttff_ms_p50);

    let breakdown = HTTP_FORMATS
        .iter()
        .filter_map(|format| {
            let name = format.as_str();
            let cell = http
                .cells
                .iter()
                .find(|c| c.format == name && c.clients == 1)?;
            let job = server_job.get(name)?;
            let enc = encoding.formats.get(name)?;
            Some((
                name.to_string(),
                breakdown_of(&rollout, &decoder, &pipeline, enc, job, cell),
            ))
        })
        .collect();

    let bundle = generator.bundle();
    let (git_commit, git_dirty) = git_state();
    let build_profile = if cfg!(debug_assertions) {
        "debug"
    } else {
        "release"
    };
    let mut warnings = Vec::new();
    if cfg!(debug_assertions) {
        warnings.push(
            "debug build (dev profile): figures are not representative; use `cargo build --release`"
                .to_string(),
        );
    }
    if config.quick {
        warnings.push("quick mode: few repetitions, figures are noisy".to_string());
    }
    if let Some(load) = load_average_1m.filter(|l| *l > 0.5 * cpus as f64) {
        warnings.push(format!(
            "the machine was busy when the bench started (1-minute load {load:.2} on {cpus} CPUs)"
        ));
    }
    let binary_git_commit = Some(env!("FC4DFS_BUILD_COMMIT").to_string()).filter(|c| !c.is_empty());
    if let (Some(binary), Some(checkout)) = (&binary_git_commit, &git_commit)
        && binary != checkout
    {
        warnings.push(format!(
            "the binary was built from {binary}, the checkout it ran in is at {checkout}"
        ));
    }
    let errors: usize = http.cells.iter().map(|c| c.errors).sum();
    if errors > 0 {
        warnings.push(format!("{errors} HTTP requests failed"));
    }
    let meta = Meta {
        bundle: bundle.manifest.name.clone(),
        bundle_dir: config.bundle.display().to_string(),
        vertex_count: generator.info().vertex_count,
        landmark_count: generator.info().landmark_count,
        decoder_variant: bundle.decoder_variant_name().to_string(),
        decode_precision: generator.info().decode_precision.clone(),
        label,
        threads: Threads {
            rayon: rayon::current_num_threads(),
            candle: candle_core::utils::get_num_threads(),
            inference_workers: workers,
            tokio_workers,
        },
        cpus,
        load_average_1m,
        build_profile: build_profile.to_string(),
        quick: config.quick,
        version: env!("CARGO_PKG_VERSION").to_string(),
        git_commit,
        binary_git_commit,
        git_dirty,
        timestamp: rfc3339(unix_time_s),
        unix_time_s,
        elapsed_s: started.elapsed().as_secs_f64(),
    };
    tracing::info!(elapsed_s = meta.elapsed_s, "bench: done");
    Ok(BenchReport {
        meta,
        warnings,
        decode_flops_per_frame: decoder.decode_flops_per_frame,
        dense_decode_flops_per_frame: decoder.dense_decode_flops_per_frame,
        encode_flops: decoder.encode_flops,
        ttff_first_generated_ms: FirstGenerated {
            in_process: pipeline.ttff_ms,
            http: http_ttff,
        },
        matmul,
        rollout,
        decoder,
        in_process: InProcess {
            frames: REQUEST_FRAMES,
            runs: plan.request_reps,
            pipeline,
            server_job,
        },
        encoding,
        http,
        breakdown,
        arkit,
    })
}

/// Time the ARKit basis build for a new neutral (the template, scaled and sheared a little, so
/// that the cache does not answer) and the per-frame solve on a generated sequence.
fn bench_arkit(
    generator: &BundleGenerator,
    label: &str,
    runs: usize,
) -> Result<Option<ArkitBench>, BenchError> {
    let Some(basis) = generator.arkit() else {
        return Ok(None);
    };
    let runs = runs.max(1);
    let template = &generator.template().vertices;
    let mut build = Vec::new();
    for run in 0..runs.min(5) {
        let k = 1.0 + 0.01 * (run + 1) as f32;
        let neutral: Vec<[f32; 3]> = template
            .iter()
            .map(|v| [v[0] * k + 0.02 * v[1], v[1] * k, v[2] * k])
            .collect();
        let t0 = Instant::now();
        std::hint::black_box(basis.build_rig(&neutral).map_err(model_err("arkit"))?);
        build.push(ms(t0.elapsed()));
    }
    let mut p = params(label);
    p.output = crate::core::OutputKind::Displacements;
    let frames = generator.generate_all(&p).map_err(model_err("arkit"))?;
    let rig = basis.template_rig();
    let displacements: Vec<&[[f32; 3]]> = frames.iter().map(|f| f.values.as_slice()).collect();
    let n = displacements.len().max(1) as f64;
    let (mut one, mut seq, mut bounded) = (Vec::new(), Vec::new(), Vec::new());
    let mut solved = Vec::new();
    let projections: Vec<(Vec<f64>, f64)> = displacements
        .iter()
        .map(|d| rig.projection(d))
        .collect::<Result<_, _>>()
        .map_err(model_err("arkit"))?;
    for _ in 0..runs {
        let t0 = Instant::now();
        let mut previous: Option<Vec<f32>> = None;
        for d in &displacements {
            let f = rig
                .solve(d, previous.as_deref())
                .map_err(model_err("arkit"))?;
            previous = Some(f.weights);
        }
        one.push(t0.elapsed().as_secs_f64() * 1e6 / n);
        let t0 = Instant::now();
        solved = rig
            .solve_sequence(&displacements)
            .map_err(model_err("arkit"))?;
        seq.push(t0.elapsed().as_secs_f64() * 1e6 / n);
        let t0 = Instant::now();
        let mut warm: Option<Vec<f64>> = None;
        for (b, norm) in &projections {
            let f = rig.solve_projected(b, *norm, warm.as_deref());
            warm = Some(f.weights.iter().map(|&w| f64::from(w)).collect());
        }
        bounded.push(t0.elapsed().as_secs_f64() * 1e6 / n);
    }
    let residuals: Vec<f64> = solved.iter().map(|f| f64::from(f.residual_mm)).collect();
    if residuals.is_empty() {
        return Err(model_err("arkit")("no frames were solved"));
    }
    Ok(Some(ArkitBench {
        frames: displacements.len(),
        runs,
        basis_build_ms: median(&build),
        solve_us_per_frame: median(&one),
        solve_sequence_us_per_frame: median(&seq),
        bounded_solve_us_per_frame: median(&bounded),
        residual_mm_mean: residuals.iter().sum::<f64>() / residuals.len() as f64,
        residual_mm_max: residuals.iter().copied().fold(0.0, f64::max),
    }))
}

/// `high_smile` when the model has it, else its first label.
fn pick_label(labels: &[String]) -> Result<String, BenchError> {
    labels
        .iter()
        .find(|l| *l == "high_smile")
        .or_else(|| labels.first())
        .cloned()
        .ok_or_else(|| BenchError::Model {
            stage: "labels",
            message: "the model has no labels".into(),
        })
}

fn params(label: &str) -> GenerateParams {
    GenerateParams {
        label: label.to_string(),
        profile: Profile::Return,
        frames: REQUEST_FRAMES,
        fps: REQUEST_FPS,
        neutral: None,
        intensity: 1.0,
        output: OutputKind::Positions,
        include_landmarks: false,
        controls: Default::default(),
    }
}

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

/// Median of `values` (mean of the middle two for an even count); NaN when empty.
pub fn median(values: &[f64]) -> f64 {
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    let n = v.len();
    match n {
        0 => f64::NAN,
        _ if n % 2 == 1 => v[n / 2],
        _ => 0.5 * (v[n / 2 - 1] + v[n / 2]),
    }
}

/// Nearest-rank percentile `p` (0..=100) of `values`; NaN when empty.
pub fn percentile(values: &[f64], p: f64) -> f64 {
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    if v.is_empty() {
        return f64::NAN;
    }
    let rank = (p / 100.0 * v.len() as f64).ceil() as usize;
    v[rank.clamp(1, v.len()) - 1]
}

/// Median wall time in ms of `runs` runs of `f`, after one warm-up run.
fn median_ms(
    runs: usize,
    mut f: impl FnMut() -> Result<(), BenchError>,
) -> Result<f64, BenchError> {
    f()?;
    let mut times = Vec::with_capacity(runs);
    for _ in 0..runs.max(1) {
        let t = Instant::now();
        f()?;
        times.push(ms(t.elapsed()));
    }
    Ok(median(&times))
}

/// The roofline's operands, `MATMUL_N x MATMUL_N` each, made once.
struct MatmulProbe {
    a: Tensor,
    b: Tensor,
}

impl MatmulProbe {
    fn new() -> Result<Self, BenchError> {
        let n = MATMUL_N;
        let random = || Tensor::randn(0f32, 1.0, (n, n), &Device::Cpu).map_err(model_err("matmul"));
        Ok(Self {
            a: random()?,
            b: random()?,
        })
    }

    fn run(&self) -> Result<(), BenchError> {
        let c = self.a.matmul(&self.b).map_err(model_err("matmul"))?;
        std::hint::black_box(c);
        Ok(())
    }

    /// GFLOP/s of a run taking `ms`.
    fn gflops(ms: f64) -> f64 {
        2.0 * (MATMUL_N as f64).powi(3) / (ms * 1e6)
    }
}

fn bench_matmul(probe: &MatmulProbe, runs: usize) -> Result<Matmul, BenchError> {
    let ms = median_ms(runs, || probe.run())?;
    Ok(Matmul {
        n: MATMUL_N,
        runs: runs.max(1),
        ms,
        gflops: MatmulProbe::gflops(ms),
    })
}

/// Untimed calls of each batch size before [`back_to_back_rounds`]' timed ones, as
/// `scripts/ort_bench.py`'s `--warmup` for the peer.
const WARMUP_CALLS: usize = 3;

/// Milliseconds of `runs` calls of `f(batch)` per batch size, after [`WARMUP_CALLS`] untimed
/// ones of each. In rounds of every size, so that the VM's drift hits them alike (each size in a
/// block of its own, the bench's batch 1 over batch 8 read 1.36 to 1.68 from run to run); each
/// timed call right after an untimed one of its own size, as a streaming decode's next chunk
/// follows the last and as the ONNX Runtime peer is timed (right after a 32-frame call, batch 1
/// read 1.78 and 1.74 times batch 8 in two runs).
fn back_to_back_rounds(
    runs: usize,
    batches: &[usize],
    mut f: impl FnMut(usize) -> Result<(), BenchError>,
) -> Result<Vec<Vec<f64>>, BenchError> {
    for &batch in batches {
        for _ in 0..WARMUP_CALLS {
            f(batch)?;
        }
    }
    let mut times = vec![Vec::with_capacity(runs.max(1)); batches.len()];
    for _ in 0..runs.max(1) {
        for (&batch, times) in batches.iter().zip(&mut times) {
            f(batch)?;
            let t = Instant::now();
            f(batch)?;
            times.push(ms(t.elapsed()));
        }
    }
    Ok(times)
}

/// `runs` timed calls of `f`, each followed by a timed matmul: the per-call times and each
/// pair's matmul GFLOP/s (after one untimed warm-up of each).
fn interleaved_with_matmul(
    probe: &MatmulProbe,
    runs: usize,
    mut f: impl FnMut() -> Result<(), BenchError>,
) -> Result<(Vec<f64>, Vec<f64>), BenchError> {
    f()?;
    probe.run()?;
    let (mut calls, mut matmuls) = (Vec::new(), Vec::new());
    for _ in 0..runs.max(1) {
        let t = Instant::now();
        f()?;
        calls.push(ms(t.elapsed()));
        let t = Instant::now();
        probe.run()?;
        matmuls.push(MatmulProbe::gflops(ms(t.elapsed())));
    }
    Ok((calls, matmuls))
}

/// The interleaved roofline of a batch's calls (`calls` ms, `matmuls` GFLOP/s, pairwise) for
/// per-call FLOP counts `flops` (as run) and `dense` (as written).
fn interleaved_roofline(
    calls: &[f64],
    matmuls: &[f64],
    batch: usize,
    flops: f64,
    dense: f64,
) -> InterleavedRoofline {
    let fraction = |count: f64| {
        let ratios: Vec<f64> = calls
            .iter()
            .zip(matmuls)
            .map(|(ms, g)| count / (ms * 1e6) / g)
            .collect();
        median(&ratios)
    };
    InterleavedRoofline {
        pairs: calls.len().min(matmuls.len()),
        ms_per_frame: median(calls) / batch.max(1) as f64,
        matmul_gflops: median(matmuls),
        fraction_of_matmul: fraction(flops),
        dense_fraction_of_matmul: fraction(dense),
    }
}

/// The networks' inputs for one request on the template, prepared once.
struct Components<'a> {
    generator: &'a BundleGenerator,
    label: u32,
    lm0: Tensor,
    lm0_flat: Tensor,
}

impl<'a> Components<'a> {
    fn new(generator: &'a BundleGenerator, label: &str) -> Result<Self, BenchError> {
        let bundle = generator.bundle();
        let label = bundle
            .labels
            .iter()
            .position(|l| l == label)
            .ok_or_else(|| BenchError::Model {
                stage: "labels",
                message: format!("unknown label {label}"),
            })? as u32;
        let template = &bundle.topology.template.vertices;
        let lms = crate::mesh::gather_points(template, &bundle.topology.landmarks);
        let norm = &bundle.normalizer;
        let lm0 = Tensor::from_vec(norm.normalize_flat(&lms), (1, lms.len(), 3), &Device::Cpu)
            .map_err(model_err("inputs"))?;
        let lm0_flat = lm0.squeeze(0).map_err(model_err("inputs"))?;
        Ok(Self {
            generator,
            label,
            lm0,
            lm0_flat,
        })
    }

    /// `[frames, 68, 3]` normalised landmarks.
    fn rollout(&self, frames: usize) -> Result<Tensor, BenchError> {
        self.generator
            .bundle()
            .landmarks
            .rollout(
                &self.lm0,
                &[self.label],
                &[Profile::Return.index() as u32],
                frames,
                REQUEST_FPS,
            )
            .map_err(model_err("rollout"))?
            .squeeze(0)
            .map_err(model_err("rollout"))
    }

    fn bench_rollout(&self, runs: usize) -> Result<Rollout, BenchError> {
        let mut cases = Vec::new();
        for frames in ROLLOUT_FRAMES {
            let ms_per_call = median_ms(runs, || {
                std::hint::black_box(self.rollout(frames)?);
                Ok(())
            })?;
            cases.push(RolloutCase {
                frames,
                ms_per_call,
                ms_per_frame: ms_per_call / frames as f64,
            });
        }
        let ms_per_frame = cases
            .iter()
            .find(|c| c.frames == REQUEST_FRAMES)
            .map_or(f64::NAN, |c| c.ms_per_frame);
        Ok(Rollout {
            batch: 1,
            runs: runs.max(1),
            cases,
            ms_per_frame,
        })
    }

    /// The template's identity features made afresh as the pipeline makes a neutral's
    /// ([`crate::pipeline::encode_neutral`]: encoded and bound to its landmarks, `lambda
    /// MLP_n(lm0)` computed once, counted in `encode_flops`). Unbound, every decode call
    /// recomputed that share, streaming MLP_n's 3.5 MB output layer: about 0.4 ms per batch-1
    /// call that no request pays.
    fn features(&self) -> Result<IdentityFeatures, BenchError> {
        let bundle = self.generator.bundle();
        crate::pipeline::encode_neutral(bundle, &bundle.topology.template.vertices)
            .map_err(model_err("encode"))
    }

    fn decode(
        &self,
        features: &IdentityFeatures,
        rolled: &Tensor,
        start: usize,
        len: usize,
    ) -> Result<(), BenchError> {
        let frames = rolled.narrow(0, start, len).map_err(model_err("decode"))?;
        self.decode_chunked(features, &frames, ChunkPlan::Fixed(len))
    }

    /// `landmarks` through the pipeline's one chunked decode, `chunk` frames per call.
    fn decode_chunked(
        &self,
        features: &IdentityFeatures,
        landmarks: &Tensor,
        plan: ChunkPlan,
    ) -> Result<(), BenchError> {
        let decoder = self.generator.bundle().decoder.as_dyn();
        crate::pipeline::decode_chunked(
            decoder,
            features,
            landmarks,
            &self.lm0_flat,
            plan,
            &mut |_, _, out| {
                std::hint::black_box(out);
                Ok(ControlFlow::Continue(()))
            },
        )
        .map_err(model_err("decode"))?;
        Ok(())
    }

    fn bench_decoder(
        &self,
        runs: usize,
        probe: &MatmulProbe,
        matmul_gflops: f64,
    ) -> Result<DecoderReport, BenchError> {
        let bundle = self.generator.bundle();
        let encode_ms = median_ms(runs, || {
            std::hint::black_box(self.features()?);
            Ok(())
        })?;
        let features = self.features()?;
        let longest = DECODE_BATCHES.iter().copied().max().unwrap_or(1);
        let rolled = self.rollout(longest.max(REQUEST_FRAMES) + 1)?;
        let (flops, encode_flops, dense_flops) = match &bundle.decoder {
            Decoder::Miad(m) => (
                Some(m.decode_flops_per_frame() as u64),
                Some(m.encode_flops() as u64),
                Some(m.dense_decode_flops_per_frame() as u64),
            ),
            Decoder::Pca(_) => (None, None, None),
        };
        let mut batches = Vec::new();
        let warm = back_to_back_rounds(runs, &DECODE_BATCHES, |batch| {
            self.decode(&features, &rolled, 1, batch)
        })?;
        let rounds_of = |b: usize| {
            let at = DECODE_BATCHES.iter().position(|&x| x == b);
            (
                at.and_then(|i| warm.get(i)).map_or(&[][..], Vec::as_slice),
                b,
            )
        };
        let batch1_over_8_rounds = Spread::of(&per_frame_round_ratios(rounds_of(1), rounds_of(8)));
        for (batch, calls) in DECODE_BATCHES.into_iter().zip(warm.iter()) {
            let call = || self.decode(&features, &rolled, 1, batch);
            let (cold_calls, matmuls) = interleaved_with_matmul(probe, runs, call)?;
            let ms_per_call = median(calls);
            let interleaved = flops.zip(dense_flops).map(|(f, d)| {
                let per_call = |count: u64| count as f64 * batch as f64;
                interleaved_roofline(&cold_calls, &matmuls, batch, per_call(f), per_call(d))
            });
            let ms_per_frame = ms_per_call / batch as f64;
            let frame_ms: Vec<f64> = calls.iter().map(|c| c / batch as f64).collect();
            let spread = Spread::of(&frame_ms);
            let ms_per_frame_quartiles = [spread.quartile_low, spread.quartile_high];
            let gflops = flops.map(|f| f as f64 * batch as f64 / (ms_per_call * 1e6));
            let dense_gflops = dense_flops.map(|f| f as f64 * batch as f64 / (ms_per_call * 1e6));
            batches.push(DecodeBatch {
                batch,
                ms_per_call,
                ms_per_frame,
                ms_per_frame_quartiles,
                frames_per_s: 1e3 / ms_per_frame,
                gflops,
                fraction_of_matmul: gflops.map(|g| g / matmul_gflops),
                dense_gflops,
                dense_fraction_of_matmul: dense_gflops.map(|g| g / matmul_gflops),
                interleaved,
            });
            tracing::info!(batch, ms_per_frame, "bench: decode");
        }
        let request_frames = rolled
            .narrow(0, 1, REQUEST_FRAMES - 1)
            .map_err(model_err("decode"))?;
        let pipeline_decode_ms = median_ms(runs, || {
            self.decode_chunked(&features, &request_frames, ChunkPlan::STREAM)
        })?;
        let fixed_chunk_decode_ms = median_ms(runs, || {
            self.decode_chunked(&features, &request_frames, ChunkPlan::Fixed(DECODE_CHUNK))
        })?;
        let per_frame = |b: usize| {
            batches
                .iter()
                .find(|x| x.batch == b)
                .map_or(f64::NAN, |x| x.ms_per_frame)
        };
        let side_by_side = self.bench_side_by_side(&features, &rolled, runs)?;
        let batch32_speedup_over_8 = per_frame(8) / per_frame(32);
        let batch8_speedup_over_1 = per_frame(1) / per_frame(8);
        Ok(DecoderReport {
            variant: bundle.decoder_variant_name().to_string(),
            decode_flops_per_frame: flops,
            encode_flops,
            dense_decode_flops_per_frame: dense_flops,
            runs: runs.max(1),
            encode_ms,
            batches,
            pipeline_chunk: DECODE_CHUNK,
            pipeline_decode_ms,
            fixed_chunk_decode_ms,
            batch8_speedup_over_1,
            batch1_over_8_rounds,
            batch32_speedup_over_8,
            cross_request_batching_worth_it: batch32_speedup_over_8 > BATCHING_WORTH_IT,
            side_by_side,
        })
    }

    /// [`SideBySide`]: rounds of a pooled batch-8 block, then batch 1 and batch 8 side by side.
    fn bench_side_by_side(
        &self,
        features: &IdentityFeatures,
        rolled: &Tensor,
        runs: usize,
    ) -> Result<Option<SideBySide>, BenchError> {
        let decodes = rayon::current_num_threads();
        if decodes < 2 {
            return Ok(None);
        }
        let pools = one_thread_pools(decodes)?;
        let frames = SIDE_BY_SIDE_FRAMES;
        // `frames` frames in calls of `batch`; each block follows one untimed call (`frames` =
        // `batch`) of its size
        let calls = |batch: usize, frames: usize| {
            move || -> Result<(), BenchError> {
                for _ in 0..frames / batch {
                    self.decode(features, rolled, 1, batch)?;
                }
                Ok(())
            }
        };
        let pooled_frames = frames * decodes;
        let (mut pooled, mut one, mut eight) = (Vec::new(), Vec::new(), Vec::new());
        for _ in 0..runs.max(1) {
            calls(8, 8)()?;
            let t = Instant::now();
            calls(8, pooled_frames)()?;
            pooled.push(ms(t.elapsed()) / pooled_frames as f64);
            for (batch, per_frame) in [(1, &mut one), (8, &mut eight)] {
                let block = side_by_side(&pools, calls(batch, batch), calls(batch, frames))?;
                per_frame.push(block / pooled_frames as f64);
            }
        }
        let over_pooled = |x: &[f64]| {
            let ratios: Vec<f64> = x.iter().zip(&pooled).map(|(a, b)| a / b).collect();
            Spread::of(&ratios)
        };
        Ok(Some(SideBySide {
            decodes,
            frames_per_block: frames,
            batch1_ms_per_frame: median(&one),
            batch8_ms_per_frame: median(&eight),
            batch1_over_pooled_8: over_pooled(&one),
            batch8_over_pooled_8: over_pooled(&eight),
        }))
    }
}

/// Frames each side-by-side decode makes per timed block ([`SideBySide`]): a multiple of 8.
const SIDE_BY_SIDE_FRAMES: usize = 16;

/// `count` rayon pools of one thread each.
fn one_thread_pools(count: usize) -> Result<Vec<rayon::ThreadPool>, BenchError> {
    (0..count)
        .map(|i| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(1)
                .thread_name(move |_| format!("fc4dfs-bench-side-{i}"))
                .build()
                .map_err(model_err("side-by-side pools"))
        })
        .collect()
}

/// Milliseconds from the moment every pool has run `warm` until every pool has run `timed`:
/// one run of each per pool, all at once, each on its own pool's thread.
fn side_by_side<W, T>(pools: &[rayon::ThreadPool], warm: W, timed: T) -> Result<f64, BenchError>
where
    W: Fn() -> Result<(), BenchError> + Sync,
    T: Fn() -> Result<(), BenchError> + Sync,
{
    let ready = std::sync::Barrier::new(pools.len() + 1);
    let (warm, timed, ready) = (&warm, &timed, &ready);
    std::thread::scope(|scope| {
        let runs: Vec<_> = pools
            .iter()
            .map(|pool| {
                scope.spawn(move || {
                    // a panic before the barrier would leave the others waiting on it
                    let warmed = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                        pool.install(warm)
                    }))
                    .unwrap_or_else(|_| {
                        Err(BenchError::Model {
                            stage: "side-by-side decode",
                            message: "a warm-up call panicked".into(),
                        })
                    });
                    ready.wait();
                    warmed.and_then(|()| pool.install(timed))
                })
            })
            .collect();
        ready.wait();
        let t = Instant::now();
        for run in runs {
            run.join().map_err(|_| BenchError::Model {
                stage: "side-by-side decode",
                message: "a decode thread panicked".into(),
            })??;
        }
        Ok(ms(t.elapsed()))
    })
}

/// The pipeline on this thread, timing frame 0, frame 1 and the end through the sink.
fn bench_pipeline(
    generator: &BundleGenerator,
    label: &str,
    runs: usize,
) -> Result<Timing, BenchError> {
    let params = params(label);
    let mut first = Vec::new();
    let mut decoded = Vec::new();
    let mut total = Vec::new();
    for run in 0..=runs.max(1) {
        let t0 = Instant::now();
        let (mut t_first, mut t_decoded) = (None, None);
        let frames = generator
            .generate(&params, &mut |frame: Frame| {
                match frame.index {
                    0 => t_first = Some(t0.elapsed()),
                    1 => t_decoded = Some(t0.elapsed()),
                    _ => {}
                }
                std::hint::black_box(frame);
                ControlFlow::Continue(())
            })
            .map_err(model_err("pipeline"))?;
        let elapsed = t0.elapsed();
        let (Some(a), Some(b)) = (t_first, t_decoded) else {
            return Err(BenchError::Model {
                stage: "pipeline",
                message: format!("produced {frames} frames"),
            });
        };
        if run > 0 {
            first.push(ms(a));
            decoded.push(ms(b));
            total.push(ms(elapsed));
        }
    }
    Ok(Timing {
        neutral_frame_ms: median(&first),
        ttff_ms: median(&decoded),
        total_ms: median(&total),
        bytes: None,
    })
}

fn prepared(
    generator: &dyn Generator,
    state: &AppState,
    label: &str,
    format: Format,
) -> Result<Prepared, BenchError> {
    let fields = RequestFields {
        spec: RequestSpec {
            label: label.to_string(),
            profile: Some(Profile::Return),
            frames: Some(REQUEST_FRAMES),
            fps: Some(REQUEST_FPS),
            ..Default::default()
        },
        format: Some(format),
        ..Default::default()
    };
    prepare(fields, generator, state.request_limits(), Format::Json)
        .map_err(|e| server_err("prepare")(e.message))
}

/// Start the real server on loopback, time the job path in-process, the encoders, then HTTP.
async fn bench_server(
    config: ServerConfig,
    generator: Arc<dyn Generator>,
    label: &str,
    plan: &BenchPlan,
) -> Result<(BTreeMap<String, Timing>, Encoding, Http), BenchError> {
    let addr = config.addr;
    let workers = config.workers;
    let state = AppState::with_generator(config, generator.clone())
        .await
        .map_err(server_err("start"))?;
    let listener = tokio::net::TcpListener::bind(addr)
        .await
        .map_err(server_err("bind"))?;
    let local = listener.local_addr().map_err(server_err("bind"))?;
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let serving = tokio::spawn(server::serve(listener, state.clone(), async move {
        let _ = stopped.await;
    }));
    tracing::info!(addr = %local, "bench: server listening");

    let outcome = async {
        let mut jobs = BTreeMap::new();
        for format in HTTP_FORMATS {
            let timing = bench_server_job(&state, &generator, label, format, plan).await?;
            jobs.insert(format.as_str().to_string(), timing);
        }
        let encoding = bench_encoding(&state, &generator, label, plan)?;
        let http = bench_http(local, workers, &generator, label, plan).await?;
        Ok::<_, BenchError>((jobs, encoding, http))
    }
    .await;
    let _ = stop.send(());
    match serving.await {
        Ok(Ok(())) => {}
        Ok(Err(e)) => tracing::warn!(error = %e, "bench: the server stopped with an error"),
        Err(e) => tracing::warn!(error = %e, "bench: the server task failed"),
    }
    outcome
}

/// Chunks of a streaming response: header, one per frame, end.
async fn bench_server_job(
    state: &AppState,
    generator: &Arc<dyn Generator>,
    label: &str,
    format: Format,
    plan: &BenchPlan,
) -> Result<Timing, BenchError> {
    let mut first = Vec::new();
    let mut decoded = Vec::new();
    let mut total = Vec::new();
    let mut bytes = 0;
    for run in 0..=plan.request_reps.max(1) {
        let t0 = Instant::now();
        let prepared = prepared(generator.as_ref(), state, label, format)?;
        let mut receiver = state
            .start_job(generator.clone(), &prepared, true, state.deadline())
            .await
            .map_err(|e| server_err("job")(e.message))?;
        let (mut chunks, mut t_first, mut t_decoded) = (0usize, None, None);
        bytes = 0;
        while let Some(chunk) = receiver.recv().await {
            match chunk {
                Chunk::Data(data) | Chunk::Document(Document { bytes: data, .. }) => {
                    chunks += 1;
                    bytes += data.len();
                    match chunks {
                        2 => t_first = Some(t0.elapsed()),
                        3 => t_decoded = Some(t0.elapsed()),
                        _ => {}
                    }
                }
                Chunk::Failed(e) => return Err(server_err("job")(e)),
            }
        }
        let elapsed = t0.elapsed();
        let (Some(a), Some(b)) = (t_first, t_decoded) else {
            return Err(server_err("job")(format!(
                "the stream had only {chunks} chunks"
            )));
        };
        if chunks != REQUEST_FRAMES + 2 {
            return Err(server_err("job")(format!(
                "the stream had {chunks} chunks, expected {}",
                REQUEST_FRAMES + 2
            )));
        }
        if run > 0 {
            first.push(ms(a));
            decoded.push(ms(b));
            total.push(ms(elapsed));
        }
    }
    Ok(Timing {
        neutral_frame_ms: median(&first),
        ttff_ms: median(&decoded),
        total_ms: median(&total),
        bytes: Some(bytes),
    })
}

/// The server's response encoders over one request's 30 frames.
fn bench_encoding(
    state: &AppState,
    generator: &Arc<dyn Generator>,
    label: &str,
    plan: &BenchPlan,
) -> Result<Encoding, BenchError> {
    let mut frames = Vec::new();
    generator
        .generate(&params(label), &mut |f| {
            frames.push(f);
            ControlFlow::Continue(())
        })
        .map_err(model_err("encoding frames"))?;
    let faces = &generator.template().faces;
    let mut formats = BTreeMap::new();
    for format in HTTP_FORMATS {
        let prepared = prepared(generator.as_ref(), state, label, format)?;
        let mut times = Vec::new();
        let mut bytes = 0;
        for run in 0..=plan.request_reps.max(1) {
            let input = frames.clone();
            let t0 = Instant::now();
            let mut encoder = encoder_for(&prepared, faces);
            let enc = |e: EncodeError| server_err("encoding")(e);
            bytes = encoder.begin().map_err(enc)?.map_or(0, |b| b.len());
            let n = input.len();
            for frame in input {
                bytes += encoder.frame(frame).map_err(enc)?.map_or(0, |b| b.len());
            }
            bytes += encoder.finish(n).map_err(enc)?.len();
            if run > 0 {
                times.push(ms(t0.elapsed()));
            }
        }
        let t = median(&times);
        formats.insert(
            format.as_str().to_string(),
            EncodingCase {
                ms: t,
                ms_per_frame: t / frames.len() as f64,
                bytes,
                mb_per_s: bytes as f64 / (t * 1e3),
            },
        );
    }
    Ok(Encoding {
        frames: frames.len(),
        runs: plan.request_reps.max(1),
        formats,
    })
}

/// One HTTP request's figures.
struct Sample {
    latency_ms: f64,
    ttfb_ms: f64,
    ttff_ms: f64,
    bytes: usize,
}

/// How frame 0's end shows in a response body.
#[derive(Clone, Copy)]
enum FirstFrame {
    /// The second newline (after the header line).
    Ndjson,
    /// This many bytes (header and one frame record).
    Bytes(usize),
}

/// POST one request and read its whole body, checking that the stream ends well.
async fn one_request(
    client: &reqwest::Client,
    url: &str,
    body: &serde_json::Value,
    format: Format,
    first_frame: FirstFrame,
) -> Result<Sample, String> {
    let t0 = Instant::now();
    let mut response = client
        .post(url)
        .json(body)
        .send()
        .await
        .map_err(|e| e.to_string())?;
    let status = response.status();
    let (mut ttfb, mut ttff) = (None, None);
    let (mut bytes, mut newlines) = (0usize, 0usize);
    let mut tail: Vec<u8> = Vec::new();
    while let Some(chunk) = response.chunk().await.map_err(|e| e.to_string())? {
        if chunk.is_empty() {
            continue;
        }
        ttfb.get_or_insert_with(|| t0.elapsed());
        bytes += chunk.len();
        let reached = match first_frame {
            FirstFrame::Ndjson => {
                newlines += chunk.iter().filter(|b| **b == b'\n').count();
                // the header line, frame 0's, then frame 1's
                newlines >= 3
            }
            FirstFrame::Bytes(n) => bytes >= n,
        };
        if reached {
            ttff.get_or_insert_with(|| t0.elapsed());
        }
        tail.extend_from_slice(&chunk);
        if tail.len() > 512 {
            tail.drain(..tail.len() - 512);
        }
    }
    let latency = t0.elapsed();
    if !status.is_success() {
        return Err(format!(
            "status {status}: {}",
            String::from_utf8_lossy(&tail)
        ));
    }
    let complete = match format {
        Format::Fc4d => {
            let end = tail.len().checked_sub(5).map(|i| &tail[i..]);
            matches!(end, Some([fc4d::TAG_END, rest @ ..])
                if u32::from_le_bytes([rest[0], rest[1], rest[2], rest[3]]) as usize == REQUEST_FRAMES)
        }
        _ => String::from_utf8_lossy(&tail)
            .lines()
            .last()
            .is_some_and(|l| l.contains("\"done\":true")),
    };
    match (complete, ttfb, ttff) {
        (true, Some(ttfb), Some(ttff)) => Ok(Sample {
            latency_ms: ms(latency),
            ttfb_ms: ms(ttfb),
            ttff_ms: ms(ttff),
            bytes,
        }),
        _ => Err(format!("the {} stream ended early", format.as_str())),
    }
}

fn http_client() -> Result<reqwest::Client, BenchError> {
    reqwest::Client::builder()
        .pool_max_idle_per_host(1)
        .tcp_nodelay(true)
        .timeout(Duration::from_secs(300))
        .build()
        .map_err(|e| BenchError::Http(format!("cannot build a client: {e}")))
}

async fn bench_http(
    addr: SocketAddr,
    workers: usize,
    generator: &Arc<dyn Generator>,
    label: &str,
    plan: &BenchPlan,
) -> Result<Http, BenchError> {
    let url = format!("http://{addr}/v1/generate");
    let vertex_count = generator.info().vertex_count as u32;
    // the header, then the records of frames 0 and 1
    let fc4d_first = fc4d::HEADER_LEN
        + 2 * Fc4dHeader::new(
            vertex_count,
            None,
            REQUEST_FRAMES as u32,
            REQUEST_FPS,
            OutputKind::Positions,
            false,
        )
        .frame_record_len();
    let warm = http_client()?;
    let mut cells = Vec::new();
    for format in HTTP_FORMATS {
        let first = match format {
            Format::Fc4d => FirstFrame::Bytes(fc4d_first),
            _ => FirstFrame::Ndjson,
        };
        let body = serde_json::json!({
            "label": label,
            "frames": REQUEST_FRAMES,
            "fps": REQUEST_FPS,
            "format": format.as_str(),
        });
        one_request(&warm, &url, &body, format, first)
            .await
            .map_err(|e| BenchError::Http(format!("warm-up request: {e}")))?;
        for clients in HTTP_CLIENTS {
            let cell = run_cell(&url, &body, format, first, clients, plan).await?;
            tracing::info!(
                format = cell.format,
                clients,
                requests_per_s = cell.requests_per_s,
                p50_ms = cell.latency_ms_p50,
                "bench: HTTP cell"
            );
            cells.push(cell);
        }
    }
    Ok(Http {
        addr: addr.to_string(),
        frames: REQUEST_FRAMES,
        workers,
        cell_seconds: plan.http_cell.as_secs_f64(),
        min_requests_per_client: plan.http_min_per_client,
        cells,
    })
}

/// `clients` tasks, each with its own keep-alive client, issuing requests back to back.
async fn run_cell(
    url: &str,
    body: &serde_json::Value,
    format: Format,
    first: FirstFrame,
    clients: usize,
    plan: &BenchPlan,
) -> Result<HttpCell, BenchError> {
    let start = Instant::now();
    let until = start + plan.http_cell;
    let min = plan
        .http_min_per_client
        .max(plan.http_min_per_cell.div_ceil(clients.max(1)))
        .max(1);
    let mut tasks = Vec::with_capacity(clients);
    for _ in 0..clients {
        let client = http_client()?;
        let (url, body) = (url.to_string(), body.clone());
        tasks.push(tokio::spawn(async move {
            let mut samples = Vec::new();
            let mut errors = Vec::new();
            let mut done = 0;
            while done < min || Instant::now() < until {
                match one_request(&client, &url, &body, format, first).await {
                    Ok(s) => samples.push(s),
                    Err(e) => errors.push(e),
                }
                done += 1;
            }
            (samples, errors)
        }));
    }
    let mut samples = Vec::new();
    let mut errors = Vec::new();
    for task in tasks {
        let (s, e) = task
            .await
            .map_err(|e| BenchError::Http(format!("a client task failed: {e}")))?;
        samples.extend(s);
        errors.extend(e);
    }
    let wall = start.elapsed().as_secs_f64();
    if let Some(e) = errors.first() {
        tracing::warn!(
            errors = errors.len(),
            first = %e,
            format = format.as_str(),
            clients,
            "bench: HTTP requests failed"
        );
    }
    if samples.is_empty() {
        return Err(BenchError::Http(format!(
            "every {} request at {clients} clients failed: {}",
            format.as_str(),
            errors.first().map_or("", String::as_str)
        )));
    }
    let pick = |f: fn(&Sample) -> f64| samples.iter().map(f).collect::<Vec<_>>();
    let latency = pick(|s| s.latency_ms);
    let rps = samples.len() as f64 / wall;
    Ok(HttpCell {
        format: format.as_str().to_string(),
        clients,
        requests: samples.len(),
        errors: errors.len(),
        wall_s: wall,
        requests_per_s: rps,
        frames_per_s: rps * REQUEST_FRAMES as f64,
        latency_ms_p50: median(&latency),
        latency_ms_p99: (latency.len() >= MIN_P99_SAMPLES).then(|| percentile(&latency, 99.0)),
        latency_ms_max: latency.iter().copied().fold(f64::NAN, f64::max),
        ttfb_ms_p50: median(&pick(|s| s.ttfb_ms)),
        ttff_ms_p50: median(&pick(|s| s.ttff_ms)),
        response_bytes: samples.last().map_or(0, |s| s.bytes),
    })
}

fn breakdown_of(
    rollout: &Rollout,
    decoder: &DecoderReport,
    pipeline: &Timing,
    encoding: &EncodingCase,
    job: &Timing,
    cell: &HttpCell,
) -> Breakdown {
    let rollout_ms = rollout
        .cases
        .iter()
        .find(|c| c.frames == REQUEST_FRAMES)
        .map_or(f64::NAN, |c| c.ms_per_call);
    // no identity encode: the template's features are computed at load and cached, so a
    // request on the template never waits for one (`decoder.encode_ms` is what a new neutral
    // adds once)
    let model = rollout_ms + decoder.pipeline_decode_ms;
    let components: BTreeMap<String, f64> = [
        ("rollout", rollout_ms),
        ("decode", decoder.pipeline_decode_ms),
        ("frame_assembly", pipeline.total_ms - model),
        ("response_encoding", encoding.ms),
        (
            "server_job_overhead",
            job.total_ms - pipeline.total_ms - encoding.ms,
        ),
        ("network", cell.latency_ms_p50 - job.total_ms),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_string(), v))
    .collect();
    let (dominant, largest) = components
        .iter()
        .max_by(|a, b| a.1.total_cmp(b.1))
        .map_or((String::new(), f64::NAN), |(k, v)| (k.clone(), *v));
    Breakdown {
        http_total_ms: cell.latency_ms_p50,
        components_ms: components,
        dominant,
        dominant_share: largest / cell.latency_ms_p50,
    }
}

fn load_average() -> Option<f64> {
    std::fs::read_to_string("/proc/loadavg")
        .ok()?
        .split_whitespace()
        .next()?
        .parse()
        .ok()
}

/// The current directory's git commit and whether tracked files differ from it (`None` outside a
/// repository or without git).
fn git_state() -> (Option<String>, Option<bool>) {
    let git = |args: &[&str]| {
        std::process::Command::new("git")
            .args(args)
            .stderr(std::process::Stdio::null())
            .output()
            .ok()
            .filter(|o| o.status.success())
            .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
    };
    let commit = git(&["rev-parse", "HEAD"]).filter(|c| !c.is_empty());
    let dirty = commit
        .as_ref()
        .and_then(|_| git(&["status", "--porcelain", "--untracked-files=no"]))
        .map(|s| !s.is_empty());
    (commit, dirty)
}

/// `unix` seconds as `YYYY-MM-DDTHH:MM:SSZ`.
pub fn rfc3339(unix: u64) -> String {
    let days = (unix / 86_400) as i64;
    let secs = unix % 86_400;
    // Howard Hinnant's civil_from_days.
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + i64::from(month <= 2);
    format!(
        "{year:04}-{month:02}-{day:02}T{:02}:{:02}:{:02}Z",
        secs / 3600,
        secs / 60 % 60,
        secs % 60
    )
}

/// The report as a few human-readable lines.
pub fn render_table(report: &BenchReport) -> String {
    use std::fmt::Write as _;
    let mut out = String::new();
    let m = &report.meta;
    let _ = writeln!(
        out,
        "fc4dfs bench: bundle {} ({} vertices, decoder {}), {} build, {} CPUs, {} candle threads, {} workers{}",
        m.bundle,
        m.vertex_count,
        m.decoder_variant,
        m.build_profile,
        m.cpus,
        m.threads.candle,
        m.threads.inference_workers,
        if m.quick { ", quick" } else { "" }
    );
    for w in &report.warnings {
        let _ = writeln!(out, "WARNING: {w}");
    }
    let _ = writeln!(
        out,
        "matmul {n}x{n}x{n}: {:.1} GFLOP/s ({:.1} ms)",
        report.matmul.gflops,
        report.matmul.ms,
        n = report.matmul.n
    );
    for c in &report.rollout.cases {
        let _ = writeln!(
            out,
            "rollout {:>4} frames: {:8.3} ms/frame ({:.2} ms/call)",
            c.frames, c.ms_per_frame, c.ms_per_call
        );
    }
    let d = &report.decoder;
    let _ = writeln!(
        out,
        "decoder {}: encode {:.2} ms/neutral ({} FLOP once), {} FLOP/frame",
        d.variant,
        d.encode_ms,
        d.encode_flops
            .map_or_else(|| "n/a".to_string(), |f| format!("{:.3}e9", f as f64 / 1e9)),
        d.decode_flops_per_frame
            .map_or_else(|| "n/a".to_string(), |f| format!("{:.3}e9", f as f64 / 1e9))
    );
    for b in &d.batches {
        let _ = writeln!(
            out,
            "decode batch {:>2}: {:8.3} ms/frame ({:.3} to {:.3}) {:9.2} ms/call {:>8} GFLOP/s ({} of the maths as written)",
            b.batch,
            b.ms_per_frame,
            b.ms_per_frame_quartiles[0],
            b.ms_per_frame_quartiles[1],
            b.ms_per_call,
            b.gflops.map_or_else(|| "n/a".into(), |g| format!("{g:.1}")),
            b.dense_gflops
                .map_or_else(|| "n/a".into(), |g| format!("{g:.1}"))
        );
        if let Some(i) = &b.interleaved {
            let _ = writeln!(
                out,
                "  against {} interleaved matmuls ({:.1} GFLOP/s): {:.0}% as written, {:.0}% as run",
                i.pairs,
                i.matmul_gflops,
                100.0 * i.dense_fraction_of_matmul,
                100.0 * i.fraction_of_matmul
            );
        }
    }
    let r = &d.batch1_over_8_rounds;
    let _ = writeln!(
        out,
        "decode batch 1 over 8 per frame: {:.2}x (within a round: {:.2}x, quartiles {:.2} to {:.2}, {} rounds)",
        d.batch8_speedup_over_1, r.median, r.quartile_low, r.quartile_high, r.rounds
    );
    if let Some(s) = &d.side_by_side {
        let _ = writeln!(
            out,
            "decode one per thread, {} side by side: batch 1 {:.2}x and batch 8 {:.2}x batch 8 over all threads per frame (within a round, medians of {})",
            s.decodes,
            s.batch1_over_pooled_8.median,
            s.batch8_over_pooled_8.median,
            s.batch1_over_pooled_8.rounds
        );
    }
    let _ = writeln!(
        out,
        "decode batch 32 vs 8 per frame: {:.2}x (cross-request batching {})",
        d.batch32_speedup_over_8,
        if d.cross_request_batching_worth_it {
            "worth it"
        } else {
            "not worth it"
        }
    );
    let p = &report.in_process.pipeline;
    let _ = writeln!(
        out,
        "in-process pipeline, {} frames: neutral frame 0 {:.1} ms, first generated frame {:.1} ms, total {:.1} ms",
        report.in_process.frames, p.neutral_frame_ms, p.ttff_ms, p.total_ms
    );
    for (f, t) in &report.in_process.server_job {
        let _ = writeln!(
            out,
            "in-process server job {f:>6}: first generated frame {:.1} ms, total {:.1} ms",
            t.ttff_ms, t.total_ms
        );
    }
    for (f, e) in &report.encoding.formats {
        let _ = writeln!(
            out,
            "encode {} frames as {f:>6}: {:.2} ms, {} bytes",
            report.encoding.frames, e.ms, e.bytes
        );
    }
    let _ = writeln!(
        out,
        "HTTP {:>6} {:>7} {:>8} {:>9} {:>9} {:>9} {:>9}",
        "format", "clients", "req/s", "p50 ms", "p99 ms", "ttfb ms", "ttff ms"
    );
    let _ = writeln!(
        out,
        "  (p99 needs {MIN_P99_SAMPLES} requests: a cell with fewer shows its maximum as \"max N\"; ttff: frame 1)"
    );
    for c in &report.http.cells {
        let _ = writeln!(
            out,
            "HTTP {:>6} {:>7} {:>8.2} {:>9.1} {:>9} {:>9.1} {:>9.1}{}",
            c.format,
            c.clients,
            c.requests_per_s,
            c.latency_ms_p50,
            c.latency_ms_p99.map_or_else(
                || format!("max {:.0}", c.latency_ms_max),
                |p| format!("{p:.1}")
            ),
            c.ttfb_ms_p50,
            c.ttff_ms_p50,
            if c.errors > 0 {
                format!(" ({} errors)", c.errors)
            } else {
                String::new()
            }
        );
    }
    for (f, b) in &report.breakdown {
        let parts: Vec<String> = b
            .components_ms
            .iter()
            .map(|(k, v)| format!("{k} {v:.1}"))
            .collect();
        let _ = writeln!(
            out,
            "breakdown {f} ({:.1} ms): {}; dominant {} ({:.0}%)",
            b.http_total_ms,
            parts.join(", "),
            b.dominant,
            100.0 * b.dominant_share
        );
    }
    if let Some(a) = &report.arkit {
        let _ = writeln!(
            out,
            "arkit: basis build {:.1} ms per new neutral; solve {:.1} us/frame ({:.1} us/frame over a sequence, bounded solve alone {:.1} us/frame); residual mean {:.4} mm, worst {:.4} mm over {} frames",
            a.basis_build_ms,
            a.solve_us_per_frame,
            a.solve_sequence_us_per_frame,
            a.bounded_solve_us_per_frame,
            a.residual_mm_mean,
            a.residual_mm_max,
            a.frames
        );
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_interleaved_roofline_pairs_each_call_with_its_own_matmul() {
        // 1 GFLOP per call: 100, 25 and 40 GFLOP/s against matmuls of 200, 50 and 40
        let calls = [10.0, 40.0, 25.0];
        let matmuls = [200.0, 50.0, 40.0];
        let r = interleaved_roofline(&calls, &matmuls, 2, 1e9, 2e9);
        assert_eq!(r.pairs, 3);
        assert_eq!(r.matmul_gflops, 50.0);
        // the calls' median (25 ms) over the batch's 2 frames
        assert_eq!(r.ms_per_frame, 12.5);
        // pairwise 0.5, 0.5, 1.0 (the medians apart would give 40 / 50 = 0.8)
        assert!((r.fraction_of_matmul - 0.5).abs() < 1e-12);
        assert!((r.dense_fraction_of_matmul - 1.0).abs() < 1e-12);
    }

    #[test]
    fn back_to_back_rounds_warm_every_size_then_time_a_second_call_of_each_per_round() {
        let mut order = Vec::new();
        let times = back_to_back_rounds(4, &[1, 8, 32], |batch| {
            order.push(batch);
            Ok(())
        })
        .unwrap();
        assert_eq!(times.len(), 3);
        assert!(times.iter().all(|t| t.len() == 4));
        assert!(times.iter().flatten().all(|t| t.is_finite() && *t >= 0.0));
        let warmup: Vec<usize> = [1, 8, 32]
            .iter()
            .flat_map(|&b| std::iter::repeat_n(b, WARMUP_CALLS))
            .collect();
        assert_eq!(order[..warmup.len()], warmup[..]);
        let rounds = [1, 1, 8, 8, 32, 32].repeat(4);
        assert_eq!(
            order[warmup.len()..],
            rounds[..],
            "rounds of two calls per size"
        );
        let mut calls = 0;
        let failed = back_to_back_rounds(5, &[1, 8], |_| {
            calls += 1;
            match calls > 2 * WARMUP_CALLS + 3 {
                true => Err(model_err("decode")("broken")),
                false => Ok(()),
            }
        });
        assert!(failed.is_err());
        assert_eq!(calls, 2 * WARMUP_CALLS + 4, "no call after the failed one");
    }

    #[test]
    fn median_and_percentile() {
        assert_eq!(median(&[3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(&[4.0, 1.0, 2.0, 3.0]), 2.5);
        assert!(median(&[]).is_nan());
        let v: Vec<f64> = (1..=100).map(f64::from).collect();
        assert_eq!(percentile(&v, 50.0), 50.0);
        assert_eq!(percentile(&v, 99.0), 99.0);
        assert_eq!(percentile(&[5.0, 1.0], 99.0), 5.0);
        assert_eq!(percentile(&[7.0], 0.0), 7.0);
    }

    #[test]
    fn round_ratios_pair_the_rounds_per_frame_and_spread_over_them() {
        // batch 1: 4, 3, 5, 6 ms a call; batch 8: 16, 24, 20, 16 ms a call (2, 3, 2.5, 2 a frame)
        let ratios =
            per_frame_round_ratios((&[4.0, 3.0, 5.0, 6.0], 1), (&[16.0, 24.0, 20.0, 16.0], 8));
        assert_eq!(
            ratios,
            [2.0, 1.0, 2.0, 3.0],
            "each round against its own batch-8 call"
        );
        let spread = Spread::of(&ratios);
        assert_eq!(
            spread,
            Spread {
                median: 2.0,
                quartile_low: 1.0,
                quartile_high: 2.0,
                rounds: 4
            }
        );
        let none = Spread::of(&per_frame_round_ratios((&[], 1), (&[2.0], 8)));
        assert_eq!(none.rounds, 0);
        assert!(none.median.is_nan() && none.quartile_low.is_nan());
    }

    #[test]
    fn rfc3339_dates() {
        assert_eq!(rfc3339(0), "1970-01-01T00:00:00Z");
        assert_eq!(rfc3339(951_782_400), "2000-02-29T00:00:00Z");
        assert_eq!(rfc3339(1_700_000_000), "2023-11-14T22:13:20Z");
    }

    #[test]
    fn pick_label_prefers_high_smile() {
        let labels = |l: &[&str]| l.iter().map(|s| s.to_string()).collect::<Vec<_>>();
        assert_eq!(
            pick_label(&labels(&["a", "high_smile"])).unwrap(),
            "high_smile"
        );
        assert_eq!(pick_label(&labels(&["a", "b"])).unwrap(), "a");
        assert!(pick_label(&[]).is_err());
    }

    #[test]
    fn side_by_side_runs_each_timed_closure_on_its_own_pool_thread_after_every_warm_up() {
        use std::sync::Mutex;
        let pools = one_thread_pools(2).unwrap();
        let warmed = Mutex::new(Vec::new());
        let timed = Mutex::new(Vec::new());
        let record = |list: &Mutex<Vec<std::thread::ThreadId>>| {
            list.lock().unwrap().push(std::thread::current().id());
        };
        let ms = side_by_side(
            &pools,
            || {
                record(&warmed);
                Ok(())
            },
            || {
                // every warm-up is done before any timed run starts
                assert_eq!(warmed.lock().unwrap().len(), 2);
                std::thread::sleep(Duration::from_millis(20));
                record(&timed);
                Ok(())
            },
        )
        .unwrap();
        let timed = timed.into_inner().unwrap();
        assert_eq!(timed.len(), 2);
        assert_ne!(timed[0], timed[1], "both timed runs on one thread");
        assert!(!timed.contains(&std::thread::current().id()));
        assert_eq!(warmed.into_inner().unwrap().len(), 2);
        // the timed runs are inside the clock, the warm-ups before it
        assert!(ms >= 20.0, "{ms} ms");
    }

    #[test]
    fn side_by_side_reports_a_failing_or_panicking_decode_as_an_error() {
        let pools = one_thread_pools(2).unwrap();
        let fail = || {
            Err(BenchError::Model {
                stage: "test",
                message: "no".into(),
            })
        };
        assert!(side_by_side(&pools, || Ok(()), fail).is_err());
        assert!(side_by_side(&pools, fail, || Ok(())).is_err());
        let panics = || -> Result<(), BenchError> { panic!("decode panicked") };
        assert!(side_by_side(&pools, panics, || Ok(())).is_err());
    }
}
