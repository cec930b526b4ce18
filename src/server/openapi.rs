//! The OpenAPI 3.1 document, generated from the handlers' and types' annotations.
//!
//! `openapi/openapi.json` is this document checked in; the test `tests/server_openapi.rs` fails
//! when they differ. Regenerate with `FC4DFS_UPDATE_OPENAPI=1 cargo test --test server_openapi`.

use super::error::ErrorResponse;
use super::handlers;
use super::request::{
    BatchItem, BatchRequest, Format, GenerateRequest, Interpolation, LabelInput, NeutralInput,
    OutputName, Precision, ProfileName, RigName, TimingInput, Units,
};
use super::schema::{
    BatchLine, BinaryBody, ControlRanges, ControlValues, HealthResponse, JsonAnswer, ModelControls,
    ModelLimits, ModelResponse, NdjsonLine, ProfileControlStats, ReadyResponse, RigInfo,
    TemplateJson, TimingValues,
};
use crate::export::arkit::{ArkitDocument, CurveHeader, CurveLine};
use crate::export::json::SequenceDocument;
use crate::export::ndjson::{DoneLine, ErrorLine};
use crate::export::{ErrorDetail, FrameRecord, SequenceHeader};
use std::sync::OnceLock;
use utoipa::openapi::security::{Http, HttpAuthScheme, SecurityScheme};
use utoipa::{Modify, OpenApi};

#[derive(OpenApi)]
#[openapi(
    info(
        title = "fc4dfs",
        description = include_str!("api.md"),
        license(name = "MIT", identifier = "MIT"),
    ),
    paths(
        handlers::health,
        handlers::ready,
        handlers::metrics,
        handlers::openapi_json,
        handlers::model,
        handlers::template,
        handlers::generate,
        handlers::batch,
    ),
    components(schemas(
        ErrorResponse, ErrorDetail, GenerateRequest, NeutralInput, BatchRequest, BatchLine, Format, Units,
        Precision, Interpolation, ProfileName, OutputName, SequenceHeader, FrameRecord, SequenceDocument,
        DoneLine, ErrorLine, NdjsonLine, BinaryBody, HealthResponse, ReadyResponse, ModelResponse, ModelLimits,
        TemplateJson, RigName, RigInfo, JsonAnswer, ArkitDocument, CurveHeader, CurveLine,
        BatchItem, LabelInput, TimingInput, ModelControls, ProfileControlStats, ControlValues,
        TimingValues, ControlRanges,
    )),
    modifiers(&BearerAuth),
    tags(
        (name = "generation", description = "Generate 4D facial expression sequences"),
        (name = "model", description = "The loaded model and its template"),
        (name = "operations", description = "Health, readiness, metrics and this document"),
    ),
)]
pub struct ApiDoc;

/// Declares the `bearer` security scheme the `/v1/*` operations name.
struct BearerAuth;

impl Modify for BearerAuth {
    fn modify(&self, openapi: &mut utoipa::openapi::OpenApi) {
        let components = openapi.components.get_or_insert_with(Default::default);
        components.add_security_scheme(
            "bearer",
            SecurityScheme::Http(Http::new(HttpAuthScheme::Bearer)),
        );
    }
}

/// The document as pretty JSON with a trailing newline: exactly the bytes of `openapi/openapi.json`.
pub fn spec_json() -> &'static str {
    static SPEC: OnceLock<String> = OnceLock::new();
    SPEC.get_or_init(|| {
        let mut text = ApiDoc::openapi().to_pretty_json().unwrap_or_else(|e| {
            format!("{{\"error\":\"cannot render the OpenAPI document: {e}\"}}")
        });
        text.push('\n');
        text
    })
}
