//! `neutral.mesh` over HTTP with the real bundle and the ICT face model: the answer is in the
//! mesh's topology and matches the library's fit and carry-back; the same character sent
//! again (even as PLY) costs no fit; a sphere is a 422 naming the residual, the coverage and the
//! landmarks, for streamed formats too; landmarks without a mesh are refused.

mod common;

use base64::Engine as _;
use fc4dfs::core::{GenerateParams, OutputKind, Profile};
use fc4dfs::face_model::{FaceModel, Region};
use fc4dfs::fit::synthetic::{Recipe, make};
use fc4dfs::fit::{FitModel, FitOptions, InputLimits, fit};
use fc4dfs::mesh::Mesh;
use fc4dfs::pipeline::BundleGenerator;
use fc4dfs::server::fitting::Fitting;
use fc4dfs::server::{AppState, ServerConfig};
use serde_json::{Value, json};
use std::sync::Arc;

struct Server {
    url: String,
    state: AppState,
    client: reqwest::Client,
    generator: Arc<BundleGenerator>,
    narrow: FaceModel,
    model: Arc<FitModel>,
}

async fn start() -> Option<Server> {
    let path = common::face_model_or_skip()?;
    let narrow = FaceModel::load(&path, Region::Narrow).unwrap();
    let model = Arc::new(FitModel::from_face_model(&narrow).unwrap());
    let generator =
        Arc::new(BundleGenerator::load(std::path::Path::new("models/default")).unwrap());
    let config = ServerConfig {
        workers: 2,
        ..ServerConfig::default()
    };
    let state = AppState::with_generator(config, generator.clone())
        .await
        .unwrap();
    state
        .install_fitting(Fitting::new(model.clone(), InputLimits::default(), 4))
        .unwrap();
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let url = format!("http://{}", listener.local_addr().unwrap());
    tokio::spawn(fc4dfs::server::serve(
        listener,
        state.clone(),
        std::future::pending(),
    ));
    Some(Server {
        url,
        state,
        client: reqwest::Client::new(),
        generator,
        narrow,
        model,
    })
}

impl Server {
    async fn post(&self, body: &Value) -> (u16, Value) {
        let response = self
            .client
            .post(format!("{}/v1/generate", self.url))
            .json(body)
            .send()
            .await
            .unwrap();
        let status = response.status().as_u16();
        let text = response.text().await.unwrap();
        (
            status,
            serde_json::from_str(&text).unwrap_or(Value::String(text)),
        )
    }
}

fn user_face(narrow: &FaceModel) -> Mesh {
    let c = narrow.sample_identity(11, 21);
    let face = Mesh::new(
        narrow.identity_neutral(&c).unwrap(),
        narrow.neutral.faces.clone(),
    );
    let recipe = Recipe {
        trim_rings: 3,
        split: 1,
        scale: (0.1, 10.0),
        max_yaw_degrees: 20.0,
        translation: 5.0,
        seed: 21,
    };
    make(&face, &recipe).mesh
}

fn request(mesh: Value, format: &str) -> Value {
    json!({"label": "mouth_open", "profile": "hold", "frames": 3, "output": "displacements",
           "format": format, "neutral": {"mesh": mesh}})
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_mesh_of_another_topology_is_fitted_once_and_answered_in_its_topology() {
    let Some(server) = start().await else { return };
    let mesh = user_face(&server.narrow);
    let obj = fc4dfs::mesh::obj::obj_string(&mesh).unwrap();
    let (status, body) = server.post(&request(json!({"obj": obj}), "json")).await;
    assert_eq!(status, 200, "{body}");
    assert_eq!(body["header"]["vertex_count"], mesh.vertices.len());
    let frames = body["frames"].as_array().unwrap();
    assert_eq!(frames.len(), 3);
    // The library's fit and carry-back give the same numbers.
    let fitted = fit(&server.model, &mesh, None, &FitOptions::default()).unwrap();
    let params = GenerateParams {
        label: "mouth_open".into(),
        profile: Profile::Hold,
        frames: 3,
        fps: 30.0,
        neutral: Some(fitted.neutral.clone()),
        intensity: 1.0,
        output: OutputKind::Displacements,
        include_landmarks: false,
        controls: Default::default(),
    };
    let local = server.generator.generate_all(&params).unwrap();
    let want = fitted.carry_frame(&mesh.vertices, &local[2], OutputKind::Displacements);
    let got = frames[2]["values"].as_array().unwrap();
    assert_eq!(got.len(), mesh.vertices.len());
    let mut moved = 0;
    for (g, w) in got.iter().zip(&want.values) {
        for k in 0..3 {
            let g = g[k].as_f64().unwrap() as f32;
            assert!(
                (g - w[k]).abs() <= 1e-4 * (1.0 + w[k].abs()),
                "{g} vs {}",
                w[k]
            );
        }
        moved += usize::from(w.iter().any(|x| x.abs() > 1e-3));
    }
    assert!(
        moved > mesh.vertices.len() / 10,
        "mouth_open moves the face: {moved}"
    );
    assert_eq!(server.state.fit_counts(), (1, 1));
    // Again, as OBJ and as PLY: the same geometry, no new fit.
    let (status, _) = server.post(&request(json!({"obj": obj}), "ndjson")).await;
    assert_eq!(status, 200);
    let ply = fc4dfs::mesh::ply::ply_bytes(&mesh, Default::default()).unwrap();
    let b64 = base64::engine::general_purpose::STANDARD.encode(ply);
    let (status, body) = server.post(&request(json!({"ply_b64": b64}), "json")).await;
    assert_eq!(status, 200, "{body}");
    assert_eq!(server.state.fit_counts(), (1, 1));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn no_face_is_a_422_with_the_residual_and_landmarks_need_a_mesh() {
    let Some(server) = start().await else { return };
    let centre = server.narrow.neutral.vertices[server.model.landmarks[30] as usize];
    let ball = sphere(9.0, centre);
    let obj = fc4dfs::mesh::obj::obj_string(&ball).unwrap();
    for format in ["json", "ndjson", "fc4d"] {
        let (status, body) = server.post(&request(json!({"obj": obj}), format)).await;
        assert_eq!(status, 422, "{format}: {body}");
        assert_eq!(body["error"]["field"], "neutral.mesh");
        let message = body["error"]["message"].as_str().unwrap();
        for word in ["residual", "coverage", "landmarks"] {
            assert!(message.contains(word), "{message}");
        }
    }
    let mut bare = request(json!({"obj": obj}), "json");
    bare["neutral"] = Value::Null;
    bare["landmarks"] = json!([[0, 0, 0]]);
    let (status, body) = server.post(&bare).await;
    assert_eq!(
        (status, &body["error"]["field"]),
        (422, &json!("landmarks")),
        "{body}"
    );
    let mut short = request(json!({"obj": obj}), "json");
    short["landmarks"] = json!([[0, 0, 0]]);
    let (status, body) = server.post(&short).await;
    assert_eq!(
        (status, &body["error"]["field"]),
        (422, &json!("landmarks")),
        "{body}"
    );
    let (status, body) = server.post(&request(json!({"stl": "x"}), "json")).await;
    assert_eq!(
        (status, &body["error"]["field"]),
        (422, &json!("neutral.mesh")),
        "{body}"
    );
}

fn sphere(radius: f32, centre: [f32; 3]) -> Mesh {
    let rings = 30;
    let seg = 2 * rings;
    let mut vertices = Vec::new();
    for i in 0..=rings {
        let theta = std::f32::consts::PI * i as f32 / rings as f32;
        for j in 0..seg {
            let phi = 2.0 * std::f32::consts::PI * j as f32 / seg as f32;
            vertices.push([
                centre[0] + radius * theta.sin() * phi.cos(),
                centre[1] + radius * theta.cos(),
                centre[2] + radius * theta.sin() * phi.sin(),
            ]);
        }
    }
    let id = |i: usize, j: usize| (i * seg + j % seg) as u32;
    let mut faces = Vec::new();
    for i in 0..rings {
        for j in 0..seg {
            faces.push([id(i, j), id(i + 1, j), id(i + 1, j + 1)]);
            faces.push([id(i, j), id(i + 1, j + 1), id(i, j + 1)]);
        }
    }
    Mesh::new(vertices, faces)
}
