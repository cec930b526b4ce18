//! Response types of the small routes and the schema-only types of the OpenAPI document.

use crate::export::arkit::{ArkitDocument, CurveHeader, CurveLine};
use crate::export::json::SequenceDocument;
use crate::export::ndjson::{DoneLine, ErrorLine};
use crate::export::{ErrorDetail, FrameRecord, SequenceHeader};
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct HealthResponse {
    /// Always `ok`.
    pub status: String,
}

#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct ReadyResponse {
    /// Always `ready`.
    pub status: String,
}

/// The server's limits.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct ModelLimits {
    pub max_frames: usize,
    /// Fewest frames of a sequence.
    pub min_frames: usize,
    /// Accepted `intensity`, inclusive.
    pub intensity_min: f32,
    pub intensity_max: f32,
    /// A neutral's bounding-box diagonal must be within 1/this..=this times the template's.
    pub scale_tolerance: f32,
    /// A neutral's centroid must be within this fraction of the template's bounding-box
    /// diagonal from the template's centroid.
    pub max_centre_offset: f32,
    /// A neutral has exactly this many vertices (the template's).
    pub neutral_vertices: usize,
    /// Bytes of finished JSON/GLB documents held for their clients at once.
    pub response_budget: usize,
    /// Seconds a client may take no bytes before its connection is closed.
    pub write_timeout_secs: u64,
    pub max_batch_items: usize,
    /// Generation requests served at once.
    pub max_concurrent: usize,
    /// Jobs that may wait for an inference worker.
    pub queue_depth: usize,
    /// Largest request body, bytes.
    pub body_limit: usize,
    pub request_timeout_secs: u64,
}

/// `GET /v1/model`.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct ModelResponse {
    pub name: String,
    /// Expression labels, in the model's order.
    pub labels: Vec<String>,
    pub profiles: Vec<String>,
    /// The model's length unit.
    pub units: String,
    pub vertex_count: usize,
    pub landmark_count: usize,
    pub fps_min: f32,
    pub fps_max: f32,
    pub max_frames: usize,
    /// Response formats of `/v1/generate`.
    pub formats: Vec<String>,
    pub outputs: Vec<String>,
    /// What frames can be delivered as (`rig` of a request): `vertex` always, `arkit` when the
    /// bundle ships an ARKit basis, each with its shape names in weight order.
    pub rigs: Vec<RigInfo>,
    pub limits: ModelLimits,
}

/// A rig of `GET /v1/model`.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct RigInfo {
    /// `vertex` or `arkit`.
    pub name: String,
    /// The rig's shape names in weight order (the 52 ARKit names, camelCase; empty for `vertex`).
    pub names: Vec<String>,
}

/// `GET /v1/template?format=json`.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct TemplateJson {
    pub units: String,
    pub vertex_count: usize,
    #[schema(value_type = Vec<Vec<f32>>)]
    pub vertices: Vec<[f32; 3]>,
    /// Triangles as 0-based vertex ids.
    #[schema(value_type = Vec<Vec<u32>>)]
    pub faces: Vec<[u32; 3]>,
}

/// One line of a `/v1/batch` answer.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct BatchLine {
    /// The item's position in `requests`.
    pub index: usize,
    pub ok: bool,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub result: Option<SequenceDocument>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub error: Option<ErrorDetail>,
}

/// Binary bytes (FC4D stream, GLB file, raw f32 LE neutral).
#[derive(Debug, Clone, ToSchema)]
#[schema(value_type = String, format = Binary)]
pub struct BinaryBody(pub Vec<u8>);

/// One line of an NDJSON sequence: the header first, then frames, then the done line; an error
/// line ends a failed stream.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
#[serde(untagged)]
pub enum NdjsonLine {
    Header(SequenceHeader),
    Frame(FrameRecord),
    /// The header line of `rig: arkit`.
    CurveHeader(CurveHeader),
    /// A frame line of `rig: arkit`: the frame's 52 weights and its residual.
    CurveFrame(CurveLine),
    Done(DoneLine),
    Error(ErrorLine),
}

/// The JSON answer of `/v1/generate`: the vertex sequence (`json`), or the ARKit curves (`arkit`,
/// or `json` with `rig: arkit`).
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
#[serde(untagged)]
pub enum JsonAnswer {
    Sequence(SequenceDocument),
    Curves(ArkitDocument),
}
