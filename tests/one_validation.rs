//! The server, the `generate` command and the pipeline refuse the same out-of-range request with
//! the same message and field: all three call the generation core's one validation.

mod common;

use fc4dfs::bundle::model::write_random_bundle;
use fc4dfs::core::{GenerateError, GenerateParams, Generator, OutputKind, Profile};
use fc4dfs::mesh::Mesh;
use fc4dfs::pipeline::BundleGenerator;
use fc4dfs::server::{self, AppState, ServerConfig};
use serde_json::{Value, json};
use std::path::Path;
use std::sync::Arc;

const TOPOLOGY: &str = "models/default/topology.safetensors";
const LABEL: &str = "high_smile";

/// One out-of-range request in the three forms.
struct Case {
    name: &'static str,
    field: &'static str,
    body: Value,
    args: Vec<String>,
    params: GenerateParams,
}

fn params(frames: usize) -> GenerateParams {
    GenerateParams {
        label: LABEL.into(),
        profile: Profile::Return,
        frames,
        fps: 30.0,
        neutral: None,
        intensity: 1.0,
        output: OutputKind::Positions,
        include_landmarks: false,
        controls: Default::default(),
    }
}

fn args(extra: &[&str]) -> Vec<String> {
    let mut a: Vec<String> = vec!["--label".into(), LABEL.into()];
    for (flag, default) in [("--frames", "5"), ("--fps", "30")] {
        if !extra.contains(&flag) {
            a.extend([flag.to_string(), default.to_string()]);
        }
    }
    a.extend(extra.iter().map(|s| s.to_string()));
    a
}

/// A neutral as the JSON body and the CLI get it: its vertices and its OBJ file.
struct NeutralCase<'a> {
    vertices: &'a [[f32; 3]],
    file: &'a Path,
}

fn cases(max_frames: usize, far: NeutralCase, shifted: NeutralCase) -> Vec<Case> {
    let (far_neutral, far_neutral_file) = (far.vertices, far.file);
    let too_many = max_frames + 1;
    let too_many_text = too_many.to_string();
    vec![
        Case {
            name: "intensity too high",
            field: "intensity",
            body: json!({"label": LABEL, "frames": 5, "fps": 30, "intensity": 2.5}),
            args: args(&["--intensity", "2.5"]),
            params: GenerateParams {
                intensity: 2.5,
                ..params(5)
            },
        },
        Case {
            name: "frames over the limit",
            field: "frames",
            body: json!({"label": LABEL, "frames": too_many, "fps": 30}),
            args: args(&["--frames", &too_many_text]),
            params: params(too_many),
        },
        Case {
            name: "fps out of range",
            field: "fps",
            body: json!({"label": LABEL, "frames": 5, "fps": 500}),
            args: args(&["--fps", "500"]),
            params: GenerateParams {
                fps: 500.0,
                ..params(5)
            },
        },
        Case {
            name: "a neutral far outside the template's scale",
            field: "neutral",
            body: json!({"label": LABEL, "frames": 5, "fps": 30, "neutral": {"vertices": far_neutral}}),
            args: args(&["--neutral", far_neutral_file.to_str().unwrap()]),
            params: GenerateParams {
                neutral: Some(far_neutral.to_vec()),
                ..params(5)
            },
        },
        Case {
            name: "a neutral whose centroid is far off the template's",
            field: "neutral",
            body: json!({"label": LABEL, "frames": 5, "fps": 30, "neutral": {"vertices": shifted.vertices}}),
            args: args(&["--neutral", shifted.file.to_str().unwrap()]),
            params: GenerateParams {
                neutral: Some(shifted.vertices.to_vec()),
                ..params(5)
            },
        },
        Case {
            name: "an unknown label",
            field: "label",
            body: json!({"label": "grin", "frames": 5, "fps": 30}),
            args: ["--label", "grin", "--frames", "5"]
                .iter()
                .map(|s| s.to_string())
                .collect(),
            params: GenerateParams {
                label: "grin".into(),
                ..params(5)
            },
        },
    ]
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn server_cli_and_pipeline_refuse_alike() {
    let tmp = tempfile::tempdir().unwrap();
    let bundle = tmp.path().join("bundle");
    let labels: Vec<String> = [LABEL, "surprise"].iter().map(|s| s.to_string()).collect();
    write_random_bundle(&bundle, Path::new(TOPOLOGY), &labels, 11).unwrap();
    let generator = Arc::new(BundleGenerator::load(&bundle).unwrap());
    let info = generator.info().clone();

    // A neutral ten times the template's size, as a file for the CLI and read back for the others.
    let template = generator.template();
    let far = Mesh::new(
        template
            .vertices
            .iter()
            .map(|v| v.map(|x| x * 10.0))
            .collect(),
        template.faces.clone(),
    );
    let far_file = tmp.path().join("far.obj");
    fc4dfs::mesh::write_mesh(&far_file, &far).unwrap();
    let far_neutral = fc4dfs::mesh::read_mesh(&far_file).unwrap().vertices;
    // The template's own size, moved sideways by one bounding-box diagonal.
    let diagonal = template.bbox_diagonal();
    let shifted = Mesh::new(
        template
            .vertices
            .iter()
            .map(|v| [v[0] + diagonal, v[1], v[2]])
            .collect(),
        template.faces.clone(),
    );
    let shifted_file = tmp.path().join("shifted.obj");
    fc4dfs::mesh::write_mesh(&shifted_file, &shifted).unwrap();
    let shifted_neutral = fc4dfs::mesh::read_mesh(&shifted_file).unwrap().vertices;

    // The server's own frame limit equals the model's, so the limit (and message) is the same.
    let config = ServerConfig {
        max_frames: info.max_frames,
        body_limit: 4 * 1024 * 1024,
        ..common::config()
    };
    let state = AppState::with_generator(config, generator.clone())
        .await
        .unwrap();
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let serving = tokio::spawn(server::serve(listener, state, async move {
        let _ = stopped.await;
    }));
    let client = reqwest::Client::new();

    let far = NeutralCase {
        vertices: &far_neutral,
        file: &far_file,
    };
    let shifted = NeutralCase {
        vertices: &shifted_neutral,
        file: &shifted_file,
    };
    for case in cases(info.max_frames, far, shifted) {
        // The pipeline: validate, and generate (which validates first).
        let want = generator.validate(&case.params).unwrap_err();
        let GenerateError::Validation { field, message } = want.clone() else {
            panic!("{}: not a validation error: {want}", case.name);
        };
        assert_eq!(field, case.field, "{}", case.name);
        let generated = generator
            .generate(&case.params, &mut |_| std::ops::ControlFlow::Continue(()))
            .unwrap_err();
        assert_eq!(generated, want, "{}", case.name);

        // The server: a 422 naming the same field with the same message.
        let response = client
            .post(format!("http://{addr}/v1/generate"))
            .json(&case.body)
            .send()
            .await
            .unwrap();
        let body: Value = response.json().await.unwrap();
        assert_eq!(
            body,
            json!({"error": {"type": "validation", "message": message, "field": field}}),
            "{}",
            case.name
        );

        // The CLI: status 1 and the same message as its one line.
        let out = tmp.path().join("out.glb");
        let mut argv = vec![
            "generate".to_string(),
            "--model".into(),
            bundle.to_str().unwrap().into(),
            "--out".into(),
            out.to_str().unwrap().into(),
        ];
        argv.extend(case.args.iter().cloned());
        let run = std::process::Command::new(env!("CARGO_BIN_EXE_fc4dfs"))
            .args(&argv)
            .output()
            .unwrap();
        assert_eq!(run.status.code(), Some(1), "{}", case.name);
        let stderr = String::from_utf8_lossy(&run.stderr);
        assert_eq!(
            stderr.trim_end(),
            format!("error: {message}"),
            "{}",
            case.name
        );
        assert!(!out.exists(), "{}", case.name);
    }
    let _ = stop.send(());
    serving.await.unwrap().unwrap();
}

/// The documents state the one set of limits: each figure below is built from the constants of
/// `core::validate` (and the bundle's manifest), so changing a limit fails here until the model
/// card and the API page say the same.
#[test]
fn the_documents_state_the_one_set_of_limits() {
    use fc4dfs::core::validate::{
        FPS_RANGE, INTENSITY_RANGE, MAX_CENTRE_OFFSET, MIN_FRAMES, SCALE_TOLERANCE,
    };
    let card = std::fs::read_to_string("models/default/MODEL_CARD.md").unwrap();
    let api = std::fs::read_to_string("docs/api.md").unwrap();
    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string("models/default/manifest.json").unwrap())
            .unwrap();
    let bundle_max = manifest["limits"]["max_frames"].as_u64().unwrap();
    let thousands = |n: u64| {
        let s = n.to_string();
        if s.len() > 3 {
            format!("{},{}", &s[..s.len() - 3], &s[s.len() - 3..])
        } else {
            s
        }
    };
    let card_says = [
        format!("({}–{} accepted)", INTENSITY_RANGE.0, INTENSITY_RANGE.1),
        format!("within {}×–{}×", 1.0 / SCALE_TOLERANCE, SCALE_TOLERANCE),
        format!("{}–{} fps", FPS_RANGE.0, FPS_RANGE.1),
        format!("{MIN_FRAMES} to {} frames", thousands(bundle_max)),
    ];
    for phrase in card_says {
        assert!(card.contains(&phrase), "MODEL_CARD.md lacks `{phrase}`");
    }
    let api_says = [
        format!(
            "`intensity`: {} to {}",
            INTENSITY_RANGE.0, INTENSITY_RANGE.1
        ),
        format!(
            "more than {}x or less than\n  {}x the template's",
            SCALE_TOLERANCE,
            1.0 / SCALE_TOLERANCE
        ),
        format!("`fps`: {} to {}", FPS_RANGE.0, FPS_RANGE.1),
        format!("`frames` ({MIN_FRAMES} up to"),
    ];
    for phrase in api_says {
        assert!(api.contains(&phrase), "docs/api.md lacks `{phrase}`");
    }
    assert_eq!(
        MAX_CENTRE_OFFSET, 0.5,
        "docs/api.md says `half the template's diagonal`"
    );
    assert!(api.contains("half the template's"));
}
