//! Route handlers. Model work is queued on the inference pool; handlers only parse, check, admit
//! and forward the workers' encoded bytes.

use super::error::{ApiError, ErrorResponse};
use super::generation::Chunk;
use super::request::{
    BatchRequest, Format, GenerateQuery, GenerateRequest, Prepared, RequestFields, media_type,
    parse_json_request, parse_raw_request, prepare,
};
use super::schema::{
    BatchLine, BinaryBody, HealthResponse, JsonAnswer, ModelLimits, ModelResponse, NdjsonLine,
    ReadyResponse, RigInfo, TemplateJson,
};
use super::state::{AppState, InFlight};
use crate::core::Generator;
use crate::mesh::obj::obj_string;
use axum::Json;
use axum::body::{Body, Bytes};
use axum::extract::rejection::{BytesRejection, QueryRejection};
use axum::extract::{Query, State};
use axum::http::{HeaderMap, HeaderValue, header};
use axum::response::{IntoResponse, Response};
use futures::StreamExt;
use futures::stream::FuturesUnordered;
use serde::Deserialize;
use serde_json::Value;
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
    let (fps_min, fps_max) = crate::core::validate::fps_range(info);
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
            max_batch_items: config.max_batch_items,
            max_concurrent: config.max_concurrent,
            queue_depth: config.queue_depth,
            body_limit: config.body_limit,
            request_timeout_secs: config.request_timeout.as_secs(),
        },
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
    headers: HeaderMap,
    query: Result<Query<HashMap<String, String>>, QueryRejection>,
    body: Result<Bytes, BytesRejection>,
) -> Result<Response, ApiError> {
    let generator = state.generator()?;
    let raw = match body_kind(&headers)? {
        BodyKind::Json => false,
        BodyKind::Raw => true,
    };
    let body = body?;
    let fields = if raw {
        parse_raw_request(&query?.0, &body)?
    } else {
        parse_json_request(&json_value(&body)?)?
    };
    let fallback =
        Format::from_accept(&headers).unwrap_or(if raw { Format::Fc4d } else { Format::Json });
    let prepared = prepare(fields, generator.as_ref(), state.request_limits(), fallback)?;
    let in_flight = state.admit()?;
    let deadline = state.deadline();
    let receiver = state
        .start_job(generator, &prepared, false, deadline)
        .await?;
    respond(&prepared, receiver, in_flight, deadline).await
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

fn json_value(body: &[u8]) -> Result<Value, ApiError> {
    serde_json::from_slice(body).map_err(|e| ApiError::bad_request(format!("malformed JSON: {e}")))
}

async fn respond(
    prepared: &Prepared,
    mut receiver: mpsc::Receiver<Chunk>,
    in_flight: InFlight,
    deadline: Instant,
) -> Result<Response, ApiError> {
    let format = prepared.format;
    if format.is_streaming() {
        let body = stream_body(receiver, in_flight, deadline + STREAM_DEADLINE_SLACK);
        return Ok(binary_response(format, body));
    }
    let chunk = tokio::time::timeout_at(deadline.into(), receiver.recv()).await;
    drop(in_flight);
    match chunk {
        Ok(Some(Chunk::Data(bytes))) => Ok(binary_response(format, Body::from(bytes))),
        Ok(Some(Chunk::Failed(error))) => Err(error),
        Ok(None) => Err(ApiError::internal("generation ended without a result")),
        Err(_) => Err(ApiError::unavailable("the request timed out")),
    }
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
                Ok(Some(Chunk::Failed(error))) => {
                    tracing::warn!(error = %error.message, "stream failed");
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
#[utoipa::path(post, path = "/v1/batch", tag = "generation",
    request_body(content = BatchRequest, content_type = "application/json"),
    responses(
        (status = 200, description = "One line per item, in completion order; a bad item fails only itself",
            body = BatchLine, content_type = "application/x-ndjson"),
        (status = 400, description = "Malformed JSON", body = ErrorResponse),
        (status = 401, description = "API key missing or wrong", body = ErrorResponse),
        (status = 413, description = "Body larger than the server's limit", body = ErrorResponse),
        (status = 415, description = "Content-Type is not application/json", body = ErrorResponse),
        (status = 422, description = "`requests` missing, empty or longer than max_batch_items", body = ErrorResponse),
        (status = 429, description = "Queue full or too many concurrent requests", body = ErrorResponse,
            headers(("Retry-After" = u64, description = "Seconds to wait before retrying"))),
        (status = 503, description = "Not ready or draining", body = ErrorResponse),
    ),
    security((), ("bearer" = [])))]
pub async fn batch(
    State(state): State<AppState>,
    headers: HeaderMap,
    body: Result<Bytes, BytesRejection>,
) -> Result<Response, ApiError> {
    let generator = state.generator()?;
    require_json(&headers)?;
    let value = json_value(&body?)?;
    let items = batch_items(&value, state.config().max_batch_items)?;
    let prepared: Vec<Result<Prepared, ApiError>> = items
        .iter()
        .map(|item| prepare_batch_item(item, generator.as_ref(), &state))
        .collect();
    let in_flight = state.admit()?;
    let deadline = state.deadline();
    // The first valid item is queued now, so a full queue answers 429 before anything is sent.
    let mut first = None;
    if let Some((index, Ok(p))) = prepared.iter().enumerate().find(|(_, p)| p.is_ok()) {
        let receiver = state
            .start_job(generator.clone(), p, false, deadline)
            .await?;
        first = Some((index, receiver));
    }
    let lines = batch_lines(state, generator, prepared, first, deadline);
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

fn batch_items(value: &Value, max_items: usize) -> Result<&Vec<Value>, ApiError> {
    let object = value.as_object().ok_or_else(|| {
        ApiError::validation("requests", "the body must be {\"requests\": [...]}")
    })?;
    if let Some(unknown) = object.keys().find(|k| *k != "requests") {
        return Err(ApiError::validation(
            unknown.clone(),
            format!("unknown field `{unknown}`"),
        ));
    }
    let items = object
        .get("requests")
        .and_then(Value::as_array)
        .ok_or_else(|| {
            ApiError::validation(
                "requests",
                "`requests` must be an array of generate requests",
            )
        })?;
    if items.is_empty() || items.len() > max_items {
        return Err(ApiError::validation(
            "requests",
            format!(
                "a batch holds 1..={max_items} requests, got {}",
                items.len()
            ),
        ));
    }
    Ok(items)
}

fn prepare_batch_item(
    item: &Value,
    generator: &dyn Generator,
    state: &AppState,
) -> Result<Prepared, ApiError> {
    let fields: RequestFields = parse_json_request(item)?;
    if fields
        .format
        .is_some_and(|f| !matches!(f, Format::Json | Format::Arkit | Format::LivelinkCsv))
    {
        return Err(ApiError::validation(
            "format",
            "batch items answer JSON documents; omit `format` or use `json`, `arkit` or `livelink-csv`",
        ));
    }
    prepare(fields, generator, state.request_limits(), Format::Json)
}

fn batch_lines(
    state: AppState,
    generator: Arc<dyn Generator>,
    prepared: Vec<Result<Prepared, ApiError>>,
    mut first: Option<(usize, mpsc::Receiver<Chunk>)>,
    deadline: Instant,
) -> FuturesUnordered<impl std::future::Future<Output = Bytes>> {
    let parallel = Arc::new(tokio::sync::Semaphore::new(state.config().workers.max(1)));
    prepared
        .into_iter()
        .enumerate()
        .map(|(index, item)| {
            let receiver = first.take_if(|(i, _)| *i == index).map(|(_, r)| r);
            let (state, generator, parallel) = (state.clone(), generator.clone(), parallel.clone());
            async move {
                let result =
                    run_batch_item(&state, generator, item, receiver, &parallel, deadline).await;
                batch_line(index, result)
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
    let prepared = item?;
    let _turn = parallel
        .acquire()
        .await
        .map_err(|_| ApiError::internal("batch scheduler closed"))?;
    let mut receiver = match receiver {
        Some(receiver) => receiver,
        None => {
            state
                .start_job(generator, &prepared, true, deadline)
                .await?
        }
    };
    match tokio::time::timeout_at(deadline.into(), receiver.recv()).await {
        Ok(Some(Chunk::Data(document))) if prepared.format == Format::LivelinkCsv => {
            csv_as_json(&document)
        }
        Ok(Some(Chunk::Data(document))) => Ok(document),
        Ok(Some(Chunk::Failed(error))) => Err(error),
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

fn batch_line(index: usize, result: Result<Bytes, ApiError>) -> Bytes {
    match result {
        Ok(document) => {
            let mut line = format!("{{\"index\":{index},\"ok\":true,\"result\":").into_bytes();
            line.extend_from_slice(&document);
            line.extend_from_slice(b"}\n");
            line.into()
        }
        Err(error) => {
            let line = BatchLine {
                index,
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
