//! Request middleware: the optional API key on `/v1/*` and per-route request metrics.

use super::error::ApiError;
use super::state::AppState;
use axum::extract::{Request, State};
use axum::http::{Method, header};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use sha2::{Digest, Sha256};
use std::time::Instant;
use subtle::ConstantTimeEq;

/// Routes named in metrics; anything else is counted as `other` (bounded label values).
const KNOWN_ROUTES: &[&str] = &[
    "/",
    "/health",
    "/ready",
    "/metrics",
    "/openapi.json",
    "/v1/model",
    "/v1/template",
    "/v1/generate",
    "/v1/batch",
];

/// The `route` label of a request's path: a known route, `/ui/*` for the playground's files,
/// else `other`.
pub fn route_label(path: &str) -> &'static str {
    if path.starts_with("/ui/") {
        return "/ui/*";
    }
    KNOWN_ROUTES
        .iter()
        .find(|r| **r == path)
        .copied()
        .unwrap_or("other")
}

/// Guards `/v1/*` with `Authorization: Bearer <key>` when a key is configured. Keys are compared
/// as SHA-256 digests in constant time, so neither content nor length leaks through timing.
pub async fn require_api_key(
    State(state): State<AppState>,
    request: Request,
    next: Next,
) -> Response {
    let Some(expected) = state.api_key_digest() else {
        return next.run(request).await;
    };
    let path = request.uri().path();
    if path != "/v1" && !path.starts_with("/v1/") {
        return next.run(request).await;
    }
    let presented = request
        .headers()
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.trim().split_once(' '))
        .filter(|(scheme, _)| scheme.eq_ignore_ascii_case("bearer"))
        .map(|(_, token)| Sha256::digest(token.trim().as_bytes()));
    match presented {
        Some(digest) if bool::from(digest.as_slice().ct_eq(expected.as_slice())) => {
            next.run(request).await
        }
        _ => ApiError::unauthorized().into_response(),
    }
}

/// The `method` label of a request: one of the standard methods, else `other`, so a client
/// inventing methods (`curl -X M1`, `-X M2`, ...) cannot create new metric series.
pub fn method_label(method: &Method) -> &'static str {
    match *method {
        Method::GET => "GET",
        Method::HEAD => "HEAD",
        Method::POST => "POST",
        Method::PUT => "PUT",
        Method::DELETE => "DELETE",
        Method::OPTIONS => "OPTIONS",
        Method::PATCH => "PATCH",
        Method::CONNECT => "CONNECT",
        Method::TRACE => "TRACE",
        _ => "other",
    }
}

/// Counts requests by route, method and status, and times them to the response head.
pub async fn track_metrics(
    State(state): State<AppState>,
    request: Request,
    next: Next,
) -> Response {
    let started = Instant::now();
    let path = request.uri().path();
    let route = route_label(path);
    let method = method_label(request.method());
    let response = next.run(request).await;
    state
        .metrics()
        .record_request(route, method, response.status().as_u16(), started.elapsed());
    response
}
