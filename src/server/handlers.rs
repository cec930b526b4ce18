//! Route handlers. Model work is queued on the inference pool; handlers only parse, check, admit
//! and forward the workers' encoded bytes.

use super::error::{ApiError, ErrorResponse};
use super::generation::{Chunk, Document};
use super::request::{
    BatchRequest, Format, GenerateQuery, GenerateRequest, Prepared, RequestFields, RequestLimits,
    VARIATIONS_FIELD, media_type, parse_raw_request, prepare,
};
use super::request_body::{NeutralMode, parse_batch_body, parse_generate_body};
use super::schema::{
    BatchLine, BinaryBody, HealthResponse, JsonAnswer, ModelLimits, ModelResponse, NdjsonLine,
    ReadyResponse, RigInfo, TemplateJson,
};
use super::state::{AppState, InFlight};
use crate::core::{Generator, validate};
use crate::mesh::obj::obj_string;
use axum::Json;
use axum::body::{Body, Bytes};
use axum::extract::rejection::QueryRejection;
use axum::extract::{FromRequest, Query, Request, State};
use axum::http::{HeaderMap, HeaderValue, header};
use axum::response::{IntoResponse, Response};
use futures::StreamExt;
use futures::stream::FuturesUnordered;
use serde::Deserialize;
use std::collections::HashMap;
use std::convert::Infallible;
use std::sync::Arc;
use std::time::{Duration, Instant};
use tokio::sync::mpsc;
use utoipa::IntoParams;

/// Extra time a stream may run past its deadline before the server cuts it (the worker normally
/// ends it first with a timeout error record).
const STREAM_DEADLINE_SLACK: Duration = Duration::from_secs(2);

/// Liveness: 200 while the process runs.
#[utoipa::path(get, path = "/health", tag = "operations",
    responses((status = 200, description = "The process is running", body = HealthResponse)))]
pub async fn health() -> Json<HealthResponse> {
    Json(HealthResponse {
        status: "ok".into(),
    })
}

/// Readiness: 200 once the bundle is loaded and warmed up; 503 while starting or draining.
#[utoipa::path(get, path = "/ready", tag = "operations",
    responses(
        (status = 200, description = "Serving", body = ReadyResponse),
        (status = 503, description = "Loading, warming up or draining", body = ErrorResponse),
    ))]
pub async fn ready(State(state): State<AppState>) -> Result<Json<ReadyResponse>, ApiError> {
    state.generator()?;
    Ok(Json(ReadyResponse {
        status: "ready".into(),
    }))
}

/// Prometheus text exposition.
#[utoipa::path(get, path = "/metrics", tag = "operations",
    responses((status = 200, description = "Prometheus text format 0.0.4: requests by route and status, request duration, \
time to first frame, frames generated, queue depth, in-flight requests, busy workers, decode batch size",
        body = String, content_type = "text/plain")))]
pub async fn metrics(State(state): State<AppState>) -> Response {
    (
        [(header::CONTENT_TYPE, "text/plain; version=0.0.4")],
        state.metrics().render(),
    )
        .into_response()
}

/// The model's public facts and the server's limits.
#[utoipa::path(get, path = "/v1/model", tag = "model",
    responses(
        (status = 200, description = "Labels, counts, units, limits, formats", body = ModelResponse),
        (status = 401, description = "API key missing or wrong", body = ErrorResponse),
        (status = 503, description = "Not ready", body = ErrorResponse),
    ),
    security((), ("bearer" = [])))]
pub async fn model(State(state): State<AppState>) -> Result<Json<ModelResponse>, ApiError> {
    let generator = state.generator()?;
    let info = generator.info();
    let config = state.config();
    let (fps_min, fps_max) = validate::fps_range(info);
    Ok(Json(ModelResponse {
        name: info.name.clone(),
        labels: info.labels.clone(),
        profiles: info.profiles.clone(),
        units: info.units.clone(),
        vertex_count: info.vertex_count,
        landmark_count: info.landmark_count,
        fps_min,
        fps_max,
        max_frames: info.max_frames.min(config.max_frames),
        decode_precision: info.decode_precision.clone(),
        // the curve formats only where the model has the ARKit rig that they need
        formats: Format::ALL
            .iter()
            .filter(|f| !f.is_curves() || generator.rig(crate::core::Rig::Arkit).is_some())
            .map(|f| f.as_str().to_string())
            .collect(),
        outputs: vec!["positions".into(), "displacements".into()],
        rigs: std::iter::once(RigInfo {
            name: "vertex".into(),
            names: Vec::new(),
        })
        .chain(generator.rigs().iter().map(|p| RigInfo {
            name: p.rig().as_str().to_string(),
            names: p.names().iter().map(|n| n.to_string()).collect(),
        }))
        .collect(),
        limits: ModelLimits {
            max_frames: info.max_frames.min(config.max_frames),
            min_frames: validate::MIN_FRAMES,
            intensity_min: validate::INTENSITY_RANGE.0,
            intensity_max: validate::INTENSITY_RANGE.1,
            scale_tolerance: validate::SCALE_TOLERANCE,
            max_centre_offset: validate::MAX_CENTRE_OFFSET,
            neutral_vertices: info.vertex_count,
            response_budget: config.response_budget,
            write_timeout_secs: config.write_timeout.as_secs(),
            max_batch_items: config.max_batch_items,
            max_concurrent: config.max_concurrent,
            queue_depth: config.queue_depth,
            body_limit: config.body_limit,
            request_timeout_secs: config.request_timeout.as_secs(),
        },
        controls: info.controls.as_ref().map(super::schema::model_controls),
    }))
}

/// `?format=` of `/v1/template`.
#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub struct TemplateQuery {
    /// `obj` (default) or `json`.
    pub format: Option<String>,
}

/// The template mesh, as OBJ text (default) or JSON.
#[utoipa::path(get, path = "/v1/template", tag = "model", params(TemplateQuery),
    responses(
        (status = 200, description = "The template mesh", content(
            (String = "model/obj"),
            (TemplateJson = "application/json"),
        )),
        (status = 400, description = "Malformed query", body = ErrorResponse),
        (status = 401, description = "API key missing or wrong", body = ErrorResponse),
        (status = 422, description = "Unknown format", body = ErrorResponse),
        (status = 503, description = "Not ready", body = ErrorResponse),
    ),
    security((), ("bearer" = [])))]
pub async fn template(
    State(state): State<AppState>,
    query: Result<Query<TemplateQuery>, QueryRejection>,
) -> Result<Response, ApiError> {
    let generator = state.generator()?;
    let Query(query) = query?;
    let mesh = generator.template();
    match query.format.as_deref().unwrap_or("obj") {
        "obj" => {
            let text = obj_string(mesh).map_err(|e| {
                ApiError::internal(format!("the template cannot be written as OBJ: {e}"))
            })?;
            Ok(([(header::CONTENT_TYPE, "model/obj")], text).into_response())
        }
        "json" => Ok(Json(TemplateJson {
            units: generator.info().units.clone(),
            vertex_count: mesh.vertices.len(),
            vertices: mesh.vertices.clone(),
            faces: mesh.faces.clone(),
        })
        .into_response()),
        other => Err(ApiError::validation(
            "format",
            format!("unknown template format `{other}`; use obj or json"),
        )),
    }
}

/// Generate one sequence.
///
/// JSON body (`application/json`), or the raw binary form: query parameters and the neutral as raw
/// f32 LE in an `application/octet-stream` body. The response format is the `format` field, else the
/// `Accept` header, else `json` (`fc4d` for the raw form). `ndjson` and `fc4d` stream frames as they are
/// decoded; a failure mid-stream is an error line / error record, and the stream then ends.
#[utoipa::path(post, path = "/v1/generate", tag = "generation",
    params(GenerateQuery),
    request_body(description = "A GenerateRequest, or (raw form) the neutral's V*3 f32 LE values with the fields as query parameters",
        content(
            (GenerateRequest = "application/json"),
            (BinaryBody = "application/octet-stream"),
        )),
    responses(
        (status = 200, description = "The sequence in the chosen format", content(
            (JsonAnswer = "application/json"),
            (NdjsonLine = "application/x-ndjson"),
            (BinaryBody = "application/octet-stream"),
            (BinaryBody = "model/gltf-binary"),
            (String = "text/csv"),
        )),
        (status = 400, description = "Malformed JSON or query string", body = ErrorResponse),
        (status = 401, description = "API key missing or wrong", body = ErrorResponse),
        (status = 413, description = "Body larger than the server's limit", body = ErrorResponse),
        (status = 415, description = "Content-Type is neither application/json nor application/octet-stream", body = ErrorResponse),
        (status = 422, description = "A field is invalid; `field` names it", body = ErrorResponse),
        (status = 429, description = "Queue full or too many concurrent requests", body = ErrorResponse,
            headers(("Retry-After" = u64, description = "Seconds to wait before retrying"))),
        (status = 500, description = "Generation failed (json and glb; streams report it in-band)", body = ErrorResponse),
        (status = 503, description = "Loading, warming up, draining, or timed out", body = ErrorResponse),
    ),
    security((), ("bearer" = [])))]
pub async fn generate(
    State(state): State<AppState>,
    request: Request,
) -> Result<Response, ApiError> {
    let generator = state.generator()?;
    let headers = request.headers().clone();
    let raw = match body_kind(&headers)? {
        BodyKind::Json => false,
        BodyKind::Raw => true,
    };
    let fallback =
        Format::from_accept(&headers).unwrap_or(if raw { Format::Fc4d } else { Format::Json });
    // The raw form's fields are in the query: check them before the body is read at all.
    let query = if raw {
        let Query(query) = Query::<HashMap<String, String>>::try_from_uri(request.uri())?;
        prepare(
            parse_raw_request(&query, &[])?,
            generator.as_ref(),
            state.request_limits(),
            fallback,
        )?;
        Some(query)
    } else {
        None
    };
    // Admitted before the body is read, so bodies in memory are bounded by max_concurrent.
    let in_flight = state.admit()?;
    let deadline = state.deadline();
    let body = read_body(request, &state, deadline).await?;
    let parse = {
        let (generator, limits) = (generator.clone(), state.request_limits());
        move || match query {
            Some(query) => {
                let max_bytes = generator.info().vertex_count.saturating_mul(12);
                if body.len() > max_bytes {
                    return Err(ApiError::validation(
                        "neutral",
                        format!(
                            "the body holds {} bytes; the model's neutral is {max_bytes} (its template's vertices as f32 x, y, z)",
                            body.len()
                        ),
                    ));
                }
                prepare(
                    parse_raw_request(&query, &body)?,
                    generator.as_ref(),
                    limits,
                    fallback,
                )
            }
            None => prepare_json_body(&body, generator.as_ref(), limits, fallback),
        }
    };
    let mut prepared = tokio::task::spawn_blocking(parse)
        .await
        .map_err(parse_panicked)??;
    state.fit_neutral(generator.as_ref(), &mut prepared).await?;
    let receiver = state
        .start_job(generator, &prepared, false, deadline)
        .await?;
    respond(&prepared, receiver, in_flight, deadline).await
}

/// A JSON generate body, read twice without building a tree of it: first the scalar fields only,
/// checked against the model (label, frame count, fps, intensity); then, only for a request
/// that passed, the neutral, capped at the template's vertex count.
fn prepare_json_body(
    body: &[u8],
    generator: &dyn Generator,
    limits: RequestLimits,
    fallback: Format,
) -> Result<Prepared, ApiError> {
    let scalars = parse_generate_body(body, NeutralMode::Skip)?;
    prepare(scalars, generator, limits, fallback)?;
    let mode = NeutralMode::Read {
        max_vertices: generator.info().vertex_count,
    };
    prepare(
        parse_generate_body(body, mode)?,
        generator,
        limits,
        fallback,
    )
}

/// The whole body (within the body limit), by the request's deadline.
async fn read_body(
    request: Request,
    state: &AppState,
    deadline: Instant,
) -> Result<Bytes, ApiError> {
    match tokio::time::timeout_at(deadline.into(), Bytes::from_request(request, state)).await {
        Ok(body) => Ok(body?),
        Err(_) => Err(ApiError::unavailable(
            "the request body did not arrive before the request timed out",
        )),
    }
}

fn parse_panicked(error: tokio::task::JoinError) -> ApiError {
    tracing::error!(%error, "reading a request body panicked; answering 500");
    ApiError::internal("internal error (reading the request panicked); the server carries on")
}

enum BodyKind {
    Json,
    Raw,
}

fn body_kind(headers: &HeaderMap) -> Result<BodyKind, ApiError> {
    let content_type = headers
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .map(media_type);
    match content_type.as_deref() {
        Some("application/json") => Ok(BodyKind::Json),
        Some(t) if t.starts_with("application/") && t.ends_with("+json") => Ok(BodyKind::Json),
        Some("application/octet-stream") => Ok(BodyKind::Raw),
        Some(other) => Err(ApiError::unsupported_media_type(format!(
            "Content-Type `{other}` is not supported; use application/json or application/octet-stream"
        ))),
        None => Err(ApiError::unsupported_media_type(
            "a Content-Type header is required (application/json or application/octet-stream)",
        )),
    }
}

fn require_json(headers: &HeaderMap) -> Result<(), ApiError> {
    match body_kind(headers)? {
        BodyKind::Json => Ok(()),
        BodyKind::Raw => Err(ApiError::unsupported_media_type(
            "this route takes application/json",
        )),
    }
}

async fn respond(
    prepared: &Prepared,
    mut receiver: mpsc::Receiver<Chunk>,
    in_flight: InFlight,
    deadline: Instant,
) -> Result<Response, ApiError> {
    let format = prepared.format;
    let hard_deadline = deadline + STREAM_DEADLINE_SLACK;
    if format.is_streaming() {
        let body = stream_body(receiver, in_flight, hard_deadline);
        return Ok(binary_response(format, body));
    }
    match tokio::time::timeout_at(deadline.into(), receiver.recv()).await {
        Ok(Some(Chunk::Document(document))) => {
            let body = document_body(document, in_flight, hard_deadline);
            Ok(binary_response(format, body))
        }
        Ok(Some(Chunk::Data(bytes))) => Ok(binary_response(format, Body::from(bytes))),
        Ok(Some(Chunk::Failed(error))) => Err(error.into()),
        Ok(None) => Err(ApiError::internal("generation ended without a result")),
        Err(_) => Err(ApiError::unavailable("the request timed out")),
    }
}

/// Bytes of a document handed to hyper at a time: the in-flight slot and the document's budget
/// are held until the last piece is taken, and the deadline is checked between pieces.
const DOCUMENT_PIECE: usize = 64 * 1024;

/// What a document's body holds until it is written or dropped.
struct HeldDocument {
    document: Document,
    offset: usize,
    _in_flight: InFlight,
    metrics: Arc<super::metrics::Metrics>,
}

impl Drop for HeldDocument {
    fn drop(&mut self) {
        self.metrics
            .response_bytes()
            .decrement(self.document.bytes.len() as f64);
    }
}

/// A whole document as a body that releases its admission slot and its response budget only
/// when the client has taken it (or is gone), and aborts the connection past `hard_deadline`.
fn document_body(document: Document, in_flight: InFlight, hard_deadline: Instant) -> Body {
    let metrics = in_flight.metrics().clone();
    metrics
        .response_bytes()
        .increment(document.bytes.len() as f64);
    let held = HeldDocument {
        document,
        offset: 0,
        _in_flight: in_flight,
        metrics,
    };
    let stream = futures::stream::unfold(held, move |mut held| async move {
        let bytes = &held.document.bytes;
        if held.offset >= bytes.len() {
            return None;
        }
        if Instant::now() > hard_deadline {
            tracing::warn!("a document was still being written at its deadline; closing it");
            let error = std::io::Error::new(std::io::ErrorKind::TimedOut, "deadline passed");
            return Some((Err(error), held));
        }
        let end = (held.offset + DOCUMENT_PIECE).min(bytes.len());
        let piece = bytes.slice(held.offset..end);
        held.offset = end;
        Some((Ok(piece), held))
    });
    Body::from_stream(stream)
}

fn binary_response(format: Format, body: Body) -> Response {
    let mut response = Response::new(body);
    let headers = response.headers_mut();
    headers.insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static(format.content_type()),
    );
    if format.is_streaming() {
        headers.insert(header::CACHE_CONTROL, HeaderValue::from_static("no-store"));
        headers.insert("x-accel-buffering", HeaderValue::from_static("no"));
    }
    response
}

/// A body that forwards the worker's chunks as they come; dropping it (client gone) drops the
/// receiver, which stops the worker, and releases the in-flight slot.
fn stream_body(
    receiver: mpsc::Receiver<Chunk>,
    in_flight: InFlight,
    hard_deadline: Instant,
) -> Body {
    let stream = futures::stream::unfold(
        (receiver, in_flight),
        move |(mut receiver, in_flight)| async move {
            match tokio::time::timeout_at(hard_deadline.into(), receiver.recv()).await {
                Ok(Some(Chunk::Data(bytes))) => {
                    Some((Ok::<Bytes, Infallible>(bytes), (receiver, in_flight)))
                }
                Ok(Some(Chunk::Document(document))) => Some((
                    Ok::<Bytes, Infallible>(document.bytes),
                    (receiver, in_flight),
                )),
                Ok(Some(Chunk::Failed(error))) => {
                    tracing::warn!(error = %error, "stream failed");
                    None
                }
                Ok(None) => None,
                Err(_) => {
                    tracing::warn!("stream passed its deadline; closing it");
                    None
                }
            }
        },
    );
    Body::from_stream(stream)
}

/// Many sequences; NDJSON, one line per item in completion order.
///
/// An item with `variations: N` is answered by N lines, variation k generated with seed
/// `seed + k` (`seed` 0 when the item gives none), each line naming its `variation` and `seed`;
/// every variation counts against max_batch_items.
#[utoipa::path(post, path = "/v1/batch", tag = "generation",
    request_body(content = BatchRequest, content_type = "application/json"),
    responses(
        (status = 200, description = "One line per item (per variation of an item with `variations`), in completion order; a bad item fails only itself",
            body = BatchLine, content_type = "application/x-ndjson"),
        (status = 400, description = "Malformed JSON", body = ErrorResponse),
        (status = 401, description = "API key missing or wrong", body = ErrorResponse),
        (status = 413, description = "Body larger than the server's limit", body = ErrorResponse),
        (status = 415, description = "Content-Type is not application/json", body = ErrorResponse),
        (status = 422, description = "`requests` missing, empty or longer than max_batch_items (`field` `requests`), or its items' `variations` asking for more lines than max_batch_items (`field` `variations`)", body = ErrorResponse),
        (status = 429, description = "Queue full or too many concurrent requests", body = ErrorResponse,
            headers(("Retry-After" = u64, description = "Seconds to wait before retrying"))),
        (status = 503, description = "Not ready or draining", body = ErrorResponse),
    ),
    security((), ("bearer" = [])))]
pub async fn batch(State(state): State<AppState>, request: Request) -> Result<Response, ApiError> {
    let generator = state.generator()?;
    require_json(request.headers())?;
    let in_flight = state.admit()?;
    let deadline = state.deadline();
    let body = read_body(request, &state, deadline).await?;
    let parse = {
        let (generator, limits) = (generator.clone(), state.request_limits());
        let max_items = state.config().max_batch_items;
        move || -> Result<Vec<BatchJob>, ApiError> {
            let items = parse_batch_body(&body, max_items, generator.info().vertex_count)?;
            Ok(items
                .into_iter()
                .enumerate()
                .flat_map(|(index, item)| batch_jobs(index, item, generator.as_ref(), limits))
                .collect())
        }
    };
    let jobs = tokio::task::spawn_blocking(parse)
        .await
        .map_err(parse_panicked)??;
    // The first valid job is queued now, so a full queue answers 429 before anything is sent.
    let mut first = None;
    // (An item with a `neutral.mesh` is fitted first, when its turn comes.)
    let ready = |j: &BatchJob| j.prepared.as_ref().is_ok_and(|p| p.retarget.is_none());
    if let Some((position, job)) = jobs.iter().enumerate().find(|(_, j)| ready(j))
        && let Ok(p) = &job.prepared
    {
        let receiver = state
            .start_job(generator.clone(), p, false, deadline)
            .await?;
        first = Some((position, receiver));
    }
    let lines = batch_lines(state, generator, jobs, first, deadline);
    let stream = lines.map(move |line| {
        let _held = &in_flight;
        Ok::<Bytes, Infallible>(line)
    });
    let mut response = Response::new(Body::from_stream(stream));
    response.headers_mut().insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static("application/x-ndjson"),
    );
    Ok(response)
}

/// One answer line's work: the item's position in `requests`, which of its variations it is
/// (if it asked for variations), and the prepared request or its refusal.
struct BatchJob {
    index: usize,
    variation: Option<Variation>,
    prepared: Result<Prepared, ApiError>,
}

/// Variation `number` of an item, generated with `seed`.
#[derive(Debug, Clone, Copy)]
struct Variation {
    number: usize,
    seed: u64,
}

/// The jobs of batch item `index`: one, or one per variation, each with its seed (the item's
/// `seed`, else 0, plus the variation's number). An item refused as a whole answers one line.
fn batch_jobs(
    index: usize,
    item: Result<RequestFields, ApiError>,
    generator: &dyn Generator,
    limits: RequestLimits,
) -> Vec<BatchJob> {
    let refused = |error: ApiError| {
        vec![BatchJob {
            index,
            variation: None,
            prepared: Err(error),
        }]
    };
    let mut fields = match item {
        Ok(fields) => fields,
        Err(error) => return refused(error),
    };
    let Some(count) = fields.variations else {
        return vec![BatchJob {
            index,
            variation: None,
            prepared: prepare_batch_item(fields, generator, limits),
        }];
    };
    if generator.info().controls.is_none() {
        return refused(ApiError::validation(
            VARIATIONS_FIELD,
            "this model's landmark generator takes no controls, so it has no seeded variations",
        ));
    }
    let base = fields.spec.controls.seed.unwrap_or(0);
    let last = count
        .checked_sub(1)
        .and_then(|k| u64::try_from(k).ok())
        .and_then(|k| base.checked_add(k));
    if last.is_none() {
        return refused(ApiError::validation(
            VARIATIONS_FIELD,
            format!("seed {base} + {count} variations passes the largest seed, 2^64 - 1"),
        ));
    }
    // Checked once (with the first seed; no check depends on the seed's value), then copied.
    fields.spec.controls.seed = Some(base);
    let prepared = match prepare_batch_item(fields, generator, limits) {
        Ok(prepared) => prepared,
        Err(error) => return refused(error),
    };
    (0..count)
        .map(|number| {
            // within `last`, checked above
            let seed = base.saturating_add(number as u64);
            let mut p = prepared.clone();
            p.params.controls.seed = Some(seed);
            BatchJob {
                index,
                variation: Some(Variation { number, seed }),
                prepared: Ok(p),
            }
        })
        .collect()
}

fn prepare_batch_item(
    fields: RequestFields,
    generator: &dyn Generator,
    limits: RequestLimits,
) -> Result<Prepared, ApiError> {
    if fields
        .format
        .is_some_and(|f| !matches!(f, Format::Json | Format::Arkit | Format::LivelinkCsv))
    {
        return Err(ApiError::validation(
            "format",
            "batch items answer JSON documents; omit `format` or use `json`, `arkit` or `livelink-csv`",
        ));
    }
    prepare(fields, generator, limits, Format::Json)
}

fn batch_lines(
    state: AppState,
    generator: Arc<dyn Generator>,
    jobs: Vec<BatchJob>,
    mut first: Option<(usize, mpsc::Receiver<Chunk>)>,
    deadline: Instant,
) -> FuturesUnordered<impl std::future::Future<Output = Bytes>> {
    let parallel = Arc::new(tokio::sync::Semaphore::new(state.config().workers.max(1)));
    jobs.into_iter()
        .enumerate()
        .map(|(position, job)| {
            let receiver = first.take_if(|(p, _)| *p == position).map(|(_, r)| r);
            let (state, generator, parallel) = (state.clone(), generator.clone(), parallel.clone());
            async move {
                let BatchJob {
                    index,
                    variation,
                    prepared,
                } = job;
                let result =
                    run_batch_item(&state, generator, prepared, receiver, &parallel, deadline)
                        .await;
                batch_line(index, variation, result)
            }
        })
        .collect()
}

async fn run_batch_item(
    state: &AppState,
    generator: Arc<dyn Generator>,
    item: Result<Prepared, ApiError>,
    receiver: Option<mpsc::Receiver<Chunk>>,
    parallel: &tokio::sync::Semaphore,
    deadline: Instant,
) -> Result<Bytes, ApiError> {
    let mut prepared = item?;
    let _turn = parallel
        .acquire()
        .await
        .map_err(|_| ApiError::internal("batch scheduler closed"))?;
    let mut receiver = match receiver {
        Some(receiver) => receiver,
        None => {
            state.fit_neutral(generator.as_ref(), &mut prepared).await?;
            state
                .start_job(generator, &prepared, true, deadline)
                .await?
        }
    };
    match tokio::time::timeout_at(deadline.into(), receiver.recv()).await {
        Ok(Some(Chunk::Document(document))) if prepared.format == Format::LivelinkCsv => {
            csv_as_json(&document.bytes)
        }
        Ok(Some(Chunk::Data(document))) if prepared.format == Format::LivelinkCsv => {
            csv_as_json(&document)
        }
        Ok(Some(Chunk::Document(document))) => Ok(document.bytes),
        Ok(Some(Chunk::Data(document))) => Ok(document),
        Ok(Some(Chunk::Failed(error))) => Err(error.into()),
        Ok(None) => Err(ApiError::internal("generation ended without a result")),
        Err(_) => Err(ApiError::unavailable("the request timed out")),
    }
}

/// A CSV document as a JSON string, so that it fits a batch line's `result`.
fn csv_as_json(document: &[u8]) -> Result<Bytes, ApiError> {
    let text =
        std::str::from_utf8(document).map_err(|_| ApiError::internal("the CSV is not UTF-8"))?;
    serde_json::to_vec(text)
        .map(Bytes::from)
        .map_err(|e| ApiError::internal(format!("could not encode the CSV: {e}")))
}

fn batch_line(
    index: usize,
    variation: Option<Variation>,
    result: Result<Bytes, ApiError>,
) -> Bytes {
    match result {
        Ok(document) => {
            let which = variation.map_or_else(String::new, |v| {
                format!("\"variation\":{},\"seed\":{},", v.number, v.seed)
            });
            let mut line =
                format!("{{\"index\":{index},{which}\"ok\":true,\"result\":").into_bytes();
            line.extend_from_slice(&document);
            line.extend_from_slice(b"}\n");
            line.into()
        }
        Err(error) => {
            let line = BatchLine {
                index,
                variation: variation.map(|v| v.number),
                seed: variation.map(|v| v.seed),
                ok: false,
                result: None,
                error: Some(error.detail()),
            };
            let mut text = serde_json::to_vec(&line).unwrap_or_default();
            text.push(b'\n');
            text.into()
        }
    }
}

/// The OpenAPI document (identical to `openapi/openapi.json`).
#[utoipa::path(get, path = "/openapi.json", tag = "operations",
    responses((status = 200, description = "This API's OpenAPI 3.1 document", body = Object, content_type = "application/json")))]
pub async fn openapi_json() -> Response {
    (
        [(header::CONTENT_TYPE, "application/json")],
        super::openapi::spec_json(),
    )
        .into_response()
}

/// Any unknown route.
pub async fn not_found() -> ApiError {
    ApiError::not_found("no such route")
}

/// A known route with the wrong method.
pub async fn method_not_allowed() -> ApiError {
    ApiError::method_not_allowed()
}

/// What a panic inside a handler becomes.
pub fn panic_response(_panic: Box<dyn std::any::Any + Send + 'static>) -> Response {
    tracing::error!("a request handler panicked; answering 500");
    ApiError::internal("internal error (the handler panicked); the server carries on")
        .into_response()
}
