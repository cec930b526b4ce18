//! Generate requests: the JSON body and the raw binary form's query string, parsed field by field
//! (so a 422 names its field), converted to the model's units, then checked by the generation
//! core's one validation ([`crate::core::resolve`]) into [`GenerateParams`].

use super::error::ApiError;
use super::fitting::{FitRequest, MeshInput, parse_mesh_input, read_fit_request};
use crate::core::{
    ControlParams, GenerateParams, Generator, OutputKind, Profile, RequestSpec, Rig, RigProvider,
    Timing,
};
use crate::export::{SequenceHeader, output_kind_name};
use crate::fit::{InputLimits, Landmarks};
use axum::http::{HeaderMap, header};
use base64::Engine as _;
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use serde_json::{Map, Value};
use std::collections::HashMap;
use utoipa::{IntoParams, ToSchema};

/// Response format of `/v1/generate`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema, Default)]
#[serde(rename_all = "lowercase")]
pub enum Format {
    /// One JSON document (`application/json`).
    #[default]
    Json,
    /// A header line, one line per frame as it is decoded, a done line (`application/x-ndjson`).
    Ndjson,
    /// The FC4D binary stream (`application/octet-stream`).
    Fc4d,
    /// Binary glTF with morph-target animation (`model/gltf-binary`); with `rig: arkit`, the
    /// neutral's 52 ARKit morph targets and their weight curves.
    Glb,
    /// ARKit-52 blendshape curves, one JSON document (`application/json`; implies `rig: arkit`).
    Arkit,
    /// Live Link Face's CSV of the ARKit curves (`text/csv`; implies `rig: arkit`).
    #[serde(rename = "livelink-csv")]
    LivelinkCsv,
}

impl Format {
    pub const ALL: [Format; 6] = [
        Format::Json,
        Format::Ndjson,
        Format::Fc4d,
        Format::Glb,
        Format::Arkit,
        Format::LivelinkCsv,
    ];

    pub fn as_str(self) -> &'static str {
        match self {
            Format::Json => "json",
            Format::Ndjson => "ndjson",
            Format::Fc4d => "fc4d",
            Format::Glb => "glb",
            Format::Arkit => "arkit",
            Format::LivelinkCsv => "livelink-csv",
        }
    }

    /// Formats that only carry rig curves (no vertex data).
    pub fn is_curves(self) -> bool {
        matches!(self, Format::Arkit | Format::LivelinkCsv)
    }

    pub fn content_type(self) -> &'static str {
        match self {
            Format::Json => "application/json",
            Format::Ndjson => "application/x-ndjson",
            Format::Fc4d => "application/octet-stream",
            Format::Glb => "model/gltf-binary",
            Format::Arkit => "application/json",
            Format::LivelinkCsv => "text/csv",
        }
    }

    /// Formats whose frames are sent as they are produced.
    pub fn is_streaming(self) -> bool {
        matches!(self, Format::Ndjson | Format::Fc4d)
    }

    /// The first media type of an `Accept` header that names a format.
    pub fn from_accept(headers: &HeaderMap) -> Option<Format> {
        let accept = headers.get(header::ACCEPT)?.to_str().ok()?;
        accept
            .split(',')
            .find_map(|part| match media_type(part).as_str() {
                "application/x-ndjson" | "application/ndjson" => Some(Format::Ndjson),
                "application/octet-stream" | "application/vnd.fc4d" => Some(Format::Fc4d),
                "model/gltf-binary" => Some(Format::Glb),
                "text/csv" => Some(Format::LivelinkCsv),
                "application/json" => Some(Format::Json),
                _ => None,
            })
    }
}

/// The bare, lower-cased media type of a header value (parameters dropped).
pub fn media_type(value: &str) -> String {
    value
        .split(';')
        .next()
        .unwrap_or("")
        .trim()
        .to_ascii_lowercase()
}

/// Length units of a request's neutral and of the response's coordinates.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum Units {
    Cm,
    Mm,
    M,
}

impl Units {
    pub fn parse(s: &str) -> Option<Units> {
        match s {
            "cm" => Some(Units::Cm),
            "mm" => Some(Units::Mm),
            "m" => Some(Units::M),
            _ => None,
        }
    }

    pub fn as_str(self) -> &'static str {
        match self {
            Units::Cm => "cm",
            Units::Mm => "mm",
            Units::M => "m",
        }
    }

    /// Millimetres per unit (exact in f32, so conversion factors are as exact as they can be).
    fn millimetres(self) -> f32 {
        match self {
            Units::Cm => 10.0,
            Units::Mm => 1.0,
            Units::M => 1000.0,
        }
    }
}

/// What the frames are delivered as.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum RigName {
    /// Per-frame vertex data (default).
    Vertex,
    /// ARKit's 52 blendshape weights per frame (`json`, `ndjson`, `glb`; `arkit` and
    /// `livelink-csv` imply it).
    Arkit,
}

/// FC4D value precision.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema, Default)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    #[default]
    F32,
    F16,
}

/// GLB animation interpolation between frames.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema, Default)]
#[serde(rename_all = "lowercase")]
pub enum Interpolation {
    #[default]
    Linear,
    Step,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum ProfileName {
    /// neutral -> apex -> neutral.
    Return,
    /// neutral -> apex.
    Hold,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum OutputName {
    /// Vertex positions.
    Positions,
    /// Per-vertex displacements from the neutral.
    Displacements,
}

/// The neutral face: one of three forms. Omitted means the template.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
#[serde(untagged)]
pub enum NeutralInput {
    /// Vertex positions in template vertex order.
    Vertices {
        #[schema(value_type = Vec<Vec<f32>>)]
        vertices: Vec<[f32; 3]>,
    },
    /// OBJ text; its `v` lines, in template vertex order.
    Obj { obj: String },
    /// Base64 of little-endian f32, V*3 values.
    VerticesB64 { vertices_b64: String },
    /// A face mesh of any topology, units and frame, fitted first (`docs/fitting.md`); the
    /// answer is in its vertices, frame and units.
    Mesh { mesh: MeshForm },
}

/// `neutral.mesh`: exactly one of three forms.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
#[serde(untagged)]
pub enum MeshForm {
    /// OBJ text (`v` and `f` lines; polygons are triangulated).
    Obj { obj: String },
    /// Base64 of a PLY file (ASCII or binary).
    PlyB64 { ply_b64: String },
    /// Base64 of a GLB file: its first mesh's first primitive (triangles, embedded buffer).
    GlbB64 { glb_b64: String },
}

/// `landmarks` of a `neutral.mesh`: 68 points in iBUG-68 order, in the mesh's frame, or 68
/// vertex ids into the mesh.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
#[serde(untagged)]
pub enum LandmarkInput {
    /// `[[x, y, z], ...]`.
    Points(Vec<Vec<f32>>),
    /// `[i, ...]`.
    VertexIds(Vec<u32>),
}

/// A request for one sequence.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
#[schema(example = json!({"label": {"happy": 0.6, "surprise": 0.4}, "timing": {"onset": 0.3, "apex": 0.4, "offset": 0.3}, "asymmetry": 0.2, "seed": 7, "profile": "return", "frames": 30, "fps": 30, "units": "cm", "intensity": 1.0, "output": "positions", "include_landmarks": false, "format": "ndjson"}))]
pub struct GenerateRequest {
    /// Expression label (see `/v1/model`), or a mix of labels with weights summing to 1, such
    /// as `{"happy": 0.6, "surprise": 0.4}`.
    pub label: LabelInput,
    /// When the apex comes: fractions of the sequence summing to 1 (`offset` 0 for `hold`).
    /// Absent: the training mean, or a seeded draw when `seed` is given.
    pub timing: Option<TimingInput>,
    /// -1..1: > 0 weakens the left side (`_L` shapes) by this fraction, < 0 the right side.
    pub asymmetry: Option<f32>,
    /// Seeded variety: the controls not given are drawn from the training distribution with
    /// this seed; the same seed gives the same frames. Absent: the mean controls.
    pub seed: Option<u64>,
    /// Motion profile; `return` by default.
    pub profile: Option<ProfileName>,
    /// Number of frames, 2..=max_frames. Give `frames` or `duration`.
    pub frames: Option<usize>,
    /// Length in seconds; frames = round(duration * fps) + 1 (frame i is at i / fps).
    pub duration: Option<f32>,
    /// Frames per second, 1..=240 within the model's range; 30 by default.
    pub fps: Option<f32>,
    pub neutral: Option<NeutralInput>,
    /// Landmarks of a `neutral.mesh` (optional; they make the fit robust to pose).
    pub landmarks: Option<LandmarkInput>,
    /// Units of the neutral and of the response; the model's units by default.
    pub units: Option<Units>,
    /// Expression intensity, 0..=2; 1 by default.
    pub intensity: Option<f32>,
    /// `positions` (default) or `displacements` from the neutral.
    pub output: Option<OutputName>,
    /// Add the 68 landmark positions to each frame.
    pub include_landmarks: Option<bool>,
    /// Response format; otherwise the `Accept` header decides, else `json`.
    pub format: Option<Format>,
    /// FC4D value precision (`f32` default, `f16` halves the stream).
    pub precision: Option<Precision>,
    /// GLB animation interpolation (`linear` default, or `step`).
    pub interpolation: Option<Interpolation>,
    /// `vertex` (default) or `arkit`: ARKit-52 curves instead of vertices (see `/v1/model`'s
    /// `rigs`); `json` then answers the `arkit` document, `ndjson` one line of 52 weights per
    /// frame, `glb` the neutral with 52 named morph targets.
    pub rig: Option<RigName>,
}

/// A label by name, or a mix of labels by weight.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
#[serde(untagged)]
pub enum LabelInput {
    Name(String),
    /// Label name -> weight; the weights sum to 1.
    Mix(std::collections::BTreeMap<String, f32>),
}

/// `timing` of a request: fractions of the sequence, summing to 1.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct TimingInput {
    /// From frame 0 to the end of the rise.
    pub onset: f32,
    /// The hold at full expression.
    pub apex: f32,
    /// The fall and the rest after it (0 for `hold`).
    pub offset: f32,
}

/// Query parameters of the raw binary form (`Content-Type: application/octet-stream`, body = the
/// neutral as raw f32 LE, V*3 values, or empty for the template). Same meaning as the JSON fields.
#[derive(Debug, Clone, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub struct GenerateQuery {
    /// One label by name (a mix needs the JSON body).
    pub label: Option<String>,
    /// `onset,apex,offset`, e.g. `0.3,0.4,0.3`.
    pub timing: Option<String>,
    pub asymmetry: Option<f32>,
    pub seed: Option<u64>,
    pub profile: Option<ProfileName>,
    pub frames: Option<usize>,
    pub duration: Option<f32>,
    pub fps: Option<f32>,
    pub units: Option<Units>,
    pub intensity: Option<f32>,
    pub output: Option<OutputName>,
    pub include_landmarks: Option<bool>,
    pub format: Option<Format>,
    pub precision: Option<Precision>,
    pub interpolation: Option<Interpolation>,
    pub rig: Option<RigName>,
}

/// `POST /v1/batch` body.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
#[schema(example = json!({"requests": [
    {"label": "happy", "frames": 30, "seed": 100, "variations": 4},
    {"label": {"happy": 0.5, "sad": 0.5}, "frames": 30, "timing": {"onset": 0.2, "apex": 0.5, "offset": 0.3}},
]}))]
pub struct BatchRequest {
    /// The items; each is answered by one NDJSON line (one per variation for an item with
    /// `variations`), in completion order. Items answer JSON documents (`json` or `arkit`;
    /// `livelink-csv` answers the CSV text as a JSON string). A batch answers at most
    /// `max_batch_items` lines (`/v1/model`'s limits): each variation counts as one item.
    pub requests: Vec<BatchItem>,
}

/// One `/v1/batch` item: a GenerateRequest, optionally asking for seeded variations of itself.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct BatchItem {
    #[serde(flatten)]
    pub request: GenerateRequest,
    /// Answer this many seeded variations of the request (1..=max_batch_items, for a model
    /// whose `/v1/model` has `controls`): variation k (0-based) is generated with seed
    /// `seed + k` (`seed` 0 when the item gives none), and its line says `variation` k and its
    /// `seed`. Absent: the request once, as given.
    #[schema(minimum = 1)]
    pub variations: Option<usize>,
}

/// A request's fields after parsing, before checks against the model: the generation core's
/// [`RequestSpec`] (its neutral still in the request's units) and the server's own fields.
#[derive(Debug, Clone, Default)]
pub struct RequestFields {
    pub spec: RequestSpec,
    /// `neutral.mesh`: a neutral of any topology, fitted before generation.
    pub mesh: Option<MeshInput>,
    /// `landmarks` of that mesh.
    pub landmarks: Option<Landmarks>,
    /// The first, scalars-only pass of a streamed body skipped a `neutral` that was there.
    pub neutral_skipped: bool,
    pub units: Option<Units>,
    pub format: Option<Format>,
    pub precision: Option<Precision>,
    pub interpolation: Option<Interpolation>,
    pub rig: Option<RigName>,
    /// `variations` of a `/v1/batch` item: that many seeded variations of the request (never set
    /// for `/v1/generate`, which refuses the field).
    pub variations: Option<usize>,
}

/// The one batch-only field of a request.
pub const VARIATIONS_FIELD: &str = "variations";

/// The refusal of a field no generate request has (`variations` is told where it belongs).
fn unknown_field(key: &str, what: &str) -> ApiError {
    let message = if key == VARIATIONS_FIELD {
        "`variations` belongs to a `/v1/batch` item; `/v1/generate` answers one sequence (set `seed` for one variation)".to_string()
    } else {
        format!("unknown {what} `{key}`")
    };
    ApiError::validation(key, message)
}

const SCALAR_FIELDS: &[&str] = &[
    "label",
    "timing",
    "asymmetry",
    "seed",
    "profile",
    "frames",
    "duration",
    "fps",
    "units",
    "intensity",
    "output",
    "include_landmarks",
    "format",
    "precision",
    "interpolation",
    "rig",
    "landmarks",
];

/// Parse a JSON request body's value.
pub fn parse_json_request(value: &Value) -> Result<RequestFields, ApiError> {
    let object = value
        .as_object()
        .ok_or_else(|| ApiError::validation("request", "the request must be a JSON object"))?;
    if let Some(unknown) = object
        .keys()
        .find(|k| *k != "neutral" && !SCALAR_FIELDS.contains(&k.as_str()))
    {
        return Err(unknown_field(unknown, "field"));
    }
    let mut fields = parse_scalars(object)?;
    match object.get("neutral") {
        None | Some(Value::Null) => {}
        Some(neutral) => match neutral.as_object().and_then(|o| o.get("mesh")) {
            Some(mesh) if neutral.as_object().is_some_and(|o| o.len() == 1) => {
                fields.mesh = Some(parse_mesh_input(mesh)?);
            }
            _ => fields.spec.neutral = Some(parse_neutral(neutral)?),
        },
    }
    Ok(fields)
}

/// The scalar fields of a request object whose `neutral` was taken out (the streaming reader of
/// [`super::request_body`]): unknown keys and field types are refused as [`parse_json_request`]
/// refuses them.
pub(crate) fn parse_fields_object(object: &Map<String, Value>) -> Result<RequestFields, ApiError> {
    if let Some(unknown) = object.keys().find(|k| !SCALAR_FIELDS.contains(&k.as_str())) {
        return Err(unknown_field(unknown, "field"));
    }
    parse_scalars(object)
}

/// Parse the raw binary form: the query string's fields and the body's f32 LE vertices.
pub fn parse_raw_request(
    query: &HashMap<String, String>,
    body: &[u8],
) -> Result<RequestFields, ApiError> {
    let mut object = Map::new();
    for (key, text) in query {
        if !SCALAR_FIELDS.contains(&key.as_str()) {
            return Err(unknown_field(key, "query parameter"));
        }
        object.insert(key.clone(), query_value(key, text)?);
    }
    let mut fields = parse_scalars(&object)?;
    if !body.is_empty() {
        fields.spec.neutral = Some(f32_triples(body, "neutral")?);
    }
    Ok(fields)
}

fn query_value(key: &str, text: &str) -> Result<Value, ApiError> {
    let bad = || {
        ApiError::validation(
            key,
            format!("query parameter `{key}` has a malformed value `{text}`"),
        )
    };
    Ok(match key {
        "frames" | "seed" => Value::from(text.parse::<u64>().map_err(|_| bad())?),
        "timing" => timing_query(text).ok_or_else(|| {
            ApiError::validation(
                key,
                format!("query parameter `timing` must be `onset,apex,offset`, got `{text}`"),
            )
        })?,
        "fps" | "duration" | "intensity" | "asymmetry" => {
            // `NaN` and `inf` parse as f64, but a JSON value cannot hold them (serde_json turns
            // them into null, which would read as "not given" and take the default).
            let number = text.parse::<f64>().map_err(|_| bad())?;
            if !number.is_finite() {
                return Err(ApiError::validation(
                    key,
                    format!("query parameter `{key}` must be a finite number, got `{text}`"),
                ));
            }
            Value::from(number)
        }
        "include_landmarks" => Value::from(text.parse::<bool>().map_err(|_| bad())?),
        _ => Value::from(text),
    })
}

/// `onset,apex,offset` as a `timing` object.
fn timing_query(text: &str) -> Option<Value> {
    let parts: Vec<f64> = text
        .split(',')
        .map(|p| p.trim().parse::<f64>().ok().filter(|x| x.is_finite()))
        .collect::<Option<_>>()?;
    match parts.as_slice() {
        [onset, apex, offset] => {
            Some(serde_json::json!({"onset": onset, "apex": apex, "offset": offset}))
        }
        _ => None,
    }
}

/// `label` as a name, or as a mix: the label to report (the heaviest of a mix) and the mix.
fn parse_label(
    object: &Map<String, Value>,
) -> Result<(String, Option<crate::core::LabelMix>), ApiError> {
    let input: LabelInput = field(object, "label")?
        .ok_or_else(|| ApiError::validation("label", "`label` is required"))?;
    match input {
        LabelInput::Name(name) => Ok((name, None)),
        LabelInput::Mix(map) => {
            let mix: Vec<(String, f32)> = map.into_iter().collect();
            let heaviest = crate::core::heaviest_label(&mix).ok_or_else(|| {
                ApiError::validation("label", "a label mix needs at least one label")
            })?;
            Ok((heaviest, Some(mix)))
        }
    }
}

fn parse_controls(
    object: &Map<String, Value>,
    mix: Option<crate::core::LabelMix>,
) -> Result<ControlParams, ApiError> {
    Ok(ControlParams {
        mix,
        timing: field::<TimingInput>(object, "timing")?.map(|t| Timing {
            onset: t.onset,
            apex: t.apex,
            offset: t.offset,
        }),
        asymmetry: field(object, "asymmetry")?,
        seed: field(object, "seed")?,
    })
}

fn parse_scalars(object: &Map<String, Value>) -> Result<RequestFields, ApiError> {
    let (label, mix) = parse_label(object)?;
    let spec = RequestSpec {
        label,
        controls: parse_controls(object, mix)?,
        profile: field::<ProfileName>(object, "profile")?.map(|p| match p {
            ProfileName::Return => Profile::Return,
            ProfileName::Hold => Profile::Hold,
        }),
        frames: field(object, "frames")?,
        duration: field(object, "duration")?,
        fps: field(object, "fps")?,
        neutral: None,
        intensity: field(object, "intensity")?,
        output: field::<OutputName>(object, "output")?.map(|o| match o {
            OutputName::Positions => OutputKind::Positions,
            OutputName::Displacements => OutputKind::Displacements,
        }),
        include_landmarks: field(object, "include_landmarks")?.unwrap_or(false),
    };
    let landmarks = match object.get("landmarks") {
        None | Some(Value::Null) => None,
        Some(value) => Some(
            crate::fit::parse_landmarks(value)
                .map_err(|e| ApiError::validation("landmarks", e.to_string()))?,
        ),
    };
    Ok(RequestFields {
        spec,
        mesh: None,
        landmarks,
        neutral_skipped: false,
        units: field(object, "units")?,
        format: field(object, "format")?,
        precision: field(object, "precision")?,
        interpolation: field(object, "interpolation")?,
        rig: field(object, "rig")?,
        variations: None,
    })
}

/// One optional field, typed; a wrong type is a 422 naming it.
fn field<T: DeserializeOwned>(
    object: &Map<String, Value>,
    name: &str,
) -> Result<Option<T>, ApiError> {
    match object.get(name) {
        None | Some(Value::Null) => Ok(None),
        Some(value) => T::deserialize(value)
            .map(Some)
            .map_err(|e| ApiError::validation(name, format!("invalid `{name}`: {e}"))),
    }
}

fn parse_neutral(value: &Value) -> Result<Vec<[f32; 3]>, ApiError> {
    let object = value.as_object().ok_or_else(neutral_shape_error)?;
    if object.len() != 1 {
        return Err(neutral_shape_error());
    }
    if let Some(vertices) = object.get("vertices") {
        return parse_vertex_array(vertices);
    }
    if let Some(obj) = object.get("obj") {
        let text = obj
            .as_str()
            .ok_or_else(|| ApiError::validation("neutral.obj", "`neutral.obj` must be OBJ text"))?;
        return parse_obj_vertices(text);
    }
    if let Some(b64) = object.get("vertices_b64") {
        let text = b64.as_str().ok_or_else(|| {
            ApiError::validation(
                "neutral.vertices_b64",
                "`neutral.vertices_b64` must be a base64 string",
            )
        })?;
        let bytes = base64::engine::general_purpose::STANDARD
            .decode(text.trim())
            .map_err(|e| {
                ApiError::validation("neutral.vertices_b64", format!("invalid base64: {e}"))
            })?;
        return f32_triples(&bytes, "neutral.vertices_b64");
    }
    Err(neutral_shape_error())
}

fn neutral_shape_error() -> ApiError {
    ApiError::validation(
        "neutral",
        "`neutral` must be an object with exactly one of `vertices`, `obj`, `vertices_b64`",
    )
}

fn parse_vertex_array(value: &Value) -> Result<Vec<[f32; 3]>, ApiError> {
    let rows = value.as_array().ok_or_else(|| {
        ApiError::validation(
            "neutral.vertices",
            "`neutral.vertices` must be an array of [x, y, z]",
        )
    })?;
    rows.iter()
        .enumerate()
        .map(|(i, row)| {
            let bad = || {
                ApiError::validation(
                    format!("neutral.vertices[{i}]"),
                    format!("vertex {i} must be [x, y, z] numbers"),
                )
            };
            let xyz = row.as_array().filter(|a| a.len() == 3).ok_or_else(bad)?;
            let mut out = [0f32; 3];
            for (k, v) in xyz.iter().enumerate() {
                out[k] = v.as_f64().ok_or_else(bad)? as f32;
            }
            Ok(out)
        })
        .collect()
}

/// Little-endian f32 triples; the byte count must be a multiple of 12.
pub(crate) fn f32_triples(bytes: &[u8], field: &str) -> Result<Vec<[f32; 3]>, ApiError> {
    if !bytes.len().is_multiple_of(12) {
        return Err(ApiError::validation(
            field,
            format!(
                "{} bytes is not a whole number of f32 [x, y, z] vertices (12 bytes each)",
                bytes.len()
            ),
        ));
    }
    Ok(bytes
        .chunks_exact(12)
        .map(|c| {
            let f = |i: usize| f32::from_le_bytes([c[i], c[i + 1], c[i + 2], c[i + 3]]);
            [f(0), f(4), f(8)]
        })
        .collect())
}

/// The vertices of OBJ text (the mesh module's reader; faces, if any, are checked and dropped).
pub fn parse_obj_vertices(text: &str) -> Result<Vec<[f32; 3]>, ApiError> {
    crate::mesh::obj::parse_obj(text, "neutral.obj")
        .map(|mesh| mesh.vertices)
        .map_err(|e| ApiError::validation("neutral.obj", e.to_string()))
}

/// The vertices of OBJ text, at most `max_vertices` (a request's neutral; faces are checked,
/// never kept).
pub fn parse_obj_vertices_capped(
    text: &str,
    max_vertices: usize,
) -> Result<Vec<[f32; 3]>, ApiError> {
    crate::mesh::obj::parse_obj_vertices(text, "neutral.obj", max_vertices)
        .map_err(|e| ApiError::validation("neutral.obj", e.to_string()))
}

/// Server-side limits applied on top of the model's own.
#[derive(Debug, Clone, Copy)]
pub struct RequestLimits {
    pub max_frames: usize,
    /// The largest `neutral.mesh`; `None` when the server fits no meshes (no face model).
    pub fit_input: Option<InputLimits>,
    /// The fitting is still loading (a `neutral.mesh` then answers 503).
    pub fit_loading: bool,
    /// Landmarks a mesh's `landmarks` must have.
    pub landmark_count: usize,
}

/// A request ready for the worker pool.
#[derive(Debug, Clone)]
pub struct Prepared {
    /// In the model's units.
    pub params: GenerateParams,
    pub format: Format,
    pub precision: Precision,
    pub interpolation: Interpolation,
    /// Multiplies the model's coordinates into the response's units.
    pub output_scale: f32,
    pub header: SequenceHeader,
    /// The neutral in the response's units (the base of GLB morph targets; empty for other formats).
    pub neutral_out: Vec<[f32; 3]>,
    /// The rig the frames are delivered as; `Some` for `rig: arkit`.
    pub rig: Option<RigHandle>,
    /// A neutral of another topology, to fit before generating (`params.neutral` is then set
    /// to the fit's neutral, and `fit` to the fit).
    pub retarget: Option<FitRequest>,
    pub fit: Option<std::sync::Arc<crate::fit::Fit>>,
}

/// A request's rig provider (the generator's), resolved at preparation.
#[derive(Clone)]
pub struct RigHandle(pub std::sync::Arc<dyn RigProvider>);

impl std::fmt::Debug for RigHandle {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.0.rig().as_str())
    }
}

/// The rig a request asks for, checked against its format and the generator's rigs.
fn rig_of(
    requested: Option<RigName>,
    format: Format,
    generator: &dyn Generator,
) -> Result<Option<RigHandle>, ApiError> {
    let rig = match (requested, format) {
        (Some(RigName::Vertex), f) if f.is_curves() => {
            return Err(ApiError::validation(
                "rig",
                format!(
                    "format `{}` carries ARKit curves: use rig `arkit` or omit `rig`",
                    f.as_str()
                ),
            ));
        }
        (Some(RigName::Arkit), _) => Rig::Arkit,
        (None, f) if f.is_curves() => Rig::Arkit,
        _ => return Ok(None),
    };
    if format == Format::Fc4d {
        return Err(ApiError::validation(
            "rig",
            "the fc4d stream carries vertex data only; use rig `vertex`, or format `ndjson`, `json`, `glb`, `arkit` or `livelink-csv`",
        ));
    }
    generator
        .rig(rig)
        .map(|p| Some(RigHandle(p)))
        .ok_or_else(|| {
            ApiError::validation(
                "rig",
                format!(
                    "this model has no `{}` rig (its bundle ships no ARKit basis)",
                    rig.as_str()
                ),
            )
        })
}

/// Check a request against the model and limits; `fallback_format` applies when the request has no `format`.
pub fn prepare(
    fields: RequestFields,
    generator: &dyn Generator,
    limits: RequestLimits,
    fallback_format: Format,
) -> Result<Prepared, ApiError> {
    let info = generator.info();
    let (units, to_model, output_scale) = unit_factor(fields.units, &info.units)?;
    let template = generator.template();
    let format = fields.format.unwrap_or(fallback_format);
    let rig = rig_of(fields.rig, format, generator)?;
    let retarget = retarget_of(&fields, limits, rig.is_some(), format)?;
    if let Some(r) = &retarget {
        return prepare_retarget(fields, r, generator, limits, format, rig);
    }
    let mut spec = fields.spec;
    if rig.is_some() {
        // the solve fits displacements; curves carry no vertices to give positions of
        spec.output = Some(OutputKind::Displacements);
    }
    let neutral_out = match (&spec.neutral, format) {
        (_, f) if f != Format::Glb => Vec::new(),
        (Some(vertices), _) => vertices.clone(),
        (None, _) => scaled(&template.vertices, output_scale),
    };
    spec.neutral = spec.neutral.map(|v| scaled(&v, to_model));
    let params = crate::core::resolve(spec, info, template, limits.max_frames)?;
    generator.validate(&params)?;
    let (frames, fps, output) = (params.frames, params.fps, params.output);
    let header = SequenceHeader {
        model: info.name.clone(),
        label: params.label_text(),
        profile: params.profile.as_str().to_string(),
        frames,
        fps,
        vertex_count: info.vertex_count,
        landmark_count: if params.include_landmarks {
            info.landmark_count
        } else {
            0
        },
        output: output_kind_name(output).to_string(),
        units,
    };
    Ok(Prepared {
        params,
        format,
        precision: fields.precision.unwrap_or_default(),
        interpolation: fields.interpolation.unwrap_or_default(),
        output_scale,
        header,
        neutral_out,
        rig,
        retarget: None,
        fit: None,
    })
}

/// The fit request of a `neutral.mesh`, read within the limits; landmarks need a mesh.
fn retarget_of(
    fields: &RequestFields,
    limits: RequestLimits,
    rig: bool,
    format: Format,
) -> Result<Option<FitRequest>, ApiError> {
    let Some(input) = &fields.mesh else {
        if fields.landmarks.is_some() && !fields.neutral_skipped {
            return Err(ApiError::validation(
                "landmarks",
                "`landmarks` belong to a `neutral.mesh`",
            ));
        }
        return Ok(None);
    };
    if limits.fit_input.is_none() && limits.fit_loading {
        return Err(ApiError::unavailable(
            "the fit model is still loading; retry a `neutral.mesh` request shortly",
        ));
    }
    let Some(fit_input) = limits.fit_input else {
        return Err(ApiError::validation(
            "neutral.mesh",
            "this server fits no meshes of other topologies: it runs without the ICT face model (`serve --face-model`)",
        ));
    };
    if rig && format == Format::Glb {
        return Err(ApiError::validation(
            "rig",
            "a GLB of ARKit morph targets is not made for a `neutral.mesh` yet: ask for `arkit` curves, or rig `vertex`",
        ));
    }
    read_fit_request(
        input,
        fields.landmarks.as_ref(),
        fit_input,
        limits.landmark_count,
    )
    .map(Some)
}

/// [`prepare`] for a neutral of another topology: the model's checks on everything but the
/// neutral (fitted later, on the worker pool); the answer is in the mesh's own vertices, frame
/// and units (`units` only names them).
fn prepare_retarget(
    fields: RequestFields,
    retarget: &FitRequest,
    generator: &dyn Generator,
    limits: RequestLimits,
    format: Format,
    rig: Option<RigHandle>,
) -> Result<Prepared, ApiError> {
    let info = generator.info();
    let mut spec = fields.spec;
    spec.neutral = None;
    if rig.is_some() {
        spec.output = Some(OutputKind::Displacements);
    }
    let params = crate::core::resolve(spec, info, generator.template(), limits.max_frames)?;
    generator.validate(&params)?;
    let header = SequenceHeader {
        model: info.name.clone(),
        label: params.label_text(),
        profile: params.profile.as_str().to_string(),
        frames: params.frames,
        fps: params.fps,
        vertex_count: retarget.mesh.vertices.len(),
        landmark_count: if params.include_landmarks {
            info.landmark_count
        } else {
            0
        },
        output: output_kind_name(params.output).to_string(),
        units: fields
            .units
            .map_or_else(|| "mesh".to_string(), |u| u.as_str().to_string()),
    };
    Ok(Prepared {
        params,
        format,
        precision: fields.precision.unwrap_or_default(),
        interpolation: fields.interpolation.unwrap_or_default(),
        output_scale: 1.0,
        header,
        neutral_out: if format == Format::Glb {
            retarget.mesh.vertices.clone()
        } else {
            Vec::new()
        },
        rig,
        retarget: Some(retarget.clone()),
        fit: None,
    })
}

/// The response's units, the factor from the request's units to the model's, and back.
fn unit_factor(
    requested: Option<Units>,
    model_units: &str,
) -> Result<(String, f32, f32), ApiError> {
    match (requested, Units::parse(model_units)) {
        (Some(req), Some(model)) => Ok((
            req.as_str().to_string(),
            req.millimetres() / model.millimetres(),
            model.millimetres() / req.millimetres(),
        )),
        (Some(req), None) if req.as_str() != model_units => Err(ApiError::validation(
            "units",
            format!(
                "the model's units `{model_units}` cannot be converted from `{}`",
                req.as_str()
            ),
        )),
        _ => Ok((model_units.to_string(), 1.0, 1.0)),
    }
}

fn scaled(vertices: &[[f32; 3]], factor: f32) -> Vec<[f32; 3]> {
    if factor == 1.0 {
        return vertices.to_vec();
    }
    vertices
        .iter()
        .map(|v| [v[0] * factor, v[1] * factor, v[2] * factor])
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn fields_are_typed_and_errors_name_them() {
        let fields = parse_json_request(
            &json!({"label": "happy", "frames": 12, "profile": "hold", "output": "displacements"}),
        )
        .unwrap();
        let fields = fields.spec;
        assert_eq!(
            (fields.frames, fields.profile, fields.output),
            (
                Some(12),
                Some(Profile::Hold),
                Some(OutputKind::Displacements)
            )
        );
        let err = parse_json_request(&json!({"label": "happy", "frames": "many"})).unwrap_err();
        assert_eq!(err.field.as_deref(), Some("frames"));
        let err =
            parse_json_request(&json!({"label": "happy", "profile": "sideways"})).unwrap_err();
        assert_eq!(err.field.as_deref(), Some("profile"));
        let err = parse_json_request(&json!({"frames": 3})).unwrap_err();
        assert_eq!(err.field.as_deref(), Some("label"));
        let err = parse_json_request(&json!({"label": "x", "colour": 3})).unwrap_err();
        assert_eq!(err.field.as_deref(), Some("colour"));
    }

    #[test]
    fn the_three_neutral_forms_agree() {
        let vertices = vec![[1.0f32, 2.0, 3.0], [-0.5, 0.25, 8.0]];
        let bytes: Vec<u8> = vertices
            .iter()
            .flatten()
            .flat_map(|x| x.to_le_bytes())
            .collect();
        let b64 = base64::engine::general_purpose::STANDARD.encode(&bytes);
        let forms = [
            json!({"vertices": [[1.0, 2.0, 3.0], [-0.5, 0.25, 8.0]]}),
            json!({"obj": "# c\nv 1 2 3\nvn 0 0 1\nv -0.5 0.25 8\nf 1 2 1\n"}),
            json!({"vertices_b64": b64}),
        ];
        for neutral in forms {
            let fields = parse_json_request(&json!({"label": "a", "neutral": neutral})).unwrap();
            assert_eq!(fields.spec.neutral.as_deref(), Some(vertices.as_slice()));
        }
        let err = parse_json_request(&json!({"label": "a", "neutral": {"vertices": [[1, 2]]}}))
            .unwrap_err();
        assert_eq!(err.field.as_deref(), Some("neutral.vertices[0]"));
        let err = parse_json_request(&json!({"label": "a", "neutral": {"vertices_b64": "AAAA"}}))
            .unwrap_err();
        assert_eq!(err.field.as_deref(), Some("neutral.vertices_b64"));
    }

    #[test]
    fn raw_form_reads_query_and_body() {
        let query: HashMap<String, String> = [
            ("label", "a"),
            ("frames", "5"),
            ("fps", "24"),
            ("include_landmarks", "true"),
        ]
        .iter()
        .map(|(k, v)| (k.to_string(), v.to_string()))
        .collect();
        let body: Vec<u8> = [0.5f32, 1.0, 2.0]
            .iter()
            .flat_map(|x| x.to_le_bytes())
            .collect();
        let fields = parse_raw_request(&query, &body).unwrap().spec;
        assert_eq!(
            (fields.frames, fields.fps, fields.include_landmarks),
            (Some(5), Some(24.0), true)
        );
        assert_eq!(fields.neutral, Some(vec![[0.5, 1.0, 2.0]]));
        let mut bad = query.clone();
        bad.insert("frames".into(), "five".into());
        assert_eq!(
            parse_raw_request(&bad, &[]).unwrap_err().field.as_deref(),
            Some("frames")
        );
    }

    #[test]
    fn accept_header_picks_a_format() {
        let mut headers = HeaderMap::new();
        headers.insert(
            header::ACCEPT,
            "text/html, application/x-ndjson;q=0.9".parse().unwrap(),
        );
        assert_eq!(Format::from_accept(&headers), Some(Format::Ndjson));
        headers.insert(header::ACCEPT, "*/*".parse().unwrap());
        assert_eq!(Format::from_accept(&headers), None);
    }

    #[test]
    fn units_convert_between_metric_scales() {
        assert_eq!(
            unit_factor(Some(Units::Mm), "cm").unwrap(),
            ("mm".to_string(), 0.1, 10.0)
        );
        assert_eq!(
            unit_factor(Some(Units::M), "mm").unwrap(),
            ("m".to_string(), 1000.0, 0.001)
        );
        assert_eq!(
            unit_factor(None, "cm").unwrap(),
            ("cm".to_string(), 1.0, 1.0)
        );
        assert!(unit_factor(Some(Units::Mm), "furlongs").is_err());
    }
}
