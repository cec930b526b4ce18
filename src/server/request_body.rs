//! Request bodies read without building a JSON tree of them: the scalar fields become a small
//! map, and the neutral goes straight into f32 triples with its vertex count capped (at the
//! model's template size), so a 16 MB body costs about 16 MB, not the ~300 MB a
//! `serde_json::Value` of two million vertex rows takes (`docs/api.md`, "Limits").
//!
//! Field errors are the same 422s, naming the same fields, as [`super::request::parse_json_request`].
//! A batch item may also have `variations` (that many seeded variations of it), and the
//! batch's answer lines, variations included, are held to the batch item limit.

use super::error::ApiError;
use super::fitting::{MeshInput, parse_mesh_input};
use super::request::{
    RequestFields, VARIATIONS_FIELD, parse_fields_object, parse_obj_vertices_capped,
};
use base64::Engine as _;
use serde::de::{self, DeserializeSeed, Deserializer, IgnoredAny, MapAccess, SeqAccess, Visitor};
use serde_json::{Map, Value};
use std::fmt;

/// What to do with a request's `neutral` while reading it.
#[derive(Debug, Clone, Copy)]
pub enum NeutralMode {
    /// Skip it (the cheap first pass: scalar fields only).
    Skip,
    /// Read it, refusing more than this many vertices.
    Read { max_vertices: usize },
}

/// Read a `/v1/generate` JSON body; a refused field is `Err` (400 for malformed JSON).
pub fn parse_generate_body(body: &[u8], mode: NeutralMode) -> Result<RequestFields, ApiError> {
    let mut deserializer = serde_json::Deserializer::from_slice(body);
    let fields = RequestSeed {
        mode,
        batch_item: false,
    }
    .deserialize(&mut deserializer)
    .map_err(json_error)?;
    deserializer.end().map_err(json_error)?;
    fields
}

/// Read a `/v1/batch` JSON body: `{"requests": [...]}` with 1..=`max_items` items, each read as
/// [`parse_generate_body`] reads a body, plus the batch-only `variations`; the items' answer
/// lines (an item's `variations`, else 1) are at most `max_items` too. A bad item is that
/// item's `Err` only (and counts one line).
pub fn parse_batch_body(
    body: &[u8],
    max_items: usize,
    max_vertices: usize,
) -> Result<Vec<Result<RequestFields, ApiError>>, ApiError> {
    let mut deserializer = serde_json::Deserializer::from_slice(body);
    let items = BatchSeed {
        max_items,
        max_vertices,
    }
    .deserialize(&mut deserializer)
    .map_err(json_error)?;
    deserializer.end().map_err(json_error)?;
    items
}

fn json_error(e: serde_json::Error) -> ApiError {
    ApiError::bad_request(format!("malformed JSON: {e}"))
}

/// One request object; its value is the request's fields or the refusal of one of them.
struct RequestSeed {
    mode: NeutralMode,
    /// A `/v1/batch` item, which may also have `variations`.
    batch_item: bool,
}

impl<'de> DeserializeSeed<'de> for RequestSeed {
    type Value = Result<RequestFields, ApiError>;

    fn deserialize<D: Deserializer<'de>>(self, deserializer: D) -> Result<Self::Value, D::Error> {
        deserializer.deserialize_any(self)
    }
}

fn not_an_object() -> ApiError {
    ApiError::validation("request", "the request must be a JSON object")
}

/// Every JSON value that is not an object is a refusal of the whole request (not a parse error,
/// so one batch item's shape fails only that item).
macro_rules! refuse_non_objects {
    ($de:lifetime, $error:expr) => {
        fn visit_bool<E: de::Error>(self, _: bool) -> Result<Self::Value, E> {
            Ok(Err($error))
        }
        fn visit_i64<E: de::Error>(self, _: i64) -> Result<Self::Value, E> {
            Ok(Err($error))
        }
        fn visit_u64<E: de::Error>(self, _: u64) -> Result<Self::Value, E> {
            Ok(Err($error))
        }
        fn visit_f64<E: de::Error>(self, _: f64) -> Result<Self::Value, E> {
            Ok(Err($error))
        }
        fn visit_str<E: de::Error>(self, _: &str) -> Result<Self::Value, E> {
            Ok(Err($error))
        }
        fn visit_unit<E: de::Error>(self) -> Result<Self::Value, E> {
            Ok(Err($error))
        }
        fn visit_seq<A: SeqAccess<$de>>(self, mut seq: A) -> Result<Self::Value, A::Error> {
            while seq.next_element::<IgnoredAny>()?.is_some() {}
            Ok(Err($error))
        }
    };
}

impl<'de> Visitor<'de> for RequestSeed {
    type Value = Result<RequestFields, ApiError>;

    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str("a generate request object")
    }

    refuse_non_objects!('de, not_an_object());

    fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<Self::Value, A::Error> {
        let mut scalars = Map::new();
        let mut neutral: Option<Result<NeutralValue, ApiError>> = None;
        let mut skipped = false;
        while let Some(key) = map.next_key::<String>()? {
            if key != "neutral" {
                scalars.insert(key, map.next_value::<Value>()?);
                continue;
            }
            neutral = match self.mode {
                NeutralMode::Skip => {
                    skipped = true;
                    map.next_value::<IgnoredAny>()?;
                    None
                }
                NeutralMode::Read { max_vertices } => {
                    map.next_value_seed(NeutralSeed { max_vertices })?
                }
            };
        }
        let variations = if self.batch_item {
            scalars.remove(VARIATIONS_FIELD).map(|v| variations_of(&v))
        } else {
            None
        };
        let mut fields = match parse_fields_object(&scalars) {
            Ok(fields) => fields,
            Err(e) => return Ok(Err(e)),
        };
        match variations.transpose() {
            Ok(n) => fields.variations = n.flatten(),
            Err(e) => return Ok(Err(e)),
        }
        fields.neutral_skipped = skipped;
        match neutral.transpose() {
            Ok(Some(NeutralValue::Vertices(vertices))) => fields.spec.neutral = Some(vertices),
            Ok(Some(NeutralValue::Mesh(mesh))) => fields.mesh = Some(mesh),
            Ok(None) => {}
            Err(e) => return Ok(Err(e)),
        }
        Ok(Ok(fields))
    }
}

/// A batch item's `variations`: a whole number, at least 1 (`null`: absent).
fn variations_of(value: &Value) -> Result<Option<usize>, ApiError> {
    if value.is_null() {
        return Ok(None);
    }
    value
        .as_u64()
        .filter(|n| *n >= 1)
        .and_then(|n| usize::try_from(n).ok())
        .map(Some)
        .ok_or_else(|| {
            ApiError::validation(
                VARIATIONS_FIELD,
                format!("`variations` must be a whole number of at least 1, got {value}"),
            )
        })
}

/// `neutral`: `null`, or an object with exactly one of `vertices`, `obj`, `vertices_b64`, `mesh`.
struct NeutralSeed {
    max_vertices: usize,
}

/// A read neutral: template-order vertices, or a mesh of any topology to fit.
enum NeutralValue {
    Vertices(Vec<[f32; 3]>),
    Mesh(MeshInput),
}

fn neutral_shape_error() -> ApiError {
    ApiError::validation(
        "neutral",
        "`neutral` must be an object with exactly one of `vertices`, `obj`, `vertices_b64`",
    )
}

fn too_many_vertices(field: &str, max_vertices: usize) -> ApiError {
    ApiError::validation(
        field,
        format!(
            "the neutral has more than {max_vertices} vertices; the model's template has {max_vertices}"
        ),
    )
}

impl<'de> DeserializeSeed<'de> for NeutralSeed {
    type Value = Option<Result<NeutralValue, ApiError>>;

    fn deserialize<D: Deserializer<'de>>(self, deserializer: D) -> Result<Self::Value, D::Error> {
        deserializer.deserialize_any(self)
    }
}

impl<'de> Visitor<'de> for NeutralSeed {
    type Value = Option<Result<NeutralValue, ApiError>>;

    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str("a neutral object")
    }

    fn visit_unit<E: de::Error>(self) -> Result<Self::Value, E> {
        Ok(None)
    }
    fn visit_bool<E: de::Error>(self, _: bool) -> Result<Self::Value, E> {
        Ok(Some(Err(neutral_shape_error())))
    }
    fn visit_i64<E: de::Error>(self, _: i64) -> Result<Self::Value, E> {
        Ok(Some(Err(neutral_shape_error())))
    }
    fn visit_u64<E: de::Error>(self, _: u64) -> Result<Self::Value, E> {
        Ok(Some(Err(neutral_shape_error())))
    }
    fn visit_f64<E: de::Error>(self, _: f64) -> Result<Self::Value, E> {
        Ok(Some(Err(neutral_shape_error())))
    }
    fn visit_str<E: de::Error>(self, _: &str) -> Result<Self::Value, E> {
        Ok(Some(Err(neutral_shape_error())))
    }
    fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Self::Value, A::Error> {
        while seq.next_element::<IgnoredAny>()?.is_some() {}
        Ok(Some(Err(neutral_shape_error())))
    }

    fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<Self::Value, A::Error> {
        let mut result = None;
        let mut keys = 0usize;
        while let Some(key) = map.next_key::<String>()? {
            keys += 1;
            let read = match key.as_str() {
                _ if keys > 1 => {
                    map.next_value::<IgnoredAny>()?;
                    Err(neutral_shape_error())
                }
                "vertices" => map
                    .next_value_seed(VerticesSeed {
                        max_vertices: self.max_vertices,
                    })?
                    .map(NeutralValue::Vertices),
                "obj" => match map.next_value::<Value>()? {
                    Value::String(text) => parse_obj_vertices_capped(&text, self.max_vertices)
                        .map(NeutralValue::Vertices),
                    _ => Err(ApiError::validation(
                        "neutral.obj",
                        "`neutral.obj` must be OBJ text",
                    )),
                },
                "vertices_b64" => match map.next_value::<Value>()? {
                    Value::String(text) => {
                        vertices_b64(&text, self.max_vertices).map(NeutralValue::Vertices)
                    }
                    _ => Err(ApiError::validation(
                        "neutral.vertices_b64",
                        "`neutral.vertices_b64` must be a base64 string",
                    )),
                },
                "mesh" => parse_mesh_input(&map.next_value::<Value>()?).map(NeutralValue::Mesh),
                _ => {
                    map.next_value::<IgnoredAny>()?;
                    Err(neutral_shape_error())
                }
            };
            // The first refusal stands; later keys are read only to reach the end of the object.
            if result.as_ref().is_none_or(Result::is_ok) {
                result = Some(read);
            }
        }
        Ok(Some(result.unwrap_or_else(|| Err(neutral_shape_error()))))
    }
}

/// `neutral.vertices`: rows of `[x, y, z]`, at most `max_vertices` of them.
struct VerticesSeed {
    max_vertices: usize,
}

impl<'de> DeserializeSeed<'de> for VerticesSeed {
    type Value = Result<Vec<[f32; 3]>, ApiError>;

    fn deserialize<D: Deserializer<'de>>(self, deserializer: D) -> Result<Self::Value, D::Error> {
        deserializer.deserialize_any(self)
    }
}

fn not_rows() -> ApiError {
    ApiError::validation(
        "neutral.vertices",
        "`neutral.vertices` must be an array of [x, y, z]",
    )
}

impl<'de> Visitor<'de> for VerticesSeed {
    type Value = Result<Vec<[f32; 3]>, ApiError>;

    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str("an array of [x, y, z]")
    }

    fn visit_bool<E: de::Error>(self, _: bool) -> Result<Self::Value, E> {
        Ok(Err(not_rows()))
    }
    fn visit_i64<E: de::Error>(self, _: i64) -> Result<Self::Value, E> {
        Ok(Err(not_rows()))
    }
    fn visit_u64<E: de::Error>(self, _: u64) -> Result<Self::Value, E> {
        Ok(Err(not_rows()))
    }
    fn visit_f64<E: de::Error>(self, _: f64) -> Result<Self::Value, E> {
        Ok(Err(not_rows()))
    }
    fn visit_str<E: de::Error>(self, _: &str) -> Result<Self::Value, E> {
        Ok(Err(not_rows()))
    }
    fn visit_unit<E: de::Error>(self) -> Result<Self::Value, E> {
        Ok(Err(not_rows()))
    }
    fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<Self::Value, A::Error> {
        while map.next_entry::<IgnoredAny, IgnoredAny>()?.is_some() {}
        Ok(Err(not_rows()))
    }

    fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Self::Value, A::Error> {
        // Never sized from the input: the vector grows with rows actually read, up to the cap.
        let mut vertices = Vec::new();
        let mut refusal = None;
        let mut i = 0usize;
        // A row is three numbers, so a small `Value` read and dropped per row costs nothing
        // that stays.
        while let Some(row) = seq.next_element::<Value>()? {
            if refusal.is_none() {
                if i >= self.max_vertices {
                    refusal = Some(too_many_vertices("neutral", self.max_vertices));
                } else {
                    match vertex_row(&row, i) {
                        Ok(v) => vertices.push(v),
                        Err(e) => refusal = Some(e),
                    }
                }
            }
            i += 1;
        }
        Ok(match refusal {
            Some(e) => Err(e),
            None => Ok(vertices),
        })
    }
}

fn vertex_row(row: &Value, i: usize) -> Result<[f32; 3], ApiError> {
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
}

/// `neutral.vertices_b64`, refused by its length before anything is decoded when it holds more
/// than `max_vertices` vertices.
fn vertices_b64(text: &str, max_vertices: usize) -> Result<Vec<[f32; 3]>, ApiError> {
    let field = "neutral.vertices_b64";
    let text = text.trim();
    let decoded_at_least = (text.len() / 4).saturating_mul(3).saturating_sub(2);
    if decoded_at_least > max_vertices.saturating_mul(12) {
        return Err(too_many_vertices(field, max_vertices));
    }
    let bytes = base64::engine::general_purpose::STANDARD
        .decode(text)
        .map_err(|e| ApiError::validation(field, format!("invalid base64: {e}")))?;
    super::request::f32_triples(&bytes, field)
}

/// `{"requests": [...]}`.
struct BatchSeed {
    max_items: usize,
    max_vertices: usize,
}

type BatchItems = Result<Vec<Result<RequestFields, ApiError>>, ApiError>;

fn not_a_batch() -> ApiError {
    ApiError::validation("requests", "the body must be {\"requests\": [...]}")
}

impl<'de> DeserializeSeed<'de> for BatchSeed {
    type Value = BatchItems;

    fn deserialize<D: Deserializer<'de>>(self, deserializer: D) -> Result<Self::Value, D::Error> {
        deserializer.deserialize_any(self)
    }
}

impl<'de> Visitor<'de> for BatchSeed {
    type Value = BatchItems;

    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str("a batch request object")
    }

    refuse_non_objects!('de, not_a_batch());

    fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<Self::Value, A::Error> {
        let mut items = None;
        let mut refusal = None;
        while let Some(key) = map.next_key::<String>()? {
            if key != "requests" {
                map.next_value::<IgnoredAny>()?;
                refusal.get_or_insert_with(|| {
                    ApiError::validation(key.clone(), format!("unknown field `{key}`"))
                });
                continue;
            }
            items = Some(map.next_value_seed(ItemsSeed {
                max_items: self.max_items,
                max_vertices: self.max_vertices,
            })?);
        }
        if let Some(e) = refusal {
            return Ok(Err(e));
        }
        Ok(match items {
            None => Err(items_error()),
            Some(Ok(items)) if items.is_empty() => Err(count_error(self.max_items, 0)),
            Some(Ok(items)) => check_lines(items, self.max_items),
            Some(Err(e)) => Err(e),
        })
    }
}

fn items_error() -> ApiError {
    ApiError::validation(
        "requests",
        "`requests` must be an array of generate requests",
    )
}

/// The answer lines of `items` (each item's `variations`, else 1) within `max_items`.
fn check_lines(items: Vec<Result<RequestFields, ApiError>>, max_items: usize) -> BatchItems {
    let lines = items.iter().fold(0usize, |sum, item| {
        let n = item.as_ref().ok().and_then(|f| f.variations).unwrap_or(1);
        sum.saturating_add(n)
    });
    if lines > max_items {
        return Err(ApiError::validation(
            VARIATIONS_FIELD,
            format!(
                "a batch answers 1..={max_items} sequences and each variation counts as one; these {} requests ask for {lines}",
                items.len()
            ),
        ));
    }
    Ok(items)
}

fn count_error(max_items: usize, got: usize) -> ApiError {
    ApiError::validation(
        "requests",
        format!("a batch holds 1..={max_items} requests, got {got}"),
    )
}

struct ItemsSeed {
    max_items: usize,
    max_vertices: usize,
}

impl<'de> DeserializeSeed<'de> for ItemsSeed {
    type Value = BatchItems;

    fn deserialize<D: Deserializer<'de>>(self, deserializer: D) -> Result<Self::Value, D::Error> {
        deserializer.deserialize_any(self)
    }
}

impl<'de> Visitor<'de> for ItemsSeed {
    type Value = BatchItems;

    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str("an array of generate requests")
    }

    fn visit_bool<E: de::Error>(self, _: bool) -> Result<Self::Value, E> {
        Ok(Err(items_error()))
    }
    fn visit_i64<E: de::Error>(self, _: i64) -> Result<Self::Value, E> {
        Ok(Err(items_error()))
    }
    fn visit_u64<E: de::Error>(self, _: u64) -> Result<Self::Value, E> {
        Ok(Err(items_error()))
    }
    fn visit_f64<E: de::Error>(self, _: f64) -> Result<Self::Value, E> {
        Ok(Err(items_error()))
    }
    fn visit_str<E: de::Error>(self, _: &str) -> Result<Self::Value, E> {
        Ok(Err(items_error()))
    }
    fn visit_unit<E: de::Error>(self) -> Result<Self::Value, E> {
        Ok(Err(items_error()))
    }
    fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<Self::Value, A::Error> {
        while map.next_entry::<IgnoredAny, IgnoredAny>()?.is_some() {}
        Ok(Err(items_error()))
    }

    fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Self::Value, A::Error> {
        let mut items = Vec::new();
        let mut seen = 0usize;
        loop {
            if seen < self.max_items {
                let seed = RequestSeed {
                    mode: NeutralMode::Read {
                        max_vertices: self.max_vertices,
                    },
                    batch_item: true,
                };
                match seq.next_element_seed(seed)? {
                    Some(item) => items.push(item),
                    None => break,
                }
            } else if seq.next_element::<IgnoredAny>()?.is_none() {
                break;
            }
            seen += 1;
        }
        if seen > self.max_items {
            return Ok(Err(count_error(self.max_items, seen)));
        }
        Ok(Ok(items))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    fn body(value: Value) -> Vec<u8> {
        serde_json::to_vec(&value).unwrap()
    }

    #[test]
    fn reads_what_the_value_parser_reads() {
        let value = json!({"label": "a", "frames": 12, "profile": "hold",
            "neutral": {"vertices": [[1.0, 2.0, 3.0], [-0.5, 0.25, 8.0]]}});
        let streamed =
            parse_generate_body(&body(value.clone()), NeutralMode::Read { max_vertices: 2 })
                .unwrap();
        let tree = super::super::request::parse_json_request(&value).unwrap();
        assert_eq!(streamed.spec.neutral, tree.spec.neutral);
        assert_eq!(streamed.spec.frames, tree.spec.frames);
        assert_eq!(streamed.spec.profile, tree.spec.profile);
        let skipped = parse_generate_body(&body(value), NeutralMode::Skip).unwrap();
        assert_eq!(skipped.spec.neutral, None);
        assert_eq!(skipped.spec.frames, Some(12));
    }

    #[test]
    fn refusals_name_the_same_fields() {
        let read = NeutralMode::Read { max_vertices: 4 };
        let cases = [
            (json!([1, 2]), "request"),
            (json!({"frames": 3}), "label"),
            (json!({"label": "x", "colour": 3}), "colour"),
            (json!({"label": "x", "frames": "many"}), "frames"),
            (json!({"label": "x", "neutral": 3}), "neutral"),
            (
                json!({"label": "x", "neutral": {"vertices": [[1, 2]]}}),
                "neutral.vertices[0]",
            ),
            (
                json!({"label": "x", "neutral": {"vertices": vec![[0, 0, 0]; 5]}}),
                "neutral",
            ),
            (
                json!({"label": "x", "neutral": {"vertices_b64": "AAAA"}}),
                "neutral.vertices_b64",
            ),
            (json!({"label": "x", "neutral": {"obj": 7}}), "neutral.obj"),
            (
                json!({"label": "x", "neutral": {"obj": "v 0 0 0\n".repeat(5)}}),
                "neutral.obj",
            ),
            (
                json!({"label": "x", "neutral": {"vertices": [], "obj": ""}}),
                "neutral",
            ),
        ];
        for (value, field) in cases {
            let got = parse_generate_body(&body(value.clone()), read).unwrap_err();
            assert_eq!(got.field.as_deref(), Some(field), "{value}: {got:?}");
        }
        let malformed = parse_generate_body(b"{\"label\": ", read).unwrap_err();
        assert_eq!(malformed.status, axum::http::StatusCode::BAD_REQUEST);
        let trailing = parse_generate_body(b"{\"label\": \"a\"} x", read).unwrap_err();
        assert_eq!(trailing.status, axum::http::StatusCode::BAD_REQUEST);
    }

    #[test]
    fn a_huge_b64_neutral_is_refused_before_decoding() {
        let text = "A".repeat(4 * 1024 * 1024);
        let got = vertices_b64(&text, 100).unwrap_err();
        assert!(got.message.contains("more than 100 vertices"), "{got:?}");
    }

    #[test]
    fn batch_items_fail_alone_and_counts_are_checked() {
        let value = json!({"requests": [{"label": "a"}, 7, {"label": "b", "neutral": {"vertices": [[1]]}}]});
        let items = parse_batch_body(&body(value), 4, 10).unwrap();
        assert!(items[0].is_ok());
        assert_eq!(
            items[1].as_ref().unwrap_err().field.as_deref(),
            Some("request")
        );
        assert_eq!(
            items[2].as_ref().unwrap_err().field.as_deref(),
            Some("neutral.vertices[0]")
        );
        let many = json!({"requests": vec![json!({"label": "a"}); 5]});
        assert!(parse_batch_body(&body(many), 4, 10).is_err());
        assert!(parse_batch_body(&body(json!({"requests": []})), 4, 10).is_err());
        assert!(parse_batch_body(&body(json!({"requests": [], "x": 1})), 4, 10).is_err());
        assert!(parse_batch_body(&body(json!([])), 4, 10).is_err());
    }

    #[test]
    fn variations_are_a_batch_items_field_and_count_as_items() {
        let value = json!({"requests": [
            {"label": "a", "seed": 5, "variations": 3},
            {"label": "b", "variations": 0},
            {"label": "c"},
        ]});
        let items = parse_batch_body(&body(value), 5, 10).unwrap();
        assert_eq!(items[0].as_ref().unwrap().variations, Some(3));
        assert_eq!(
            items[1].as_ref().unwrap_err().field.as_deref(),
            Some(VARIATIONS_FIELD)
        );
        assert_eq!(items[2].as_ref().unwrap().variations, None);
        // 3 + 1 + 1 lines fit 5, not 4.
        let value =
            json!({"requests": [{"label": "a", "variations": 3}, {"label": "b"}, {"label": "c"}]});
        let got = parse_batch_body(&body(value), 4, 10).unwrap_err();
        assert_eq!(got.field.as_deref(), Some(VARIATIONS_FIELD));
        // `/v1/generate` has no such field.
        let read = NeutralMode::Read { max_vertices: 4 };
        let got =
            parse_generate_body(&body(json!({"label": "a", "variations": 2})), read).unwrap_err();
        assert_eq!(got.field.as_deref(), Some(VARIATIONS_FIELD));
        assert!(got.message.contains("/v1/batch"), "{got:?}");
    }
}
