//! Response types of the small routes (`/v1/model` with its `controls`, `/v1/template`, a batch
//! line) and the schema-only types of the OpenAPI document.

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
    /// The precision the decoder streams its large matrices in (the linear prior's directions,
    /// the landmark MLP's output layer): `f16` (the default: each weight rounded to 11
    /// significant bits, products summed in f32) or `f32` (the stored weights, `fc4dfs serve
    /// --decode-precision f32`).
    pub decode_precision: String,
    /// Response formats of `/v1/generate`.
    pub formats: Vec<String>,
    pub outputs: Vec<String>,
    /// What frames can be delivered as (`rig` of a request): `vertex` always, `arkit` when the
    /// bundle ships an ARKit basis, each with its shape names in weight order.
    pub rigs: Vec<RigInfo>,
    pub limits: ModelLimits,
    /// The controls a request may set beside the label (DESIGN section 10): `timing`,
    /// `asymmetry`, `seed` and a label mix. Absent when the model's landmark generator takes
    /// no controls (such a model refuses them with a 422).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub controls: Option<ModelControls>,
}

/// `GET /v1/model`'s `controls`.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct ModelControls {
    /// Per profile (`return`, `hold`): the training mean of each control (what a request that
    /// sets neither the control nor `seed` gets) and the smallest and largest values seen in
    /// training.
    pub profiles: Vec<ProfileControlStats>,
    /// What a request accepts.
    pub accepted: ControlRanges,
    /// What `seed` does.
    pub seed: String,
}

/// One profile's control statistics over the training sequences.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct ProfileControlStats {
    /// `return` or `hold`.
    pub profile: String,
    pub mean: ControlValues,
    pub min: ControlValues,
    pub max: ControlValues,
}

/// A set of control values, named as a request names them.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, ToSchema)]
pub struct ControlValues {
    pub timing: TimingValues,
    /// > 0 weakens the left (`_L`) side by this fraction, < 0 the right side.
    pub asymmetry: f32,
    /// The apex intensity the generator is conditioned on: the training mean, or drawn with
    /// `seed` (a request does not set it; its own `intensity` multiplies the generated motion).
    pub intensity: f32,
}

/// Timing fractions of a sequence (a mean sums to 1; a minimum or maximum is per fraction).
#[derive(Debug, Clone, Copy, Serialize, Deserialize, ToSchema)]
pub struct TimingValues {
    pub onset: f32,
    pub apex: f32,
    pub offset: f32,
}

/// The accepted ranges of the controls of a request.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct ControlRanges {
    /// `asymmetry`, inclusive.
    pub asymmetry_min: f32,
    pub asymmetry_max: f32,
    /// The request's `intensity` (a multiplier of the generated motion, 1 by default), inclusive.
    pub intensity_min: f32,
    pub intensity_max: f32,
    /// `timing`'s `onset + apex + offset` must be 1 within this tolerance.
    pub timing_sum_tolerance: f32,
    /// The rule on `timing`, in words.
    pub timing: String,
    /// A label mix's weights must sum to 1 within this tolerance.
    pub mix_sum_tolerance: f32,
    /// The rule on a label mix, in words.
    pub mix: String,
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
    /// Which of the item's `variations` this line answers (0-based); only for an item that asked
    /// for variations.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub variation: Option<usize>,
    /// The seed this variation was generated with (the item's `seed`, or 0, plus `variation`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub seed: Option<u64>,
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

/// What `seed` does, as `/v1/model` says it.
pub const SEED_SENTENCE: &str = "Absent, every control a request does not set takes its profile's training mean, so the \
answer is deterministic; present (an unsigned 64-bit integer), the controls not set are drawn from the training \
distribution with that seed, so the same seed gives the same frames and different seeds give varied performances \
of one label. A /v1/batch item with `variations: N` is generated with seeds seed, seed + 1, ..., seed + N - 1 \
(seed 0 when it gives none).";

/// `/v1/model`'s `controls` of a generator's control statistics.
pub fn model_controls(info: &crate::core::ControlsInfo) -> ModelControls {
    use crate::core::validate;
    let values = |c: &crate::core::Controls| ControlValues {
        timing: TimingValues {
            onset: c.timing.onset,
            apex: c.timing.apex,
            offset: c.timing.offset,
        },
        asymmetry: c.asymmetry,
        intensity: c.intensity,
    };
    ModelControls {
        profiles: info
            .profiles
            .iter()
            .map(|p| ProfileControlStats {
                profile: p.profile.clone(),
                mean: values(&p.mean),
                min: values(&p.min),
                max: values(&p.max),
            })
            .collect(),
        accepted: ControlRanges {
            asymmetry_min: validate::ASYMMETRY_RANGE.0,
            asymmetry_max: validate::ASYMMETRY_RANGE.1,
            intensity_min: validate::INTENSITY_RANGE.0,
            intensity_max: validate::INTENSITY_RANGE.1,
            timing_sum_tolerance: crate::data::controls::TIMING_SUM_TOLERANCE,
            timing: "`timing` is {onset, apex, offset}: fractions of the sequence, finite and \
non-negative, onset and apex positive, summing to 1; profile `return` needs a positive offset, profile `hold` \
an offset of 0 (its apex lasts to the end)"
                .into(),
            mix_sum_tolerance: validate::MIX_SUM_TOLERANCE,
            mix: "`label` may be {name: weight, ...}: known labels, each once, with finite \
non-negative weights summing to 1"
                .into(),
        },
        seed: SEED_SENTENCE.into(),
    }
}
