//! One generation job as it runs on an inference worker: the generator's frames are scaled to the
//! response's units, encoded in the response format on the worker (never on the async runtime), and
//! sent through a bounded channel to the HTTP body. A closed channel (client gone) stops the work;
//! so does the deadline: every send waits at most until it, so a client that stops reading cannot
//! hold a worker past it. A finished JSON/GLB document waits for room in the response budget
//! (bytes of documents held for their clients) before it is handed over.
//!
//! Failures are [`JobError`]s, typed by what failed; the server maps them onto its HTTP errors.

use super::metrics::Metrics;
use super::request::{Format, Interpolation, Precision, Prepared, RigHandle};
use crate::core::{
    Frame, GenerateError, GenerateParams, Generator, OutputKind, RigFrame, RigSolver,
};
use crate::export::arkit::{self, CurveHeader};
use crate::export::fc4d::{self, Fc4dHeader};
use crate::export::{ErrorDetail, SequenceHeader, glb, json, ndjson};
use axum::body::Bytes;
use std::ops::ControlFlow;
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::sync::Arc;
use std::time::{Duration, Instant};
use tokio::sync::{OwnedSemaphorePermit, Semaphore, mpsc};

/// Frames buffered between a worker and a slow client before the worker waits.
pub const CHANNEL_FRAMES: usize = 4;

/// Why a job produced no (complete) response.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum JobError {
    /// The generator refused the request or failed.
    #[error(transparent)]
    Generate(#[from] GenerateError),
    /// The response could not be encoded.
    #[error(transparent)]
    Encode(#[from] EncodeError),
    /// The deadline passed (queueing, generating, or waiting for the client or the budget).
    #[error("the request timed out after {:.1} s", .0.as_secs_f32())]
    TimedOut(Duration),
    #[error("the generator panicked; the server carries on")]
    Panicked,
}

/// A response encoder's failure.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("could not encode the response: {0}")]
pub struct EncodeError(pub String);

/// A finished JSON/GLB document and its share of the response budget, released when the
/// document is dropped (its body written or its client gone).
#[derive(Debug)]
pub struct Document {
    pub bytes: Bytes,
    pub budget: Option<OwnedSemaphorePermit>,
}

/// What a worker sends to the HTTP side.
#[derive(Debug)]
pub enum Chunk {
    /// Encoded bytes of a streaming body: header, frames, end or error record.
    Data(Bytes),
    /// A whole-document format's document.
    Document(Document),
    /// A failure of a whole-document format, answered as an HTTP error.
    Failed(JobError),
}

/// Turns frames into response bytes.
pub trait Encoder: Send {
    /// Bytes sent before any frame (a stream header), if any.
    fn begin(&mut self) -> Result<Option<Bytes>, EncodeError>;
    /// A frame's bytes for streaming formats; `None` when frames are kept for the end.
    fn frame(&mut self, frame: Frame) -> Result<Option<Bytes>, EncodeError>;
    /// The closing bytes (end record, done line, or the whole document).
    fn finish(&mut self, frames: usize) -> Result<Bytes, EncodeError>;
    /// The bytes reporting `error` mid-stream; `None` for whole-document formats.
    fn fail(&mut self, error: &ErrorDetail) -> Option<Bytes>;
    /// Whether `finish` returns a whole document (held against the response budget).
    fn is_document(&self) -> bool {
        false
    }
}

/// The encoder of a prepared request's format; `faces` are the template's (GLB only).
pub fn encoder_for(prepared: &Prepared, faces: &[[u32; 3]]) -> Box<dyn Encoder> {
    if let Some(rig) = &prepared.rig {
        return Box::new(CurveEncoder::new(prepared, rig, faces));
    }
    let header = prepared.header.clone();
    match prepared.format {
        Format::Ndjson => Box::new(NdjsonEncoder { header }),
        Format::Fc4d => Box::new(Fc4dEncoder {
            header: Fc4dHeader::new(
                header.vertex_count as u32,
                (header.landmark_count > 0).then_some(header.landmark_count as u32),
                header.frames as u32,
                header.fps,
                prepared.params.output,
                prepared.precision == Precision::F16,
            ),
            frames: 0,
        }),
        Format::Json => Box::new(JsonEncoder {
            header,
            frames: Vec::new(),
        }),
        // without a rig (refused at preparation), curve formats fall back to the JSON document
        Format::Arkit | Format::LivelinkCsv => Box::new(JsonEncoder {
            header,
            frames: Vec::new(),
        }),
        Format::Glb => Box::new(GlbEncoder {
            header,
            neutral: prepared.neutral_out.clone(),
            faces: faces.to_vec(),
            output: prepared.params.output,
            interpolation: match prepared.interpolation {
                Interpolation::Linear => glb::Interpolation::Linear,
                Interpolation::Step => glb::Interpolation::Step,
            },
            frames: Vec::new(),
        }),
    }
}

fn encode_error(e: impl std::fmt::Display) -> EncodeError {
    EncodeError(e.to_string())
}

struct NdjsonEncoder {
    header: SequenceHeader,
}

impl Encoder for NdjsonEncoder {
    fn begin(&mut self) -> Result<Option<Bytes>, EncodeError> {
        ndjson::header_line(&self.header)
            .map(|b| Some(b.into()))
            .map_err(encode_error)
    }
    fn frame(&mut self, frame: Frame) -> Result<Option<Bytes>, EncodeError> {
        ndjson::frame_line(&frame)
            .map(|b| Some(b.into()))
            .map_err(encode_error)
    }
    fn finish(&mut self, frames: usize) -> Result<Bytes, EncodeError> {
        Ok(ndjson::done_line(frames).into())
    }
    fn fail(&mut self, error: &ErrorDetail) -> Option<Bytes> {
        Some(ndjson::error_line(error).into())
    }
}

struct Fc4dEncoder {
    header: Fc4dHeader,
    frames: u32,
}

impl Encoder for Fc4dEncoder {
    fn begin(&mut self) -> Result<Option<Bytes>, EncodeError> {
        Ok(Some(Bytes::copy_from_slice(&self.header.encode())))
    }
    fn frame(&mut self, frame: Frame) -> Result<Option<Bytes>, EncodeError> {
        let mut out = Vec::new();
        fc4d::encode_frame(&self.header, &frame, &mut out).map_err(encode_error)?;
        self.frames += 1;
        Ok(Some(out.into()))
    }
    fn finish(&mut self, _frames: usize) -> Result<Bytes, EncodeError> {
        let mut out = Vec::new();
        fc4d::encode_end(self.frames, &mut out);
        Ok(out.into())
    }
    fn fail(&mut self, error: &ErrorDetail) -> Option<Bytes> {
        let mut out = Vec::new();
        let body = serde_json::json!({ "error": error }).to_string();
        fc4d::encode_error(&body, &mut out);
        fc4d::encode_end(self.frames, &mut out);
        Some(out.into())
    }
}

struct JsonEncoder {
    header: SequenceHeader,
    frames: Vec<Frame>,
}

impl Encoder for JsonEncoder {
    fn begin(&mut self) -> Result<Option<Bytes>, EncodeError> {
        Ok(None)
    }
    fn frame(&mut self, frame: Frame) -> Result<Option<Bytes>, EncodeError> {
        self.frames.push(frame);
        Ok(None)
    }
    fn finish(&mut self, _frames: usize) -> Result<Bytes, EncodeError> {
        // Taken, so the frames are freed as soon as the document exists.
        let frames = std::mem::take(&mut self.frames);
        json::to_vec(&self.header, &frames)
            .map(Bytes::from)
            .map_err(encode_error)
    }
    fn fail(&mut self, _error: &ErrorDetail) -> Option<Bytes> {
        None
    }
    fn is_document(&self) -> bool {
        true
    }
}

struct GlbEncoder {
    header: SequenceHeader,
    neutral: Vec<[f32; 3]>,
    faces: Vec<[u32; 3]>,
    output: OutputKind,
    interpolation: glb::Interpolation,
    frames: Vec<Frame>,
}

impl Encoder for GlbEncoder {
    fn begin(&mut self) -> Result<Option<Bytes>, EncodeError> {
        Ok(None)
    }
    fn frame(&mut self, frame: Frame) -> Result<Option<Bytes>, EncodeError> {
        self.frames.push(frame);
        Ok(None)
    }
    fn finish(&mut self, _frames: usize) -> Result<Bytes, EncodeError> {
        let frames = std::mem::take(&mut self.frames);
        let input = glb::GlbInput {
            name: &self.header.label,
            neutral: &self.neutral,
            faces: &self.faces,
            frames: &frames,
            output: self.output,
            fps: self.header.fps,
            interpolation: self.interpolation,
        };
        glb::write_glb(&input)
            .map(Bytes::from)
            .map_err(encode_error)
    }
    fn fail(&mut self, _error: &ErrorDetail) -> Option<Bytes> {
        None
    }
    fn is_document(&self) -> bool {
        true
    }
}

/// Bytes of finished documents held for their clients, in KiB permits (so one permit count fits
/// the semaphore's `u32` acquisitions for any document size).
pub struct ResponseBudget {
    kib: Arc<Semaphore>,
    total_kib: u32,
}

impl ResponseBudget {
    /// A budget of `bytes` (at least 1 KiB).
    pub fn new(bytes: usize) -> Self {
        let total_kib = u32::try_from(bytes.div_ceil(1024))
            .unwrap_or(u32::MAX)
            .clamp(1, Semaphore::MAX_PERMITS as u32);
        Self {
            kib: Arc::new(Semaphore::new(total_kib as usize)),
            total_kib,
        }
    }

    /// KiB a document of `bytes` takes: all of the budget at most, so any document can be sent
    /// once the others are gone.
    fn share(&self, bytes: usize) -> u32 {
        u32::try_from(bytes.div_ceil(1024))
            .unwrap_or(u32::MAX)
            .clamp(1, self.total_kib)
    }
}

/// The curve formats (`rig: arkit`): each frame's displacement is solved for the rig's weights on
/// the worker as it comes; the rig of the request's neutral is fetched (or built) at `begin`.
struct CurveEncoder {
    provider: RigHandle,
    /// The request's neutral in model units (`None`: the template).
    neutral: Option<Vec<[f32; 3]>>,
    solver: Option<Arc<dyn RigSolver>>,
    /// Model units to response units (frames arrive scaled).
    output_scale: f32,
    format: Format,
    header: CurveHeader,
    neutral_out: Vec<[f32; 3]>,
    faces: Vec<[u32; 3]>,
    interpolation: glb::Interpolation,
    frames: Vec<RigFrame>,
}

impl CurveEncoder {
    fn new(prepared: &Prepared, rig: &RigHandle, faces: &[[u32; 3]]) -> Self {
        let h = &prepared.header;
        Self {
            provider: rig.clone(),
            neutral: prepared.params.neutral.clone(),
            solver: None,
            output_scale: prepared.output_scale,
            format: prepared.format,
            header: CurveHeader {
                rig: rig.0.rig().as_str().to_string(),
                model: h.model.clone(),
                label: h.label.clone(),
                profile: h.profile.clone(),
                fps: h.fps,
                names: rig.0.names().iter().map(|n| n.to_string()).collect(),
            },
            neutral_out: prepared.neutral_out.clone(),
            faces: if prepared.format == Format::Glb {
                faces.to_vec()
            } else {
                Vec::new()
            },
            interpolation: match prepared.interpolation {
                Interpolation::Linear => glb::Interpolation::Linear,
                Interpolation::Step => glb::Interpolation::Step,
            },
            frames: Vec::new(),
        }
    }

    fn solver(&self) -> Result<&Arc<dyn RigSolver>, EncodeError> {
        self.solver
            .as_ref()
            .ok_or_else(|| EncodeError("the rig was not set up".into()))
    }

    fn document(&self) -> Result<Bytes, EncodeError> {
        let names: Vec<&str> = self.header.names.iter().map(String::as_str).collect();
        match self.format {
            Format::LivelinkCsv => arkit::live_link_csv(&names, self.header.fps, &self.frames)
                .map(Bytes::from)
                .map_err(encode_error),
            Format::Glb => {
                let solver = self.solver()?;
                let s = self.output_scale;
                let targets: Vec<Vec<[f32; 3]>> = (0..names.len())
                    .map(|j| {
                        let mut t = solver.shape(j);
                        t.iter_mut().flatten().for_each(|x| *x *= s);
                        t
                    })
                    .collect();
                let weights: Vec<Vec<f32>> =
                    self.frames.iter().map(|f| f.weights.clone()).collect();
                glb::write_rig_glb(&glb::RigGlbInput {
                    name: &self.header.label,
                    neutral: &self.neutral_out,
                    faces: &self.faces,
                    target_names: &names,
                    targets: &targets,
                    weights: &weights,
                    fps: self.header.fps,
                    interpolation: self.interpolation,
                })
                .map(Bytes::from)
                .map_err(encode_error)
            }
            _ => serde_json::to_vec(&arkit::ArkitDocument::new(
                self.header.clone(),
                &self.frames,
            ))
            .map(Bytes::from)
            .map_err(encode_error),
        }
    }
}

impl Encoder for CurveEncoder {
    fn begin(&mut self) -> Result<Option<Bytes>, EncodeError> {
        // a rig that cannot be built (or solved) for an accepted neutral is the server's failure
        self.solver = Some(
            self.provider
                .0
                .solver(self.neutral.as_deref())
                .map_err(encode_error)?,
        );
        if self.format == Format::Ndjson {
            return arkit::header_line(&self.header)
                .map(|b| Some(b.into()))
                .map_err(encode_error);
        }
        Ok(None)
    }

    fn frame(&mut self, frame: Frame) -> Result<Option<Bytes>, EncodeError> {
        let unscale = 1.0 / self.output_scale;
        let displacement: Vec<[f32; 3]> = frame
            .values
            .iter()
            .map(|v| v.map(|x| x * unscale))
            .collect();
        let previous = self.frames.last().map(|f| f.weights.as_slice());
        let solved = self
            .solver()?
            .solve(&displacement, previous)
            .map_err(encode_error)?;
        if self.format == Format::Ndjson {
            let line = arkit::frame_line(frame.index, self.header.fps, &solved);
            self.frames.clear();
            self.frames.push(solved);
            return line.map(|b| Some(b.into())).map_err(encode_error);
        }
        self.frames.push(solved);
        Ok(None)
    }

    fn finish(&mut self, frames: usize) -> Result<Bytes, EncodeError> {
        if self.format == Format::Ndjson {
            return Ok(ndjson::done_line(frames).into());
        }
        self.document()
    }

    fn fail(&mut self, error: &ErrorDetail) -> Option<Bytes> {
        (self.format == Format::Ndjson).then(|| ndjson::error_line(error).into())
    }
}

/// Everything a worker needs to produce one response.
pub struct GenerationJob {
    pub generator: Arc<dyn Generator>,
    /// A neutral of another topology: its fit and mesh; each frame is carried back to it.
    pub retarget: Option<(Arc<crate::fit::Fit>, Arc<crate::mesh::Mesh>)>,
    pub params: GenerateParams,
    pub encoder: Box<dyn Encoder>,
    pub sender: mpsc::Sender<Chunk>,
    pub output_scale: f32,
    pub metrics: Arc<Metrics>,
    pub admitted_at: Instant,
    pub deadline: Instant,
    pub timeout: Duration,
    /// The runtime whose timers bound the worker's waits.
    pub runtime: tokio::runtime::Handle,
    pub budget: Arc<ResponseBudget>,
}

/// Why the frame loop stopped early.
enum Stop {
    ClientGone,
    /// The client had not taken its bytes by the deadline; the job is dropped.
    Abandoned,
    Failed(JobError),
}

impl GenerationJob {
    /// Run on an inference worker thread.
    pub fn run(mut self) {
        if Instant::now() >= self.deadline {
            let error = self.timeout_error();
            return self.report_failure(error);
        }
        match self.encoder.begin() {
            Ok(Some(bytes)) => {
                if let Err(stop) = self.send(Chunk::Data(bytes)) {
                    return self.stopped(stop, 0);
                }
            }
            Ok(None) => {}
            Err(error) => return self.report_failure(error.into()),
        }
        let (outcome, stop, sent) = self.generate_frames();
        match (stop, outcome) {
            (Some(Stop::Failed(error)), _) | (None, Err(error)) => self.report_failure(error),
            (Some(stop), _) => self.stopped(stop, sent),
            (None, Ok(())) => match self.encoder.finish(sent) {
                Ok(bytes) => {
                    if let Err(stop) = self.hand_over(bytes) {
                        self.stopped(stop, sent);
                    }
                }
                Err(error) => self.report_failure(error.into()),
            },
        }
    }

    /// Drive the generator; returns its outcome, why the sink stopped it (if it did), and frames sent.
    fn generate_frames(&mut self) -> (Result<(), JobError>, Option<Stop>, usize) {
        let mut stop = None;
        let mut sent = 0usize;
        let generator = self.generator.clone();
        let params = self.params.clone();
        let metrics = self.metrics.clone();
        let outcome = catch_unwind(AssertUnwindSafe(|| {
            crate::core::observe(metrics, || {
                generator.generate(&params, &mut |frame| match self.accept_frame(frame, sent) {
                    Ok(()) => {
                        sent += 1;
                        ControlFlow::Continue(())
                    }
                    Err(why) => {
                        stop = Some(why);
                        ControlFlow::Break(())
                    }
                })
            })
        }));
        let outcome = match outcome {
            Ok(Ok(_)) => Ok(()),
            Ok(Err(error)) => Err(JobError::from(error)),
            Err(_) => {
                tracing::error!(label = %self.params.label, "the generator panicked");
                Err(JobError::Panicked)
            }
        };
        (outcome, stop, sent)
    }

    fn accept_frame(&mut self, mut frame: Frame, sent: usize) -> Result<(), Stop> {
        // time to first frame is to frame 1, the first the networks make (frame 0 is the neutral)
        if sent == 1 {
            self.metrics.record_first_frame(self.admitted_at.elapsed());
        }
        self.metrics.record_frames(1);
        if Instant::now() >= self.deadline {
            return Err(Stop::Failed(self.timeout_error()));
        }
        if let Some((fit, mesh)) = &self.retarget {
            frame = fit.carry_frame(&mesh.vertices, &frame, self.params.output);
        }
        scale_frame(&mut frame, self.output_scale);
        match self.encoder.frame(frame) {
            Ok(Some(bytes)) => self.send(Chunk::Data(bytes)),
            Ok(None) if self.sender.is_closed() => Err(Stop::ClientGone),
            Ok(None) => Ok(()),
            Err(error) => Err(Stop::Failed(error.into())),
        }
    }

    /// Send the closing bytes; a whole document first takes its share of the response budget.
    fn hand_over(&self, bytes: Bytes) -> Result<(), Stop> {
        if !self.encoder.is_document() {
            return self.send(Chunk::Data(bytes));
        }
        let kib = self.budget.share(bytes.len());
        // Built inside `block_on`: the timer needs the runtime's context.
        let wait = async {
            let budget = self.budget.kib.clone().acquire_many_owned(kib);
            tokio::time::timeout_at(self.deadline.into(), budget).await
        };
        let budget = match self.runtime.block_on(wait) {
            Ok(Ok(permit)) => permit,
            Ok(Err(_closed)) => return Err(Stop::ClientGone),
            Err(_elapsed) => return Err(Stop::Abandoned),
        };
        self.send(Chunk::Document(Document {
            bytes,
            budget: Some(budget),
        }))
    }

    fn stopped(&self, stop: Stop, frames: usize) {
        match stop {
            Stop::ClientGone => {
                tracing::debug!(frames, "client went away; generation stopped")
            }
            Stop::Abandoned => {
                self.metrics.record_abandoned();
                // A document's channel is empty (nothing was sent yet), so its handler learns
                // why; a stream's channel is full and its client is not reading anyway.
                let _ = self.sender.try_send(Chunk::Failed(self.timeout_error()));
                tracing::warn!(
                    frames,
                    timeout_secs = self.timeout.as_secs_f32(),
                    "the client did not take its response by the deadline; job abandoned"
                );
            }
            Stop::Failed(error) => tracing::warn!(error = %error, "generation failed"),
        }
    }

    fn timeout_error(&self) -> JobError {
        JobError::TimedOut(self.timeout)
    }

    fn report_failure(&mut self, error: JobError) {
        tracing::warn!(error = %error, "generation failed");
        let detail = super::error::ApiError::from(error.clone()).detail();
        let chunk = match self.encoder.fail(&detail) {
            Some(bytes) => Chunk::Data(bytes),
            None => Chunk::Failed(error),
        };
        if let Err(stop) = self.send(chunk) {
            self.stopped(stop, 0);
        }
    }

    /// Send, waiting at most until the deadline for room in the channel.
    fn send(&self, chunk: Chunk) -> Result<(), Stop> {
        let sending =
            async { tokio::time::timeout_at(self.deadline.into(), self.sender.send(chunk)).await };
        match self.runtime.block_on(sending) {
            Ok(Ok(())) => Ok(()),
            Ok(Err(_closed)) => Err(Stop::ClientGone),
            Err(_elapsed) => Err(Stop::Abandoned),
        }
    }
}

fn scale_frame(frame: &mut Frame, factor: f32) {
    if factor == 1.0 {
        return;
    }
    for v in frame
        .values
        .iter_mut()
        .chain(frame.landmarks.iter_mut().flatten())
    {
        for x in v.iter_mut() {
            *x *= factor;
        }
    }
}
