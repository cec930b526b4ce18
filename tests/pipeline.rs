//! The generation pipeline over a real bundle layout (shipped topology, untrained networks):
//! frame counts, determinism, intensity, every rejection, corrupt bundles, and `generate`'s formats.

mod common;

use fc4dfs::bundle::model::{BundleError, ModelBundle, write_random_bundle};
use fc4dfs::core::{GenerateError, GenerateParams, Generator, OutputKind, Profile};
use fc4dfs::pipeline::BundleGenerator;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

const TOPOLOGY: &str = "models/default/topology.safetensors";

fn labels() -> Vec<String> {
    ["high_smile", "mouth_open", "surprise"]
        .iter()
        .map(|s| s.to_string())
        .collect()
}

/// One random bundle for the whole test binary.
fn bundle_dir() -> &'static Path {
    static DIR: OnceLock<tempfile::TempDir> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        write_random_bundle(dir.path(), Path::new(TOPOLOGY), &labels(), 7).unwrap();
        dir
    })
    .path()
}

fn generator() -> &'static BundleGenerator {
    static GEN: OnceLock<BundleGenerator> = OnceLock::new();
    GEN.get_or_init(|| BundleGenerator::load(bundle_dir()).unwrap())
}

fn params(frames: usize) -> GenerateParams {
    GenerateParams {
        label: "high_smile".into(),
        profile: Profile::Return,
        frames,
        fps: 30.0,
        neutral: None,
        intensity: 1.0,
        output: OutputKind::Positions,
        include_landmarks: true,
        controls: Default::default(),
    }
}

#[test]
fn exact_frame_count_and_frame_zero_is_the_neutral() {
    let g = generator();
    for n in [2, 3, 11] {
        let frames = g.generate_all(&params(n)).unwrap();
        assert_eq!(frames.len(), n);
        assert_eq!(frames[0].values, g.template().vertices);
        for (i, f) in frames.iter().enumerate() {
            assert_eq!(f.index, i);
            assert!((f.time - i as f32 / 30.0).abs() < 1e-6);
            assert_eq!(f.values.len(), g.info().vertex_count);
            assert_eq!(f.landmarks.as_ref().map(Vec::len), Some(68));
        }
        assert_ne!(
            frames[n - 1].values,
            frames[0].values,
            "the face never moved"
        );
    }
}

#[test]
fn every_decode_call_records_its_batch_size() {
    // The core reports each decode call to the thread's observer; the server's metrics are one.
    let metrics = std::sync::Arc::new(fc4dfs::server::metrics::Metrics::new());
    fc4dfs::core::observe(metrics.clone(), || {
        generator().generate_all(&params(30)).unwrap()
    });
    let text = metrics.render();
    assert!(text.contains("fc4dfs_decode_batch_size_count 6"), "{text}");
    assert!(text.contains("fc4dfs_decode_batch_size_sum 29"), "{text}");
}

#[derive(Default)]
struct Calls(std::sync::Mutex<Vec<usize>>);

impl fc4dfs::core::GenerationObserver for Calls {
    fn decode_batch(&self, frames: usize) {
        self.0.lock().unwrap().push(frames);
    }
}

#[test]
fn decoding_ramps_from_one_frame_to_the_chunk() {
    // 30 frames: frame 0 is the neutral; frame 1 is decoded alone, so it reaches the client after
    // one single-frame call, then 2, 4 and 8 frames per call (DECODE_CHUNK).
    let calls = std::sync::Arc::new(Calls::default());
    let ramped = fc4dfs::core::observe(calls.clone(), || {
        generator().generate_all(&params(30)).unwrap()
    });
    assert_eq!(*calls.0.lock().unwrap(), [1, 2, 4, 8, 8, 6]);
    assert_eq!(fc4dfs::pipeline::DECODE_CHUNK, 8);
    // the ramp changes only how frames are batched: the frames match the fixed-chunk decode
    let lms: Vec<Vec<[f32; 3]>> = ramped
        .iter()
        .map(|f| f.landmarks.clone().unwrap())
        .collect();
    let bundle = generator().bundle();
    let fixed = fc4dfs::eval::e2e::decode_meshes(
        bundle.decoder.as_dyn(),
        &bundle.normalizer,
        &generator().template().vertices,
        &lms,
    )
    .unwrap();
    for (mesh, frame) in fixed.iter().zip(&ramped) {
        for (a, b) in mesh.iter().flatten().zip(frame.values.iter().flatten()) {
            assert!(
                (a - b).abs() <= 1e-4 * (1.0 + b.abs()),
                "frame {}: {a} vs {b}",
                frame.index
            );
        }
    }
}

#[test]
fn identity_features_are_cached_per_neutral() {
    // A generator of its own, so that other tests' neutrals do not enter its cache.
    let g = BundleGenerator::load(bundle_dir()).unwrap();
    let mut p = params(5);
    g.generate_all(&p).unwrap();
    assert_eq!(
        g.cached_features(),
        0,
        "the template's features are held apart"
    );
    let neutral: Vec<[f32; 3]> = g
        .template()
        .vertices
        .iter()
        .map(|v| [v[0] * 0.97, v[1] + 0.01, v[2]])
        .collect();
    p.neutral = Some(neutral.clone());
    let first = g.generate_all(&p).unwrap();
    assert_eq!(g.cached_features(), 1);
    let again = g.generate_all(&p).unwrap();
    assert_eq!(g.cached_features(), 1, "the same neutral is encoded once");
    assert_eq!(first, again, "a cached encode gives the same bits");
    // a cached neutral's features equal a fresh encode of it
    let bundle = g.bundle();
    let decoder = bundle.decoder.as_dyn();
    let flat: Vec<f32> = bundle.normalizer.normalize_flat(&neutral);
    let fresh = decoder
        .encode(
            &candle_core::Tensor::from_vec(flat, (1, neutral.len(), 3), &candle_core::Device::Cpu)
                .unwrap(),
        )
        .unwrap();
    let cached = g.identity_features(&neutral).unwrap();
    assert_eq!(cached.levels.len(), fresh.levels.len());
    for (a, b) in cached.levels.iter().zip(&fresh.levels) {
        assert_eq!(common::max_abs_diff(a, b), 0.0);
    }
    // a different neutral is a new entry
    p.neutral = Some(neutral.iter().map(|v| [v[0], v[1], v[2] + 0.02]).collect());
    g.generate_all(&p).unwrap();
    assert_eq!(g.cached_features(), 2);
}

#[test]
fn same_request_same_bits() {
    let g = generator();
    let a = g.generate_all(&params(12)).unwrap();
    let b = g.generate_all(&params(12)).unwrap();
    assert_eq!(a, b);
}

/// The shipped bundle (a trained `miad-lp`: its linear prior, f16 panels and frozen paths).
fn shipped() -> &'static BundleGenerator {
    static GEN: OnceLock<BundleGenerator> = OnceLock::new();
    GEN.get_or_init(|| BundleGenerator::load(Path::new("models/default")).unwrap())
}

/// A request's frames depend on the request alone, not on how many threads make them: a
/// 16-core machine gives the bits CI checks on 2. 12 frames: the ramp's calls of 1, 2, 4 and 4.
#[test]
fn a_sequence_is_the_same_bits_on_any_thread_count() {
    for (name, g) in [("random", generator()), ("shipped", shipped())] {
        let on = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            pool.install(|| g.generate_all(&params(12)).unwrap())
        };
        let two = on(2);
        for threads in [1, 3] {
            let other = on(threads);
            let differing = other
                .iter()
                .zip(&two)
                .flat_map(|(a, b)| a.values.iter().zip(&b.values))
                .filter(|(a, b)| a != b)
                .count();
            assert_eq!(differing, 0, "{name} bundle: {threads} threads against 2");
            assert!(
                other == two,
                "{name} bundle: {threads} threads' landmarks against 2"
            );
        }
    }
}

#[test]
fn intensity_scales_displacements_about_the_neutral() {
    let g = generator();
    let mut p = params(6);
    p.output = OutputKind::Displacements;
    let one = g.generate_all(&p).unwrap();
    p.intensity = 0.0;
    let zero = g.generate_all(&p).unwrap();
    p.intensity = 2.0;
    let two = g.generate_all(&p).unwrap();
    for (f0, (f1, f2)) in zero.iter().zip(one.iter().zip(&two)) {
        assert!(f0.values.iter().flatten().all(|&x| x == 0.0));
        for (a, b) in f1.values.iter().flatten().zip(f2.values.iter().flatten()) {
            assert_eq!(2.0 * a, *b);
        }
    }
    // Landmarks: intensity 0 keeps them at lm_0.
    let lm0 = zero[0].landmarks.clone().unwrap();
    assert!(zero.iter().all(|f| f.landmarks.as_ref() == Some(&lm0)));
}

#[test]
fn a_custom_neutral_moves_the_output() {
    let g = generator();
    let mut p = params(4);
    let shifted: Vec<[f32; 3]> = g
        .template()
        .vertices
        .iter()
        .map(|v| [v[0] * 1.05, v[1], v[2]])
        .collect();
    p.neutral = Some(shifted.clone());
    let frames = g.generate_all(&p).unwrap();
    assert_eq!(frames[0].values, shifted);
}

fn field_of(err: GenerateError) -> String {
    match err {
        GenerateError::Validation { field, message } => {
            assert!(!message.is_empty());
            field
        }
        other => panic!("expected a validation error, got {other}"),
    }
}

#[test]
fn every_rejection_is_a_typed_validation_error() {
    let g = generator();
    let mut p = params(10);
    p.label = "grin".into();
    assert_eq!(field_of(g.validate(&p).unwrap_err()), "label");
    for frames in [0, 1, g.info().max_frames + 1] {
        let p = params(frames);
        assert_eq!(
            field_of(g.validate(&p).unwrap_err()),
            "frames",
            "frames={frames}"
        );
    }
    let mut p = params(10);
    p.fps = 0.0;
    assert_eq!(field_of(g.validate(&p).unwrap_err()), "fps");
    let mut p = params(10);
    p.neutral = Some(vec![[0.0; 3]; 10]);
    assert_eq!(field_of(g.validate(&p).unwrap_err()), "neutral");
    let mut p = params(10);
    let mut nan = g.template().vertices.clone();
    nan[5][1] = f32::NAN;
    p.neutral = Some(nan);
    assert_eq!(field_of(g.validate(&p).unwrap_err()), "neutral");
    let mut p = params(10);
    p.neutral = Some(
        g.template()
            .vertices
            .iter()
            .map(|v| [v[0] * 10.0, v[1] * 10.0, v[2] * 10.0])
            .collect(),
    );
    assert_eq!(field_of(g.validate(&p).unwrap_err()), "neutral");
    // generate() validates too: no frame reaches the sink.
    let mut p = params(10);
    p.label = "grin".into();
    let mut got = 0;
    assert!(
        g.generate(&p, &mut |_| {
            got += 1;
            std::ops::ControlFlow::Continue(())
        })
        .is_err()
    );
    assert_eq!(got, 0);
}

#[test]
fn a_sink_that_breaks_stops_the_work() {
    let g = generator();
    let mut seen = 0;
    let sent = g
        .generate(&params(40), &mut |_| {
            seen += 1;
            if seen == 3 {
                std::ops::ControlFlow::Break(())
            } else {
                std::ops::ControlFlow::Continue(())
            }
        })
        .unwrap();
    assert_eq!(seen, 3);
    assert_eq!(sent, 3);
}

fn copy_bundle() -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    for entry in std::fs::read_dir(bundle_dir()).unwrap() {
        let entry = entry.unwrap();
        if entry.file_type().unwrap().is_file() {
            std::fs::copy(entry.path(), dir.path().join(entry.file_name())).unwrap();
        }
    }
    dir
}

#[test]
fn corrupt_bundles_are_refused_naming_the_file() {
    // A flipped byte: checksum mismatch naming the file.
    let dir = copy_bundle();
    let path = dir.path().join("miadnet.safetensors");
    let mut bytes = std::fs::read(&path).unwrap();
    let mid = bytes.len() / 2;
    bytes[mid] ^= 0x40;
    std::fs::write(&path, bytes).unwrap();
    let msg = ModelBundle::load(dir.path()).err().unwrap().to_string();
    assert!(msg.contains("miadnet.safetensors"), "{msg}");

    // A missing file.
    let dir = copy_bundle();
    std::fs::remove_file(dir.path().join("fc_lstm.safetensors")).unwrap();
    let err = ModelBundle::load(dir.path()).err().unwrap();
    assert!(matches!(err, BundleError::Missing { .. }), "{err}");
    assert!(err.to_string().contains("fc_lstm.safetensors"));

    // A manifest whose shapes disagree with the topology.
    let dir = copy_bundle();
    let mpath = dir.path().join("manifest.json");
    let text = std::fs::read_to_string(&mpath).unwrap();
    let mut json: serde_json::Value = serde_json::from_str(&text).unwrap();
    json["vertex_count"] = serde_json::json!(1234);
    std::fs::write(&mpath, serde_json::to_string(&json).unwrap()).unwrap();
    let msg = ModelBundle::load(dir.path()).err().unwrap().to_string();
    assert!(
        msg.contains("manifest.json") && msg.contains("1234"),
        "{msg}"
    );

    // No bundle at all.
    let empty = tempfile::tempdir().unwrap();
    assert!(matches!(
        ModelBundle::load(empty.path()),
        Err(BundleError::Missing { .. })
    ));
}

fn run_generate(args: &[&str]) -> std::process::Output {
    std::process::Command::new(env!("CARGO_BIN_EXE_fc4dfs"))
        .args(args)
        .output()
        .unwrap()
}

/// `generate` of 5 `high_smile` frames at 30 fps from `model`, then `extra`.
fn smile_args<'a>(model: &'a str, extra: &[&'a str]) -> Vec<&'a str> {
    let base = [
        "generate",
        "--model",
        model,
        "--label",
        "high_smile",
        "--frames",
        "5",
        "--fps",
        "30",
    ];
    base.iter().chain(extra).copied().collect()
}

fn out_path(dir: &Path, name: &str) -> PathBuf {
    dir.join(name)
}

#[test]
fn generate_writes_every_format_and_each_reads_back() {
    let g = generator();
    let want = g
        .generate_all(&GenerateParams {
            include_landmarks: false,
            ..params(5)
        })
        .unwrap();
    let tmp = tempfile::tempdir().unwrap();
    let model = bundle_dir().to_str().unwrap();
    let base = smile_args(model, &["--out"]);
    let go = |name: &str| {
        let out = out_path(tmp.path(), name);
        let mut args: Vec<&str> = base.to_vec();
        let s = out.to_str().unwrap().to_string();
        args.push(Box::leak(s.into_boxed_str()));
        let o = run_generate(&args);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        out
    };
    // NDJSON
    let p = go("seq.ndjson");
    let text = std::fs::read_to_string(&p).unwrap();
    let lines: Vec<serde_json::Value> = text
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), 1 + 5 + 1);
    for (i, f) in want.iter().enumerate() {
        let vals: Vec<[f32; 3]> = serde_json::from_value(lines[1 + i]["values"].clone()).unwrap();
        assert_eq!(vals, f.values);
    }
    assert_eq!(lines[6]["done"], serde_json::json!(true));
    // FC4D
    let p = go("seq.fc4d");
    let stream = fc4dfs::export::fc4d::read_stream(std::fs::File::open(&p).unwrap()).unwrap();
    assert_eq!(stream.frames.len(), 5);
    for (got, f) in stream.frames.iter().zip(&want) {
        assert_eq!(got.values, f.values);
    }
    // OBJ directory
    let p = go("objs");
    let files = fc4dfs::mesh::io::list_mesh_files(&p).unwrap();
    assert_eq!(files.len(), 5);
    for (file, f) in files.iter().zip(&want) {
        let mesh = fc4dfs::mesh::read_mesh(file).unwrap();
        assert_eq!(mesh.vertices, f.values);
        assert_eq!(mesh.faces, g.template().faces);
    }
    // GLB: morph target i + base = frame i.
    let p = go("seq.glb");
    let (doc, buffers, _) = gltf::import(&p).unwrap();
    let mesh = doc.meshes().next().unwrap();
    let prim = mesh.primitives().next().unwrap();
    let reader = prim.reader(|b| Some(&buffers[b.index()]));
    let base_pos: Vec<[f32; 3]> = reader.read_positions().unwrap().collect();
    let targets: Vec<Vec<[f32; 3]>> = reader
        .read_morph_targets()
        .map(|(pos, _, _)| pos.unwrap().collect())
        .collect();
    assert_eq!(targets.len(), 5);
    for (t, f) in targets.iter().zip(&want) {
        for ((d, b), w) in t.iter().zip(&base_pos).zip(&f.values) {
            for k in 0..3 {
                assert!((b[k] + d[k] - w[k]).abs() < 1e-4);
            }
        }
    }
    assert_eq!(doc.animations().count(), 1);
}

#[test]
fn generate_decodes_from_the_stored_f32_weights_when_asked() {
    let f32_generator = BundleGenerator::new(
        ModelBundle::load(bundle_dir())
            .unwrap()
            .with_decode_precision(fc4dfs::nn::ops::Precision::F32),
    )
    .unwrap();
    let exact = f32_generator.generate_all(&params(5)).unwrap();
    let rounded = generator().generate_all(&params(5)).unwrap();
    // what `/v1/model` reports
    assert_eq!(f32_generator.info().decode_precision, "f32");
    assert_eq!(generator().info().decode_precision, "f16");
    // the default streams f16 copies: the meshes move, by little
    let off = exact
        .iter()
        .zip(&rounded)
        .flat_map(|(a, b)| a.values.iter().zip(&b.values))
        .flat_map(|(a, b)| (0..3).map(move |k| (a[k] - b[k]).abs()))
        .fold(0f32, f32::max);
    assert!(off > 0.0 && off < 1e-3, "{off}");
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("exact.fc4d");
    let model = bundle_dir().to_str().unwrap();
    let out_arg = out.to_str().unwrap();
    let o = run_generate(&smile_args(
        model,
        &["--decode-precision", "f32", "--out", out_arg],
    ));
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let stream = fc4dfs::export::fc4d::read_stream(std::fs::File::open(&out).unwrap()).unwrap();
    assert_eq!(stream.frames.len(), 5);
    for (got, want) in stream.frames.iter().zip(&exact) {
        assert_eq!(got.values, want.values);
    }
    let o = run_generate(&smile_args(
        model,
        &["--decode-precision", "f64", "--out", out_arg],
    ));
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("f64"));
}

#[test]
fn generate_rejects_bad_input_with_one_line_and_status_1() {
    let model = bundle_dir().to_str().unwrap();
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("x.glb");
    let o = run_generate(&[
        "generate",
        "--model",
        model,
        "--label",
        "nope",
        "--frames",
        "5",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(1));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("unknown label"), "{err}");
    assert!(!err.contains("panicked"));
    let o = run_generate(&[
        "generate",
        "--model",
        "/nonexistent",
        "--label",
        "high_smile",
        "--frames",
        "5",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(1));
    assert!(!out.exists());
}

#[test]
fn the_evaluation_decodes_the_pipelines_landmarks_into_the_pipelines_meshes() {
    // One chunked decode: eval's decode_meshes, fed the pipeline's landmarks, gives its meshes.
    let g = generator();
    let frames = g.generate_all(&params(19)).unwrap();
    let lms: Vec<Vec<[f32; 3]>> = frames
        .iter()
        .map(|f| f.landmarks.clone().unwrap())
        .collect();
    let bundle = g.bundle();
    let meshes = fc4dfs::eval::e2e::decode_meshes(
        bundle.decoder.as_dyn(),
        &bundle.normalizer,
        &g.template().vertices,
        &lms,
    )
    .unwrap();
    assert_eq!(meshes.len(), frames.len());
    for (mesh, frame) in meshes.iter().zip(&frames) {
        for (a, b) in mesh.iter().flatten().zip(frame.values.iter().flatten()) {
            assert!(
                (a - b).abs() <= 1e-3 * (1.0 + b.abs()),
                "frame {}: {a} vs {b}",
                frame.index
            );
        }
    }
}
