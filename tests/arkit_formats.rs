//! The ARKit outputs of the shipped bundle over the real server, read back by real parsers: the
//! `arkit` JSON against the OpenAPI schema, Live Link Face's CSV column by column, the rig GLB with
//! the `gltf` crate (and the Khronos validator when `FC4DFS_GLTF_VALIDATOR` is set), the NDJSON
//! curve lines, batch items, and `/v1/model`'s rigs.

mod common;

use common::khronos_validate;
use fc4dfs::arkit::ARKIT_NAMES;
use fc4dfs::export::arkit::parse_timecode;
use fc4dfs::pipeline::BundleGenerator;
use fc4dfs::server::{self, AppState, ServerConfig};
use serde_json::{Value, json};
use std::net::SocketAddr;
use std::sync::{Arc, OnceLock};
use std::time::Duration;

fn generator() -> Arc<BundleGenerator> {
    static GEN: OnceLock<Arc<BundleGenerator>> = OnceLock::new();
    GEN.get_or_init(|| {
        Arc::new(BundleGenerator::load(std::path::Path::new("models/default")).unwrap())
    })
    .clone()
}

async fn start() -> (SocketAddr, tokio::sync::oneshot::Sender<()>) {
    let config = ServerConfig {
        queue_depth: 8,
        max_concurrent: 8,
        max_frames: 240,
        max_batch_items: 4,
        body_limit: 4 * 1024 * 1024,
        request_timeout: Duration::from_secs(120),
        drain_grace: Duration::from_secs(5),
        response_budget: 256 * 1024 * 1024,
        ..common::config()
    };
    let state = AppState::with_generator(config, generator()).await.unwrap();
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let (tx, rx) = tokio::sync::oneshot::channel::<()>();
    tokio::spawn(server::serve(listener, state, async move {
        let _ = rx.await;
    }));
    (addr, tx)
}

async fn post(addr: SocketAddr, path: &str, body: Value) -> reqwest::Response {
    reqwest::Client::new()
        .post(format!("http://{addr}{path}"))
        .json(&body)
        .send()
        .await
        .unwrap()
}

/// Check `value` against the OpenAPI component `name`: its required properties are there, with
/// the declared JSON types (arrays' item types one level down).
fn check_schema(spec: &Value, name: &str, value: &Value) {
    let schema = &spec["components"]["schemas"][name];
    let required = schema["required"]
        .as_array()
        .unwrap_or_else(|| panic!("{name} has no required list"));
    for prop in required {
        let prop = prop.as_str().unwrap();
        let got = value
            .get(prop)
            .unwrap_or_else(|| panic!("{name}.{prop} missing"));
        let declared = &schema["properties"][prop];
        let kind = declared["type"].as_str().unwrap_or("");
        let ok = match kind {
            "array" => got.is_array(),
            "number" => got.is_number(),
            "integer" => got.is_u64() || got.is_i64(),
            "string" => got.is_string(),
            "" => true,
            other => panic!("{name}.{prop}: unhandled type {other}"),
        };
        assert!(ok, "{name}.{prop} is not {kind}: {got}");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn arkit_formats_read_back() {
    let (addr, _stop) = start().await;
    let spec: Value = serde_json::from_str(fc4dfs::server::openapi::spec_json()).unwrap();
    let model: Value = reqwest::get(format!("http://{addr}/v1/model"))
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    let rigs = model["rigs"].as_array().unwrap();
    let arkit = rigs
        .iter()
        .find(|r| r["name"] == "arkit")
        .expect("the bundle has an arkit rig");
    let names: Vec<&str> = arkit["names"]
        .as_array()
        .unwrap()
        .iter()
        .map(|n| n.as_str().unwrap())
        .collect();
    assert_eq!(names, ARKIT_NAMES);
    for f in ["arkit", "livelink-csv"] {
        assert!(
            model["formats"].as_array().unwrap().contains(&json!(f)),
            "{f} not listed"
        );
    }

    // arkit JSON, checked against the OpenAPI schema
    let resp = post(
        addr,
        "/v1/generate",
        json!({"label": "high_smile", "frames": 30, "fps": 30, "format": "arkit"}),
    )
    .await;
    assert_eq!(resp.status(), 200);
    assert_eq!(resp.headers()["content-type"], "application/json");
    let doc: Value = resp.json().await.unwrap();
    check_schema(&spec, "ArkitDocument", &doc);
    let frames = doc["frames"].as_array().unwrap();
    assert_eq!(frames.len(), 30);
    assert_eq!(doc["names"].as_array().unwrap().len(), 52);
    for w in frames.iter().flat_map(|f| f.as_array().unwrap()) {
        let w = w.as_f64().unwrap();
        assert!((0.0..=1.0).contains(&w), "{w}");
    }
    let residual: Vec<f64> = doc["residual_mm"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r.as_f64().unwrap())
        .collect();
    assert_eq!(residual.len(), 30);
    assert!(
        residual[0] < 1e-3,
        "frame 0 is the neutral: {}",
        residual[0]
    );
    let smile = ARKIT_NAMES
        .iter()
        .position(|n| *n == "mouthSmileLeft")
        .unwrap();
    let peak = frames
        .iter()
        .map(|f| f[smile].as_f64().unwrap())
        .fold(0.0, f64::max);
    assert!(
        peak > 0.2,
        "a high smile smiles: mouthSmileLeft peaks at {peak}"
    );

    // Live Link Face CSV
    let resp = post(
        addr,
        "/v1/generate",
        json!({"label": "surprise", "frames": 40, "fps": 60, "format": "livelink-csv"}),
    )
    .await;
    assert_eq!(resp.status(), 200);
    assert_eq!(resp.headers()["content-type"], "text/csv");
    let csv = resp.text().await.unwrap();
    let rows: Vec<Vec<&str>> = csv.lines().map(|l| l.split(',').collect()).collect();
    assert_eq!(rows.len(), 41);
    let header = &rows[0];
    assert_eq!(header.len(), 63);
    assert_eq!(header[0], "Timecode");
    assert_eq!(header[1], "BlendShapeCount");
    for (j, name) in ARKIT_NAMES.iter().enumerate() {
        assert_eq!(header[2 + j], fc4dfs::arkit::pascal_case(name));
    }
    assert_eq!(&header[54..], fc4dfs::arkit::LIVE_LINK_ROTATIONS);
    let mut last = -1.0;
    for row in &rows[1..] {
        assert_eq!(row.len(), 63);
        assert_eq!(row[1], "61");
        let at = parse_timecode(row[0], 60.0).unwrap();
        assert!(
            (at - last - 1.0).abs() < 1e-6,
            "timecodes step one frame: {last} -> {at}"
        );
        last = at;
        for w in &row[2..54] {
            let w: f64 = w.parse().unwrap();
            assert!((0.0..=1.0).contains(&w));
        }
        assert!(row[54..].iter().all(|r| *r == "0"));
    }

    // the rig GLB: 52 named targets, one weights animation; size barely grows with frames
    let mut sizes = Vec::new();
    for n in [10, 60] {
        let resp = post(
            addr,
            "/v1/generate",
            json!({"label": "happy", "frames": n, "fps": 30, "format": "glb", "rig": "arkit"}),
        )
        .await;
        assert_eq!(resp.status(), 200);
        let bytes = resp.bytes().await.unwrap().to_vec();
        let (doc, buffers, _) = gltf::import_slice(&bytes).unwrap();
        let mesh = doc.meshes().next().unwrap();
        let extras: Value = serde_json::from_str(mesh.extras().as_ref().unwrap().get()).unwrap();
        let target_names: Vec<&str> = extras["targetNames"]
            .as_array()
            .unwrap()
            .iter()
            .map(|n| n.as_str().unwrap())
            .collect();
        assert_eq!(target_names, ARKIT_NAMES);
        let prim = mesh.primitives().next().unwrap();
        assert_eq!(prim.morph_targets().count(), 52);
        let reader = prim.reader(|b| Some(&buffers[b.index()]));
        let targets: Vec<Vec<[f32; 3]>> = reader
            .read_morph_targets()
            .map(|(p, _, _)| p.unwrap().collect())
            .collect();
        let jaw = ARKIT_NAMES.iter().position(|n| *n == "jawOpen").unwrap();
        let want = generator().arkit().unwrap().template_rig().shape(jaw);
        let largest = want
            .iter()
            .map(|v| v.iter().map(|x| x * x).sum::<f32>().sqrt())
            .fold(0.0, f32::max);
        let worst = targets[jaw]
            .iter()
            .zip(&want)
            .map(|(a, b)| (0..3).map(|c| (a[c] - b[c]).abs()).fold(0.0, f32::max))
            .fold(0.0, f32::max);
        assert!(
            worst <= fc4dfs::export::glb::SPARSE_TOLERANCE * largest,
            "the jawOpen target reads back within the sparse tolerance: {worst} of {largest}"
        );
        let blink = ARKIT_NAMES
            .iter()
            .position(|n| *n == "eyeBlinkLeft")
            .unwrap();
        let want = generator().arkit().unwrap().template_rig().shape(blink);
        let worst = targets[blink]
            .iter()
            .zip(&want)
            .map(|(a, b)| (0..3).map(|c| (a[c] - b[c]).abs()).fold(0.0, f32::max))
            .fold(0.0, f32::max);
        assert!(worst < 1e-3, "eyeBlinkLeft reads back: {worst}");
        assert!(
            targets[51].iter().all(|p| *p == [0.0; 3]),
            "tongueOut has no shape"
        );
        let anim = doc.animations().next().unwrap();
        let channel = anim.channels().next().unwrap();
        let r = channel.reader(|b| Some(&buffers[b.index()]));
        let keys: Vec<f32> = r.read_inputs().unwrap().collect();
        assert_eq!(keys.len(), n);
        match r.read_outputs().unwrap() {
            gltf::animation::util::ReadOutputs::MorphTargetWeights(w) => {
                assert_eq!(w.into_f32().count(), n * 52)
            }
            _ => panic!("not a weights channel"),
        }
        khronos_validate(&bytes);
        sizes.push(bytes.len());
    }
    let growth = sizes[1] - sizes[0];
    assert!(
        growth <= 50 * 53 * 4 + 64,
        "50 more frames grew the GLB by {growth} bytes"
    );

    // NDJSON curves stream: header, one line per frame, done
    let resp = post(
        addr,
        "/v1/generate",
        json!({"label": "anger", "frames": 12, "fps": 24, "format": "ndjson", "rig": "arkit"}),
    )
    .await;
    assert_eq!(resp.status(), 200);
    let text = resp.text().await.unwrap();
    let lines: Vec<Value> = text
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), 14);
    check_schema(&spec, "CurveHeader", &lines[0]);
    for (i, line) in lines[1..13].iter().enumerate() {
        check_schema(&spec, "CurveLine", line);
        assert_eq!(line["frame"], json!(i));
        assert_eq!(line["weights"].as_array().unwrap().len(), 52);
    }
    assert_eq!(lines[13]["done"], json!(true));

    // batch: an arkit document, a CSV string, and a refused fc4d item
    let resp = post(
        addr,
        "/v1/batch",
        json!({"requests": [
            {"label": "sad", "frames": 8, "format": "arkit"},
            {"label": "sad", "frames": 8, "format": "livelink-csv"},
            {"label": "sad", "frames": 8, "format": "fc4d"},
        ]}),
    )
    .await;
    assert_eq!(resp.status(), 200);
    let text = resp.text().await.unwrap();
    let mut items: Vec<Value> = text
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    items.sort_by_key(|v| v["index"].as_u64());
    assert_eq!(items[0]["result"]["frames"].as_array().unwrap().len(), 8);
    assert!(
        items[1]["result"]
            .as_str()
            .unwrap()
            .starts_with("Timecode,BlendShapeCount,EyeBlinkLeft")
    );
    assert_eq!(items[2]["ok"], json!(false));

    // refusals name the field
    for body in [
        json!({"label": "sad", "frames": 8, "format": "fc4d", "rig": "arkit"}),
        json!({"label": "sad", "frames": 8, "format": "arkit", "rig": "vertex"}),
        json!({"label": "sad", "frames": 8, "rig": "blendshapes"}),
    ] {
        let resp = post(addr, "/v1/generate", body.clone()).await;
        assert_eq!(resp.status(), 422, "{body}");
        let err: Value = resp.json().await.unwrap();
        assert_eq!(err["error"]["field"], json!("rig"), "{body}: {err}");
    }
}
