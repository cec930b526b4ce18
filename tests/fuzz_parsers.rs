//! Property tests (proptest, a bounded number of cases per `cargo test`) of everything that reads
//! bytes a user or a client supplies: the OBJ, PLY and FC4D readers, the request parser (JSON body
//! and raw form) and the bundle loader. Each case asserts: no panic, an error or a value (and a
//! value is well-formed), and bounded allocation — the largest single allocation a parse makes is
//! measured by a counting global allocator and must stay within a small multiple of the input's
//! size (or of the cap the parser was given), whatever counts a header declares.

use fc4dfs::export::fc4d::{self, Fc4dHeader};
use fc4dfs::mesh::{obj, ply};
use fc4dfs::server::request::parse_raw_request;
use fc4dfs::server::request_body::{NeutralMode, parse_batch_body, parse_generate_body};
use proptest::prelude::*;
use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::collections::HashMap;

/// Counts, per thread, the largest single allocation (or reallocation) and the peak of bytes
/// allocated and not yet freed, since the last reset.
struct Counting;

thread_local! {
    static LARGEST: Cell<usize> = const { Cell::new(0) };
    static LIVE: Cell<isize> = const { Cell::new(0) };
    static PEAK: Cell<isize> = const { Cell::new(0) };
}

fn note(size: usize) {
    // `try_with`: allocations during thread teardown must not panic.
    let _ = LARGEST.try_with(|l| l.set(l.get().max(size)));
    live(size as isize);
}

fn live(delta: isize) {
    if let Ok(now) = LIVE.try_with(|l| {
        l.set(l.get() + delta);
        l.get()
    }) {
        let _ = PEAK.try_with(|p| p.set(p.get().max(now)));
    }
}

// SAFETY: every method forwards to `System` with the caller's own arguments, unchanged; the only
// addition is recording a size in a thread-local `Cell`, which neither allocates nor touches the
// memory handed out.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        note(layout.size());
        // SAFETY: the caller upholds `GlobalAlloc::alloc`'s contract, which `System` shares.
        unsafe { System.alloc(layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        note(layout.size());
        // SAFETY: as for `alloc`.
        unsafe { System.alloc_zeroed(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        live(-(layout.size() as isize));
        // SAFETY: `ptr` came from `System` through this allocator with this `layout`.
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        let _ = LARGEST.try_with(|l| l.set(l.get().max(new_size)));
        live(new_size as isize - layout.size() as isize);
        // SAFETY: as for `dealloc`, and the caller upholds `realloc`'s contract.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static ALLOCATOR: Counting = Counting;

/// `f`'s result and the largest single allocation it made on this thread.
fn largest_allocation<T>(f: impl FnOnce() -> T) -> (T, usize) {
    LARGEST.with(|l| l.set(0));
    let out = f();
    (out, LARGEST.with(Cell::get))
}

/// `f`'s result and the most bytes it had allocated at once on this thread (its own result
/// included).
fn peak_allocation<T>(f: impl FnOnce() -> T) -> (T, usize) {
    let start = LIVE.with(Cell::get);
    PEAK.with(|p| p.set(start));
    let out = f();
    (out, (PEAK.with(Cell::get) - start).max(0) as usize)
}

/// Issue 13's amplifying bodies, at a size a debug test parses quickly: a neutral of 200,000
/// rows costs about its own size to refuse, where a JSON tree of it costs many times more.
#[test]
fn a_body_of_many_vertex_rows_costs_about_its_size() {
    let rows = vec![[0.5f32, -1.25, 3.0]; 200_000];
    let body =
        serde_json::to_vec(&serde_json::json!({"label": "a", "neutral": {"vertices": rows}}))
            .unwrap();
    let mode = NeutralMode::Read { max_vertices: 6706 };
    let (result, peak) = peak_allocation(|| parse_generate_body(&body, mode));
    let error = result.unwrap_err();
    assert_eq!(error.field.as_deref(), Some("neutral"));
    assert!(
        peak <= body.len() / 4 + SLACK,
        "{peak} bytes to refuse {} bytes",
        body.len()
    );
    // The tree the server used to build first: what the bound above rules out.
    let (tree, tree_peak) = peak_allocation(|| serde_json::from_slice::<serde_json::Value>(&body));
    assert!(tree.is_ok());
    assert!(tree_peak > 8 * body.len(), "{tree_peak} bytes for the tree");
}

/// An OBJ neutral whose one face line has a million corners: the neutral's reader checks faces
/// but keeps none (the mesh reader fan-triangulates it into a million triangles).
#[test]
fn a_face_line_of_a_million_corners_costs_nothing_for_a_neutral() {
    let mut text = "v 0 0 0\nv 1 0 0\nv 0 1 0\nf".to_string();
    text.push_str(&" 1 2 3".repeat(333_334));
    text.push('\n');
    let (vertices, peak) = peak_allocation(|| obj::parse_obj_vertices(&text, "neutral.obj", 3));
    assert_eq!(vertices.unwrap().len(), 3);
    // The reader's line buffer holds the line once; nothing is built from it.
    assert!(
        peak <= text.len() + SLACK,
        "{peak} bytes for {} bytes",
        text.len()
    );
    let (mesh, mesh_peak) = peak_allocation(|| obj::parse_obj(&text, "neutral.obj"));
    assert_eq!(mesh.unwrap().faces.len(), 1_000_000);
    assert!(mesh_peak > 10 * 1_000_000);
}

/// The two header counts issue 13 names: an FC4D stream of 29 bytes declaring 2^24 vertices, and
/// a PLY file declaring four billion vertices.
#[test]
fn declared_counts_do_not_size_allocations() {
    let mut stream = Fc4dHeader::new(
        1 << 24,
        None,
        1,
        30.0,
        fc4dfs::core::OutputKind::Positions,
        false,
    )
    .encode()
    .to_vec();
    stream.push(1);
    stream.extend_from_slice(&0u32.to_le_bytes());
    assert_eq!(stream.len(), 29);
    let (result, largest) = largest_allocation(|| fc4d::read_stream(stream.as_slice()));
    assert!(result.is_err());
    assert!(largest <= SLACK, "{largest} bytes for a 29-byte stream");
    let mut ply = b"ply\nformat binary_little_endian 1.0\nelement vertex 4000000000\nproperty float x\nproperty float y\nproperty float z\nend_header\n".to_vec();
    ply.extend(std::iter::repeat_n(0u8, 120_000));
    let (result, largest) = largest_allocation(|| ply::parse_ply(&ply, "big.ply"));
    assert!(result.is_err());
    // 10,000 vertices fit in the bytes present: about 120 KB, not 12 bytes per byte.
    assert!(
        largest <= 2 * ply.len() + SLACK,
        "{largest} bytes for {} bytes",
        ply.len()
    );
}

/// The allocation every case may make regardless of input (buffers, error strings, small vectors).
const SLACK: usize = 64 * 1024;

fn config(cases: u32) -> ProptestConfig {
    ProptestConfig {
        cases,
        // Failures are reported with their minimal input; nothing is written into the tree.
        failure_persistence: None,
        ..ProptestConfig::default()
    }
}

fn number() -> impl Strategy<Value = String> {
    prop_oneof![
        any::<f32>().prop_map(|x| x.to_string()),
        (-1000i64..1000).prop_map(|i| i.to_string()),
        Just("nan".to_string()),
        Just("inf".to_string()),
        Just("1e39".to_string()),
        "[-+.eE0-9]{1,8}",
    ]
}

fn index_token() -> impl Strategy<Value = String> {
    prop_oneof![
        (-20i64..20).prop_map(|i| i.to_string()),
        (1u64..u64::MAX).prop_map(|i| i.to_string()),
        (1i64..9, 1i64..9).prop_map(|(v, t)| format!("{v}/{t}")),
        (1i64..9, 1i64..9).prop_map(|(v, n)| format!("{v}//{n}")),
        "[0-9/-]{1,6}",
    ]
}

fn obj_line() -> impl Strategy<Value = String> {
    prop_oneof![
        4 => prop::collection::vec(number(), 0..5).prop_map(|xs| format!("v {}", xs.join(" "))),
        3 => prop::collection::vec(index_token(), 0..8).prop_map(|xs| format!("f {}", xs.join(" "))),
        1 => "(vt|vn|g|o|s|usemtl|#)[ a-z0-9.]{0,12}",
        1 => "[ -~]{0,24}",
    ]
}

fn obj_text() -> impl Strategy<Value = String> {
    prop::collection::vec(obj_line(), 0..40).prop_map(|lines| lines.join("\n"))
}

fn ply_scalar() -> impl Strategy<Value = &'static str> {
    prop::sample::select(vec![
        "char", "uchar", "short", "ushort", "int", "uint", "float", "double", "int8", "float32",
    ])
}

fn ply_count() -> impl Strategy<Value = u64> {
    prop_oneof![
        0u64..8,
        Just(4_000_000_000u64),
        Just(u64::MAX),
        any::<u64>()
    ]
}

/// A PLY header with crafted counts and property lists, then arbitrary body bytes.
fn ply_file() -> impl Strategy<Value = Vec<u8>> {
    let format = prop::sample::select(vec!["ascii", "binary_little_endian", "binary_big_endian"]);
    let vertex_props = prop::collection::vec(
        (
            ply_scalar(),
            prop::sample::select(vec!["x", "y", "z", "nx", "red"]),
        ),
        0..5,
    );
    let face_list = (ply_scalar(), ply_scalar());
    (
        format,
        ply_count(),
        vertex_props,
        ply_count(),
        face_list,
        prop::collection::vec(any::<u8>(), 0..200),
        any::<bool>(),
    )
        .prop_map(
            |(format, nv, props, nf, (count_ty, item_ty), body, ascii_body)| {
                let mut header = format!("ply\nformat {format} 1.0\nelement vertex {nv}\n");
                for (ty, name) in props {
                    header.push_str(&format!("property {ty} {name}\n"));
                }
                header.push_str(&format!(
                    "element face {nf}\nproperty list {count_ty} {item_ty} vertex_indices\nend_header\n"
                ));
                let mut bytes = header.into_bytes();
                if ascii_body {
                    // Digits and separators, so ASCII bodies get past the first token.
                    bytes.extend(body.iter().map(|b| b"0123456789 -.\n"[*b as usize % 14]));
                } else {
                    bytes.extend(body);
                }
                bytes
            },
        )
}

fn check_mesh(mesh: &fc4dfs::mesh::Mesh) {
    let n = mesh.vertices.len();
    assert!(
        mesh.faces.iter().flatten().all(|&i| (i as usize) < n),
        "a face index is out of range"
    );
}

proptest! {
    #![proptest_config(config(256))]

    #[test]
    fn obj_reader_never_panics_and_allocates_from_its_bytes(text in obj_text()) {
        let (result, largest) = largest_allocation(|| obj::parse_obj(&text, "fuzz.obj"));
        if let Ok(mesh) = &result {
            check_mesh(mesh);
            prop_assert!(mesh.vertices.iter().flatten().all(|x| x.is_finite()));
        }
        // Fan triangulation keeps 12 bytes per corner of at least 2 bytes; vectors double.
        prop_assert!(largest <= 16 * text.len() + SLACK, "{largest} bytes for {} bytes", text.len());
        let cap = 8;
        let (capped, largest) =
            largest_allocation(|| obj::parse_obj_vertices(&text, "fuzz.obj", cap));
        if let Ok(vertices) = &capped {
            prop_assert!(vertices.len() <= cap);
        }
        // The reader's line buffer is at most the text; faces are never stored.
        prop_assert!(largest <= text.len() + SLACK, "{largest} bytes with a cap of {cap}");
        // The capped reader accepts exactly what the full reader accepts, within the cap.
        if let (Ok(mesh), true) = (&result, result.as_ref().is_ok_and(|m| m.vertices.len() <= cap)) {
            prop_assert_eq!(capped.unwrap(), mesh.vertices.clone());
        }
    }

    #[test]
    fn ply_reader_never_panics_and_allocates_from_its_bytes(bytes in ply_file()) {
        let (result, largest) = largest_allocation(|| ply::parse_ply(&bytes, "fuzz.ply"));
        if let Ok(mesh) = &result {
            check_mesh(mesh);
        }
        prop_assert!(largest <= 16 * bytes.len() + SLACK, "{largest} bytes for {} bytes", bytes.len());
    }

    #[test]
    fn fc4d_reader_never_panics_and_allocates_from_its_bytes(
        vertices in prop_oneof![0u32..16, Just(1u32 << 24), any::<u32>()],
        landmarks in prop_oneof![Just(0u32), 1u32..4, Just(1u32 << 16)],
        frames in 0u32..5,
        f16 in any::<bool>(),
        body in prop::collection::vec(any::<u8>(), 0..300),
        flags in any::<u16>(),
        mangle_flags in any::<bool>(),
    ) {
        let output = fc4dfs::core::OutputKind::Positions;
        let lm = (landmarks > 0).then_some(landmarks);
        let mut bytes = Fc4dHeader::new(vertices, lm, frames, 30.0, output, f16).encode().to_vec();
        if mangle_flags {
            bytes[6..8].copy_from_slice(&flags.to_le_bytes());
        }
        // A plausible record start, then noise.
        bytes.push(1);
        bytes.extend_from_slice(&0u32.to_le_bytes());
        bytes.extend(body);
        let (result, largest) = largest_allocation(|| fc4d::read_stream(bytes.as_slice()));
        if let Ok(stream) = &result {
            prop_assert!(stream.frames.len() <= frames as usize);
        }
        prop_assert!(largest <= 4 * bytes.len() + SLACK, "{largest} bytes for {} bytes", bytes.len());
    }
}

/// An arbitrary JSON value, a few levels deep.
fn json_value() -> impl Strategy<Value = serde_json::Value> {
    use serde_json::Value;
    let leaf = prop_oneof![
        Just(Value::Null),
        any::<bool>().prop_map(Value::from),
        any::<i64>().prop_map(Value::from),
        any::<f64>().prop_map(Value::from),
        "[a-z_0-9]{0,12}".prop_map(Value::from),
    ];
    leaf.prop_recursive(3, 24, 6, |inner| {
        prop_oneof![
            prop::collection::vec(inner.clone(), 0..6).prop_map(Value::from),
            prop::collection::btree_map("[a-z_]{1,10}", inner, 0..6)
                .prop_map(|m| Value::Object(m.into_iter().collect())),
        ]
    })
}

fn field_name() -> impl Strategy<Value = String> {
    prop_oneof![
        4 => prop::sample::select(vec![
            "label", "profile", "frames", "duration", "fps", "units", "intensity", "output",
            "include_landmarks", "format", "precision", "interpolation",
        ])
        .prop_map(String::from),
        1 => "[a-z_]{1,10}",
    ]
}

fn neutral_value() -> impl Strategy<Value = serde_json::Value> {
    use serde_json::json;
    prop_oneof![
        prop::collection::vec(prop::collection::vec(any::<f32>(), 0..5), 0..40)
            .prop_map(|rows| json!({"vertices": rows})),
        obj_text().prop_map(|text| json!({"obj": text})),
        "[A-Za-z0-9+/=]{0,64}".prop_map(|b| json!({"vertices_b64": b})),
        json_value().prop_map(|v| json!({"vertices": v})),
        json_value(),
    ]
}

/// A request-like object: known and unknown fields with arbitrary values, maybe a neutral.
fn request_value() -> impl Strategy<Value = serde_json::Value> {
    (
        prop::collection::btree_map(field_name(), json_value(), 0..8),
        prop::option::of(neutral_value()),
    )
        .prop_map(|(fields, neutral)| {
            let mut object: serde_json::Map<String, serde_json::Value> =
                fields.into_iter().collect();
            if let Some(n) = neutral {
                object.insert("neutral".into(), n);
            }
            serde_json::Value::Object(object)
        })
}

/// A refusal is a 4xx; a 422 names its field.
fn check_refusal(error: &fc4dfs::server::ApiError) -> Result<(), TestCaseError> {
    prop_assert!(error.status.is_client_error(), "{error:?}");
    if error.status == 422 {
        prop_assert!(error.field.is_some(), "{error:?}");
    }
    prop_assert!(!error.message.is_empty());
    Ok(())
}

const MAX_VERTICES: usize = 16;

proptest! {
    #![proptest_config(config(256))]

    #[test]
    fn json_request_parser_never_panics_and_caps_the_neutral(
        value in request_value(),
        garble in prop::option::of((any::<prop::sample::Index>(), any::<u8>())),
    ) {
        let mut body = serde_json::to_vec(&value).unwrap();
        if let Some((at, byte)) = garble {
            let i = at.index(body.len());
            body[i] = byte;
        }
        for mode in [NeutralMode::Skip, NeutralMode::Read { max_vertices: MAX_VERTICES }] {
            let (result, largest) = largest_allocation(|| parse_generate_body(&body, mode));
            match &result {
                Ok(fields) => {
                    let n = fields.spec.neutral.as_ref().map_or(0, Vec::len);
                    prop_assert!(n <= MAX_VERTICES);
                }
                Err(error) => check_refusal(error)?,
            }
            // Nothing is sized from the input beyond the body itself (strings are copied once).
            prop_assert!(largest <= 2 * body.len() + SLACK, "{largest} bytes for {}", body.len());
        }
        let batch = serde_json::to_vec(&serde_json::json!({"requests": [value.clone(), value]})).unwrap();
        let (result, largest) = largest_allocation(|| parse_batch_body(&batch, 4, MAX_VERTICES));
        match &result {
            Ok(items) => {
                prop_assert_eq!(items.len(), 2);
                for item in items {
                    if let Err(e) = item {
                        check_refusal(e)?;
                    }
                }
            }
            Err(error) => check_refusal(error)?,
        }
        prop_assert!(largest <= 2 * batch.len() + SLACK);
    }

    #[test]
    fn raw_form_parser_never_panics(
        query in prop::collection::hash_map(field_name(), "[ -~]{0,12}", 0..8),
        body in prop::collection::vec(any::<u8>(), 0..120),
    ) {
        let query: HashMap<String, String> = query;
        match parse_raw_request(&query, &body) {
            Ok(fields) => {
                let n = fields.spec.neutral.as_ref().map_or(0, Vec::len);
                prop_assert_eq!(n * 12, body.len());
                for x in [fields.spec.fps, fields.spec.intensity, fields.spec.duration].into_iter().flatten() {
                    prop_assert!(x.is_finite(), "a non-finite query value was accepted");
                }
            }
            Err(error) => check_refusal(&error)?,
        }
    }
}

/// One random bundle (shipped topology, untrained networks), written once for the bundle cases.
fn bundle_dir() -> &'static std::path::Path {
    static DIR: std::sync::OnceLock<tempfile::TempDir> = std::sync::OnceLock::new();
    DIR.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let labels = vec!["high_smile".to_string(), "surprise".to_string()];
        fc4dfs::bundle::model::write_random_bundle(
            dir.path(),
            std::path::Path::new("models/default/topology.safetensors"),
            &labels,
            5,
        )
        .unwrap();
        dir
    })
    .path()
}

/// How a bundle file is damaged.
#[derive(Debug, Clone)]
enum Damage {
    Truncate(prop::sample::Index),
    Flip(prop::sample::Index, u8),
    /// Overwrite the first 8 bytes (a safetensors header length) with this.
    HeaderLength(u64),
    Replace(Vec<u8>),
}

fn damage() -> impl Strategy<Value = Damage> {
    prop_oneof![
        any::<prop::sample::Index>().prop_map(Damage::Truncate),
        (any::<prop::sample::Index>(), 1u8..=255).prop_map(|(i, x)| Damage::Flip(i, x)),
        prop_oneof![Just(u64::MAX), Just(1u64 << 40), 0u64..4096].prop_map(Damage::HeaderLength),
        json_value().prop_map(|v| Damage::Replace(serde_json::to_vec(&v).unwrap())),
    ]
}

fn apply(bytes: &mut Vec<u8>, damage: &Damage) {
    match damage {
        Damage::Truncate(at) => bytes.truncate(at.index(bytes.len().max(1))),
        Damage::Flip(at, x) => {
            if !bytes.is_empty() {
                let i = at.index(bytes.len());
                bytes[i] ^= x;
            }
        }
        Damage::HeaderLength(n) => {
            if bytes.len() >= 8 {
                bytes[..8].copy_from_slice(&n.to_le_bytes());
            }
        }
        Damage::Replace(new) => *bytes = new.clone(),
    }
}

proptest! {
    #![proptest_config(config(16))]

    #[test]
    fn bundle_loader_refuses_damaged_bundles_without_panicking(
        file in prop::sample::select(vec![
            "manifest.json", "topology.safetensors", "fc_lstm.safetensors", "fc_lstm.json",
            "miadnet.safetensors", "miadnet.json",
        ]),
        damage in damage(),
    ) {
        let source = bundle_dir();
        let copy = tempfile::tempdir().unwrap();
        for entry in std::fs::read_dir(source).unwrap() {
            let entry = entry.unwrap();
            std::fs::copy(entry.path(), copy.path().join(entry.file_name())).unwrap();
        }
        let path = copy.path().join(file);
        let mut bytes = std::fs::read(&path).unwrap();
        let size = bytes.len();
        apply(&mut bytes, &damage);
        let changed = bytes != std::fs::read(&path).unwrap();
        std::fs::write(&path, &bytes).unwrap();
        let total: usize = std::fs::read_dir(copy.path())
            .unwrap()
            .map(|e| e.unwrap().metadata().unwrap().len() as usize)
            .sum();
        let (result, largest) =
            largest_allocation(|| fc4dfs::bundle::model::ModelBundle::load(copy.path()));
        // The weights and topology are checked against the manifest's sha256: any change to
        // them is refused. (A JSON file may change into another valid one.)
        if changed && file.ends_with(".safetensors") {
            prop_assert!(result.is_err(), "a damaged {file} ({size} bytes) was accepted");
        }
        // Files are read whole, once; nothing is sized from a header beyond the files' bytes.
        prop_assert!(largest <= 4 * total + SLACK, "{largest} bytes for {total} bytes of bundle");
    }
}
