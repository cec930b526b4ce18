//! `fc4dfs export onnx` on the shipped bundle: the three files decode back (prost, the same
//! hand-written onnx.proto messages) to IR 8 / opset 17 models of the default domain, use only
//! the allowed operators, name the documented inputs and outputs with their shapes, are
//! well-formed (every node input defined before use, every initializer's bytes fit its shape),
//! and embed the bundle's weights as they are; the step graph takes label weights, controls and
//! progress and carries the control statistics in its metadata; the reference holds a mix,
//! controls and a warped timing. ONNX Runtime's agreement with Candle is
//! `scripts/onnx_check.py` (CI).

use fc4dfs::bundle::model::ModelBundle;
use fc4dfs::core::Profile;
use fc4dfs::export::onnx::proto::{
    DATA_TYPE_FLOAT, DATA_TYPE_INT64, GraphProto, ModelProto, ValueInfoProto, tensor_shape_proto,
    type_proto,
};
use fc4dfs::export::onnx::{
    ALLOWED_OPS, CONTROLS_METADATA_KEY, DECODER_FILE, ENCODER_FILE, IR_VERSION, LSTM_STEP_FILE,
    OPSET, PRIOR_MOVED_TEMPLATE_FILE, export_bundle,
};
use prost::Message;
use std::collections::HashSet;
use std::path::Path;
use std::process::Command;

const BUNDLE: &str = "models/default";

fn load(dir: &Path, file: &str) -> ModelProto {
    let bytes = std::fs::read(dir.join(file)).unwrap();
    ModelProto::decode(bytes.as_slice()).unwrap_or_else(|e| panic!("{file}: {e}"))
}

/// `name: [dims]` with named dimensions as their names.
fn signature(values: &[ValueInfoProto]) -> Vec<String> {
    values
        .iter()
        .map(|v| {
            let Some(type_proto::Value::TensorType(t)) =
                v.r#type.as_ref().and_then(|t| t.value.clone())
            else {
                panic!("{} has no tensor type", v.name);
            };
            let elem = match t.elem_type {
                DATA_TYPE_FLOAT => "f32",
                DATA_TYPE_INT64 => "i64",
                other => panic!("{}: element type {other}", v.name),
            };
            let dims: Vec<String> = t
                .shape
                .unwrap()
                .dim
                .iter()
                .map(|d| match d.value.clone().unwrap() {
                    tensor_shape_proto::dimension::Value::DimValue(n) => n.to_string(),
                    tensor_shape_proto::dimension::Value::DimParam(s) => s,
                })
                .collect();
            format!("{}: {elem}[{}]", v.name, dims.join(","))
        })
        .collect()
}

/// Every node reads only graph inputs, initializers or earlier outputs; initializers fit.
fn assert_well_formed(file: &str, g: &GraphProto) {
    let mut defined: HashSet<&str> = g.input.iter().map(|v| v.name.as_str()).collect();
    for t in &g.initializer {
        let count: i64 = t.dims.iter().product();
        let width = match t.data_type {
            DATA_TYPE_FLOAT => 4,
            DATA_TYPE_INT64 => 8,
            other => panic!("{file}: initializer {} of type {other}", t.name),
        };
        assert_eq!(t.raw_data.len() as i64, count * width, "{file}: {}", t.name);
        assert!(defined.insert(&t.name), "{file}: {} defined twice", t.name);
    }
    for node in &g.node {
        assert!(
            node.domain.is_empty(),
            "{file}: custom domain {}",
            node.domain
        );
        assert!(
            ALLOWED_OPS.contains(&node.op_type.as_str()),
            "{file}: operator {} is not allowed",
            node.op_type
        );
        for input in &node.input {
            assert!(
                defined.contains(input.as_str()),
                "{file}: {input} read before it exists"
            );
        }
        for output in &node.output {
            assert!(defined.insert(output), "{file}: {output} written twice");
        }
    }
    for out in &g.output {
        assert!(
            defined.contains(out.name.as_str()),
            "{file}: output {} never written",
            out.name
        );
    }
}

fn floats(raw: &[u8]) -> Vec<f32> {
    raw.chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect()
}

#[test]
fn shipped_bundle_exports_three_plain_opset17_graphs() {
    let bundle = ModelBundle::load(Path::new(BUNDLE)).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let written = export_bundle(&bundle, dir.path()).unwrap();
    assert_eq!(written.len(), 3);

    let v = bundle.topology.template.vertices.len().to_string();
    let expected: [(&str, &[String], &[String]); 3] = [
        (
            ENCODER_FILE,
            &[format!("neutral: f32[{v},3]")],
            &[
                "lm0: f32[1,68,3]".into(),
                format!("identity_skip_0: f32[1,{v},16]"),
                "identity_skip_1: f32[1,1677,32]".into(),
                "identity_keys_2: f32[1,420,32]".into(),
                "identity_keys_3: f32[1,105,64]".into(),
                "identity_keys_4: f32[1,27,128]".into(),
            ],
        ),
        (
            DECODER_FILE,
            &[
                "delta_lm: f32[frames,68,3]".into(),
                "lm0: f32[1,68,3]".into(),
                format!("identity_skip_0: f32[1,{v},16]"),
                "identity_skip_1: f32[1,1677,32]".into(),
                "identity_keys_2: f32[1,420,32]".into(),
                "identity_keys_3: f32[1,105,64]".into(),
                "identity_keys_4: f32[1,27,128]".into(),
                format!(
                    "prior_moved_basis: f32[100,{}]",
                    3 * bundle.topology.template.vertices.len()
                ),
                format!(
                    "prior_moved_mean: f32[1,{}]",
                    3 * bundle.topology.template.vertices.len()
                ),
            ],
            &[format!("displacement: f32[frames,{v},3]")],
        ),
        (
            LSTM_STEP_FILE,
            &[
                "lm0: f32[batch,68,3]".into(),
                "lm_prev: f32[batch,68,3]".into(),
                "h: f32[1,batch,128]".into(),
                "c: f32[1,batch,128]".into(),
                "label_weights: f32[batch,18]".into(),
                "profile: i64[batch]".into(),
                "controls: f32[batch,5]".into(),
                "progress: f32[batch,3]".into(),
            ],
            &[
                "lm: f32[batch,68,3]".into(),
                "h_out: f32[1,batch,128]".into(),
                "c_out: f32[1,batch,128]".into(),
            ],
        ),
    ];
    for (file, inputs, outputs) in expected {
        let model = load(dir.path(), file);
        assert_eq!(model.ir_version, IR_VERSION, "{file}");
        assert_eq!(model.opset_import.len(), 1, "{file}");
        assert_eq!(
            (
                model.opset_import[0].domain.as_str(),
                model.opset_import[0].version
            ),
            ("", OPSET),
            "{file}"
        );
        let g = model.graph.as_ref().unwrap();
        assert_eq!(signature(&g.input), inputs, "{file} inputs");
        assert_eq!(signature(&g.output), outputs, "{file} outputs");
        assert_well_formed(file, g);
        let meta = |k: &str| {
            model
                .metadata_props
                .iter()
                .find(|e| e.key == k)
                .map(|e| e.value.clone())
        };
        assert_eq!(meta("fc4dfs.units").as_deref(), Some("cm"), "{file}");
        assert_eq!(
            meta("fc4dfs.normalizer.scale"),
            Some(bundle.normalizer.scale.to_string()),
            "{file}"
        );
        // the control statistics ride with the step graph only
        assert_eq!(
            meta(CONTROLS_METADATA_KEY).is_some(),
            file == LSTM_STEP_FILE,
            "{file}"
        );
    }

    // the decoder holds the attention of levels 2-4 and the linear prior, weights as shipped
    let decoder = load(dir.path(), DECODER_FILE);
    let g = decoder.graph.unwrap();
    let ops: Vec<&str> = g.node.iter().map(|n| n.op_type.as_str()).collect();
    assert_eq!(ops.iter().filter(|o| **o == "Softmax").count(), 3);
    let basis = g
        .initializer
        .iter()
        .find(|t| t.name == "prior.basis")
        .unwrap();
    assert_eq!(
        basis.dims,
        vec![100, 3 * bundle.topology.template.vertices.len() as i64]
    );
    let shipped = candle_core::safetensors::load(
        Path::new(BUNDLE).join("miadnet.safetensors"),
        &candle_core::Device::Cpu,
    )
    .unwrap();
    let want = shipped["prior.basis"]
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    assert_eq!(floats(&basis.raw_data), want);

    // the shipped prior's transferred share: its template directions beside the graphs, the
    // same values Candle carries onto the template (blend included)
    let moved = std::fs::read(dir.path().join(PRIOR_MOVED_TEMPLATE_FILE)).unwrap();
    let fc4dfs::bundle::model::Decoder::Miad(miad) = &bundle.decoder else {
        panic!("the shipped decoder is a MIADNet");
    };
    let template = &bundle.topology.template.vertices;
    let neutral = candle_core::Tensor::from_vec(
        bundle.normalizer.normalize_flat(template),
        (1, template.len(), 3),
        &candle_core::Device::Cpu,
    )
    .unwrap();
    let want = miad.prior_only().unwrap().moved(&neutral).unwrap().unwrap();
    assert_eq!(want.dims(), &[101, 3 * template.len()]);
    assert_eq!(
        floats(&moved),
        want.flatten_all().unwrap().to_vec1::<f32>().unwrap()
    );
}

#[test]
fn step_metadata_holds_the_control_statistics_an_engine_normalises_by() {
    let bundle = ModelBundle::load(Path::new(BUNDLE)).unwrap();
    let stats = bundle
        .landmarks
        .config()
        .controls
        .clone()
        .expect("the shipped generator is conditioned on controls");
    let dir = tempfile::tempdir().unwrap();
    export_bundle(&bundle, dir.path()).unwrap();
    let model = load(dir.path(), LSTM_STEP_FILE);
    let entry = model
        .metadata_props
        .iter()
        .find(|e| e.key == CONTROLS_METADATA_KEY)
        .unwrap();
    let v: serde_json::Value = serde_json::from_str(&entry.value).unwrap();
    assert_eq!(
        v["order"],
        serde_json::json!(["onset", "apex", "offset", "asymmetry", "intensity"])
    );
    assert_eq!(v["profiles"], serde_json::json!(["return", "hold"]));
    let rows = |key: &str| -> Vec<Vec<f32>> { serde_json::from_value(v[key].clone()).unwrap() };
    assert_eq!(rows("mean"), stats.mean.map(Vec::from).to_vec());
    assert_eq!(rows("min"), stats.min.map(Vec::from).to_vec());
    assert_eq!(rows("max"), stats.max.map(Vec::from).to_vec());
    let scale: Vec<f32> = serde_json::from_value(v["scale"].clone()).unwrap();
    assert_eq!(scale, stats.scale.to_vec());
    // what docs/onnx.md tells an engine: (c - mean[profile]) / scale, zeros at the mean
    let hold = Profile::Hold;
    let c = stats.mean_controls(hold);
    let z: Vec<f32> = c
        .to_array()
        .iter()
        .enumerate()
        .map(|(j, x)| (x - rows("mean")[hold.index()][j]) / scale[j])
        .collect();
    assert_eq!(z, stats.normalise(hold, &c).to_vec());
    // the label embedding is a MatMul of the label weights, no Gather of an index
    let g = model.graph.unwrap();
    assert!(
        g.node.iter().any(|n| n.op_type == "MatMul"
            && n.input.first().map(String::as_str) == Some("label_weights"))
    );
}

#[test]
fn cli_writes_a_neutrals_transferred_prior_directions_and_refuses_a_wrong_mesh() {
    let bundle = ModelBundle::load(Path::new(BUNDLE)).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let mut face = bundle.topology.template.clone();
    for p in &mut face.vertices {
        *p = [1.15 * p[0], 0.95 * p[1] + 0.1 * p[0], p[2]];
    }
    let obj = dir.path().join("wide.obj");
    fc4dfs::mesh::io::write_mesh(&obj, &face).unwrap();
    let run = |mesh: &Path, out: &Path| {
        Command::new(env!("CARGO_BIN_EXE_fc4dfs"))
            .args(["export", "onnx", "--bundle", BUNDLE, "--out"])
            .arg(out)
            .arg("--neutral")
            .arg(mesh)
            .env("FC4DFS_LOG", "warn")
            .output()
            .unwrap()
    };
    let out = dir.path().join("onnx");
    let output = run(&obj, &out);
    assert!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
    let own = std::fs::read(out.join("prior_moved.f32")).unwrap();
    let template = std::fs::read(out.join(PRIOR_MOVED_TEMPLATE_FILE)).unwrap();
    assert_eq!(own.len(), template.len());
    assert_eq!(own.len(), 4 * 101 * 3 * face.vertices.len());
    // the wider face gets its own directions
    let (a, b) = (floats(&own), floats(&template));
    let moved = a
        .iter()
        .zip(&b)
        .map(|(x, y)| (x - y).abs())
        .fold(0f32, f32::max);
    assert!(moved > 1e-3, "{moved}");
    // a mesh of another vertex count is refused with a message
    face.vertices.pop();
    face.faces
        .retain(|f| f.iter().all(|&i| (i as usize) < face.vertices.len()));
    let short = dir.path().join("short.obj");
    fc4dfs::mesh::io::write_mesh(&short, &face).unwrap();
    let output = run(&short, &dir.path().join("onnx2"));
    assert!(!output.status.success());
    let err = String::from_utf8_lossy(&output.stderr);
    assert!(err.contains("template vertex order"), "{err}");
}

#[test]
fn cli_writes_the_graphs_and_the_reference() {
    let dir = tempfile::tempdir().unwrap();
    let output = Command::new(env!("CARGO_BIN_EXE_fc4dfs"))
        .args([
            "export",
            "onnx",
            "--bundle",
            BUNDLE,
            "--with-reference",
            "--out",
        ])
        .arg(dir.path())
        .env("FC4DFS_LOG", "warn")
        .output()
        .unwrap();
    assert!(
        output.status.success(),
        "export failed: {}",
        String::from_utf8_lossy(&output.stderr)
    );
    let stdout = String::from_utf8(output.stdout).unwrap();
    for file in [
        ENCODER_FILE,
        DECODER_FILE,
        LSTM_STEP_FILE,
        "reference.safetensors",
    ] {
        assert!(dir.path().join(file).is_file(), "{file} missing");
        assert!(stdout.contains(file), "stdout names {file}: {stdout}");
    }
    let bytes = std::fs::read(dir.path().join("reference.safetensors")).unwrap();
    let reference = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let names: HashSet<String> = reference.names().into_iter().map(String::from).collect();
    for case in ["template", "random"] {
        for key in [
            "encoder.{c}.in.neutral",
            "encoder.{c}.out.identity_keys_4",
            "decoder.{c}.in.delta_lm",
            "decoder.{c}.in.prior_moved_basis",
            "decoder.{c}.in.prior_moved_mean",
            "decoder.{c}.out.displacement",
            "fc_lstm_step.{c}.in.label_weights",
            "fc_lstm_step.{c}.in.progress",
            "fc_lstm_step.{c}.in.controls",
            "fc_lstm_step.{c}.in.controls_raw",
            "fc_lstm_step.{c}.out.lm_steps",
        ] {
            let key = key.replace("{c}", case);
            assert!(names.contains(&key), "reference lacks {key}");
        }
    }
    let shape = |key: &str| reference.tensor(key).unwrap().shape().to_vec();
    assert_eq!(shape("fc_lstm_step.random.out.lm_steps"), [3, 4, 68, 3]);
    assert_eq!(shape("fc_lstm_step.random.in.progress"), [29, 4, 3]);
    assert_eq!(shape("fc_lstm_step.random.in.label_weights"), [4, 18]);
    assert_eq!(shape("fc_lstm_step.random.in.controls"), [4, 5]);
    // the short case: 4 frames, its 3 steps the whole (warped) sequence
    assert_eq!(shape("fc_lstm_step.short.out.lm_steps"), [3, 2, 68, 3]);
    assert_eq!(shape("fc_lstm_step.short.in.progress"), [3, 2, 3]);
    let f32s = |key: &str| -> Vec<f32> {
        reference
            .tensor(key)
            .unwrap()
            .data()
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect()
    };
    // random: a two-label mix, non-zero controls and a warped (non-identity) progress
    let weights = f32s("fc_lstm_step.random.in.label_weights");
    assert!(
        weights
            .chunks(18)
            .any(|w| w.iter().filter(|x| **x > 0.0).count() == 2)
    );
    for w in weights.chunks(18) {
        assert!((w.iter().sum::<f32>() - 1.0).abs() < 1e-6);
    }
    let controls = f32s("fc_lstm_step.random.in.controls");
    assert!(controls[..5].iter().all(|x| *x == 0.0), "row 0: the mean");
    assert!(controls[5..].iter().any(|x| x.abs() > 0.5));
    let progress = f32s("fc_lstm_step.random.in.progress");
    let identity = |t: usize, k: usize| (t + k) as f32 / 29.0;
    let warped = (0..29).any(|t| {
        (0..4)
            .any(|b| (0..3).any(|k| (progress[(t * 4 + b) * 3 + k] - identity(t, k)).abs() > 1e-3))
    });
    assert!(warped, "some sequence's timing is not the mean");
    assert!((0..29).all(|t| (0..3).all(|k| (progress[t * 12 + k] - identity(t, k)).abs() < 1e-6)));

    let missing = Command::new(env!("CARGO_BIN_EXE_fc4dfs"))
        .args(["export", "onnx", "--bundle", "no/such/bundle", "--out"])
        .arg(dir.path().join("x"))
        .env("FC4DFS_LOG", "warn")
        .output()
        .unwrap();
    assert!(!missing.status.success());
    assert!(String::from_utf8_lossy(&missing.stderr).contains("no/such/bundle"));
}
