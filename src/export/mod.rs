//! Sequence exporters: NDJSON lines, the FC4D binary stream, one JSON document, GLB with morph-target
//! animation, and a folder of OBJ files. Shared by the server and the offline `generate` command.
//! Also the networks themselves as ONNX graphs ([`onnx`], `fc4dfs export onnx`).

pub mod arkit;
pub mod fc4d;
pub mod glb;
pub mod json;
pub mod ndjson;
pub mod obj_dir;
pub mod onnx;

use crate::core::{Frame, OutputKind};
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

/// What an exported sequence is: the NDJSON header line and the JSON document's `header`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct SequenceHeader {
    /// Name of the model (bundle) that generated the sequence.
    pub model: String,
    /// Expression label, or a label mix as `happy=0.6,surprise=0.4`.
    pub label: String,
    /// Motion profile: `return` or `hold`.
    pub profile: String,
    /// Number of frames in the sequence.
    pub frames: usize,
    /// Frames per second; frame `i` is at time `i / fps`.
    pub fps: f32,
    /// Vertices per frame.
    pub vertex_count: usize,
    /// Landmarks per frame (0 when landmarks are not included).
    pub landmark_count: usize,
    /// What `values` hold: `positions` or `displacements` (from the neutral).
    pub output: String,
    /// Length unit of every coordinate: `cm`, `mm` or `m`.
    pub units: String,
}

/// The name of an [`OutputKind`] as it appears in headers.
pub fn output_kind_name(kind: OutputKind) -> &'static str {
    match kind {
        OutputKind::Positions => "positions",
        OutputKind::Displacements => "displacements",
    }
}

/// One frame as JSON: an NDJSON frame line and an entry of the JSON document's `frames`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct FrameRecord {
    /// Frame index, from 0 (the neutral itself).
    pub frame: usize,
    /// Time of the frame in seconds (`frame / fps`).
    pub time: f32,
    /// Per-vertex `[x, y, z]` positions or displacements, in template vertex order.
    #[schema(value_type = Vec<Vec<f32>>)]
    pub values: Vec<[f32; 3]>,
    /// The frame's landmark positions, when asked for.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(value_type = Option<Vec<Vec<f32>>>)]
    pub landmarks: Option<Vec<[f32; 3]>>,
}

impl FrameRecord {
    /// The JSON form of a frame (copies the frame's data).
    pub fn from_frame(frame: &Frame) -> Self {
        Self {
            frame: frame.index,
            time: frame.time,
            values: frame.values.clone(),
            landmarks: frame.landmarks.clone(),
        }
    }

    /// Back to a pipeline frame.
    pub fn into_frame(self) -> Frame {
        Frame {
            index: self.frame,
            time: self.time,
            values: self.values,
            landmarks: self.landmarks,
        }
    }
}

/// The body of every error: `{"error": {"type", "message", "field"}}`'s inner object.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
pub struct ErrorDetail {
    /// One of `bad_request`, `validation`, `unauthorized`, `not_found`, `payload_too_large`,
    /// `unsupported_media_type`, `overloaded`, `unavailable`, `internal`.
    #[serde(rename = "type")]
    pub kind: String,
    /// A human-readable explanation.
    pub message: String,
    /// The request field at fault, for validation errors.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub field: Option<String>,
}

/// A whole sequence read back from an export (used by tests and tools that consume outputs).
#[derive(Debug, Clone, PartialEq)]
pub struct Sequence {
    pub header: SequenceHeader,
    pub frames: Vec<Frame>,
}

/// Why an export could not be written or read back.
#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    #[error("i/o error: {0}")]
    Io(#[from] std::io::Error),
    #[error("JSON error: {0}")]
    Json(#[from] serde_json::Error),
    #[error("invalid sequence: {0}")]
    Invalid(String),
    #[error("malformed input: {0}")]
    Malformed(String),
}
