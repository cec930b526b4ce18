//! Dataset tests on a small real ICT-4D dataset (shared, made once) and on a
//! CoMA-layout fixture written as ASCII and binary PLY files.

use super::coma::{ComaImport, import_coma, read_landmark_ids, scan_coma};
use super::recipe::RecipeBook;
use super::store::{DATASET_FILE, MANIFEST_FILE};
use super::synth::{SynthOptions, synthesize};
use super::*;
use crate::face_model::test_support::model_path;
use crate::mesh::Mesh;
use crate::mesh::ply::{PlyEncoding, PlyWriteOptions, read_ply, write_ply};
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

const IDENTITIES: usize = 8;

struct Fixture {
    _dir: tempfile::TempDir,
    path: PathBuf,
    dataset: Dataset,
}

/// An 8-identity dataset (288 sequences), made once for all tests.
fn fixture() -> Option<&'static Fixture> {
    static CELL: OnceLock<Option<Fixture>> = OnceLock::new();
    let model = model_path()?;
    CELL.get_or_init(|| {
        let dir = tempfile::tempdir().expect("temp dir");
        let path = dir.path().join("ict4d");
        let mut opts = SynthOptions::new(model, path.clone());
        opts.identities = IDENTITIES;
        opts.seed = 5;
        synthesize(&opts, &|_, _| {}).expect("synth");
        let dataset = Dataset::open(&path).expect("open");
        Some(Fixture {
            _dir: dir,
            path,
            dataset,
        })
    })
    .as_ref()
}

fn max_abs(a: &[[f32; 3]], b: &[[f32; 3]]) -> f32 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (0..3).map(|k| (x[k] - y[k]).abs()).fold(0.0f32, f32::max))
        .fold(0.0f32, f32::max)
}

#[test]
fn dataset_is_shareable_across_threads() {
    fn assert_send_sync<T: Send + Sync>() {}
    assert_send_sync::<Dataset>();
}

#[test]
fn synth_writes_counts_labels_and_manifest() {
    let Some(f) = fixture() else { return };
    let ds = &f.dataset;
    assert_eq!(ds.identity_count(), IDENTITIES);
    assert_eq!(ds.labels().len(), 18);
    assert_eq!(ds.labels()[0], "bareteeth");
    assert_eq!(ds.labels()[17], "fear");
    // the pure grid, then per training identity (6) and profile 3 varied and 3 mixed sequences
    let extra = 6 * 2 * 2 * super::synth::DEFAULT_VARIATIONS;
    assert_eq!(ds.sequences().len(), IDENTITIES * 18 * 2 + extra);
    assert_eq!(ds.template().vertices.len(), 6706);
    assert_eq!(ds.landmark_ids().len(), 68);
    for (i, s) in ds.sequences().iter().enumerate() {
        assert_eq!(s.index, i);
    }
    let text = std::fs::read_to_string(f.path.join(MANIFEST_FILE)).unwrap();
    let m: store::Manifest = serde_json::from_str(&text).unwrap();
    assert_eq!(m.seed, Some(5));
    assert_eq!(m.counts.sequences, IDENTITIES * 36 + extra);
    assert_eq!(m.counts.varied_sequences, extra / 2);
    assert_eq!(m.counts.mixed_sequences, extra / 2);
    assert!(m.motion_varied.is_some());
    assert_eq!(m.splits.train_identities, (0..6).collect::<Vec<_>>());
    assert_eq!(m.splits.test_identities, vec![6, 7]);
    assert_eq!(m.apex_displacement_mm.len(), 18);
    assert!(
        m.apex_displacement_mm
            .iter()
            .all(|l| l.mean_mm > 0.0 && l.max_mm > l.mean_mm)
    );
    let fm = m.face_model.unwrap();
    assert_eq!(fm.sha256.len(), 64);
    let t = m.transfer.unwrap();
    assert!((0.02..0.15).contains(&t.mean_relative_change), "{t:?}");
}

#[test]
fn same_seed_gives_same_bytes() {
    let Some(f) = fixture() else { return };
    let Some(model) = model_path() else { return };
    let dir = tempfile::tempdir().unwrap();
    let again = dir.path().join("again");
    let mut opts = SynthOptions::new(model.clone(), again.clone());
    opts.identities = IDENTITIES;
    opts.seed = 5;
    synthesize(&opts, &|_, _| {}).unwrap();
    for file in [DATASET_FILE, MANIFEST_FILE] {
        let a = std::fs::read(f.path.join(file)).unwrap();
        let b = std::fs::read(again.join(file)).unwrap();
        assert!(a == b, "{file} differs between two runs with the same seed");
    }
    let other = dir.path().join("other");
    let mut opts = SynthOptions::new(model, other.clone());
    opts.identities = IDENTITIES;
    opts.seed = 6;
    opts.stats = false;
    synthesize(&opts, &|_, _| {}).unwrap();
    assert_ne!(
        std::fs::read(f.path.join(DATASET_FILE)).unwrap(),
        std::fs::read(other.join(DATASET_FILE)).unwrap()
    );
}

#[test]
fn frame_zero_is_the_neutral_exactly() {
    let Some(f) = fixture() else { return };
    let ds = &f.dataset;
    for seq in (0..ds.sequences().len()).step_by(7) {
        let s = ds.sample(seq, 12).unwrap();
        assert_eq!(s.frames.len(), 12);
        assert_eq!(s.landmarks.len(), 12);
        assert!(
            s.frames[0] == s.neutral,
            "sequence {seq}: frame 0 is not the neutral"
        );
        assert_eq!(s.neutral, ds.neutral(s.info.identity).unwrap());
        let moved = max_abs(&s.frames[6], &s.neutral);
        assert!(moved > 0.01, "sequence {seq} barely moves ({moved} cm)");
    }
}

#[test]
fn apex_weights_are_recipe_times_intensity() {
    let Some(f) = fixture() else { return };
    let ds = &f.dataset;
    let model = ds.face_model().unwrap();
    let book = RecipeBook::embedded(&model.expression_names).unwrap();
    for seq in (0..ds.split(Split::Train).len() + ds.split(Split::Test).len()).step_by(5) {
        let info = ds.sequences()[seq];
        assert!(info.kind.is_pure(), "the pure grid comes first");
        let motion = ds.motion(seq).unwrap();
        let recipe = &book.labels[info.label];
        assert_eq!(motion.tracks.len(), recipe.weights.len());
        assert!((0.7..=1.0).contains(&motion.intensity));
        let apex = motion.track_weights(motion.apex_time());
        let mut shape_weights = vec![0.0f32; model.expression_count()];
        for ((tr, w), r) in motion.tracks.iter().zip(&apex).zip(&recipe.weights) {
            assert_eq!(tr.name, r.name);
            assert_eq!(tr.weight, r.weight);
            let sided = tr.name.ends_with("_L") || tr.name.ends_with("_R");
            if !sided {
                assert_eq!(tr.side_gain, 1.0, "{}", tr.name);
            }
            assert!((1.0 - motion.asymmetry.abs()..=1.0).contains(&tr.side_gain));
            assert_eq!(
                *w,
                r.weight * motion.intensity * tr.side_gain,
                "seq {seq} {}",
                tr.name
            );
            shape_weights[r.shape] = *w;
        }
        // the apex mesh is the identity's neutral plus those weights times its transferred shapes
        let shapes = ds.transferred_shapes(info.identity).unwrap();
        let neutral = ds.neutral(info.identity).unwrap();
        let mesh = ds.mesh_at(seq, motion.apex_time()).unwrap();
        let want: Vec<[f32; 3]> = neutral
            .iter()
            .enumerate()
            .map(|(i, n)| {
                std::array::from_fn(|k| {
                    n[k] + shape_weights
                        .iter()
                        .zip(shapes.iter())
                        .map(|(w, s)| w * s[i][k])
                        .sum::<f32>()
                })
            })
            .collect();
        assert!(max_abs(&mesh, &want) < 1e-5, "seq {seq}");
    }
}

#[test]
fn sampling_at_different_lengths_agrees_at_shared_times() {
    let Some(f) = fixture() else { return };
    let ds = &f.dataset;
    for seq in [0usize, 37, 101, 250] {
        // frame i at t = i/(n-1): 31 and 61 frames share every t = k/30
        let a = ds.sample(seq, 31).unwrap();
        let b = ds.sample(seq, 61).unwrap();
        for i in 0..31 {
            assert!(a.frames[i] == b.frames[2 * i], "seq {seq} frame {i}");
            assert!(a.landmarks[i] == b.landmarks[2 * i]);
        }
        // 30 and 60 frames share their end points; and any frame equals mesh_at(t)
        let c = ds.sample(seq, 30).unwrap();
        let d = ds.sample(seq, 60).unwrap();
        assert!(c.frames[0] == d.frames[0] && c.frames[29] == d.frames[59]);
        for (i, frame) in c.frames.iter().enumerate().step_by(4) {
            assert!(*frame == ds.mesh_at(seq, i as f32 / 29.0).unwrap());
        }
    }
}

#[test]
fn landmark_path_equals_full_path() {
    let Some(f) = fixture() else { return };
    let ds = &f.dataset;
    for seq in [3usize, 80, 200, 287] {
        let cheap = ds.sample_landmarks(seq, 25).unwrap();
        let full = ds.sample(seq, 25).unwrap();
        assert!(cheap == full.landmarks, "seq {seq}");
        assert_eq!(cheap[0].len(), 68);
    }
    assert!(matches!(
        ds.sample(0, 1),
        Err(DataError::FrameCount { n: 1 })
    ));
    assert!(matches!(
        ds.sample(9999, 5),
        Err(DataError::NoSuchSequence { .. })
    ));
    assert!(matches!(
        ds.neutral(99),
        Err(DataError::NoSuchIdentity { .. })
    ));
}

#[test]
fn splits_are_disjoint_by_identity() {
    let Some(f) = fixture() else { return };
    let ds = &f.dataset;
    let ids = |s: Split| {
        let mut v: Vec<usize> = ds
            .split(s)
            .iter()
            .map(|&i| ds.sequences()[i].identity)
            .collect();
        v.sort();
        v.dedup();
        v
    };
    let (train, test) = (ds.split(Split::Train), ds.split(Split::Test));
    let pure = ds.sequences().iter().filter(|s| s.kind.is_pure()).count();
    assert_eq!(train.len() + test.len(), pure);
    assert!(
        ids(Split::Train)
            .iter()
            .all(|i| !ids(Split::Test).contains(i))
    );
    assert_eq!(ids(Split::Test), vec![6, 7]);
    for k in 0..4 {
        let (tr, te) = (ids(Split::FoldTrain(k)), ids(Split::FoldTest(k)));
        assert!(tr.iter().all(|i| !te.contains(i)), "fold {k}");
        assert_eq!(tr.len() + te.len(), IDENTITIES);
        assert_eq!(te, vec![2 * k, 2 * k + 1]);
    }
    assert!(ds.split(Split::FoldTest(4)).is_empty());
}

#[test]
fn displacement_depends_on_the_identity() {
    let Some(f) = fixture() else { return };
    let ds = &f.dataset;
    let model = ds.face_model().unwrap();
    let jaw = model.expression_index("jawOpen").unwrap();
    let a = &ds.transferred_shapes(0).unwrap()[jaw];
    let b = &ds.transferred_shapes(1).unwrap()[jaw];
    let diff = max_abs(a, b);
    assert!(
        diff > 0.02,
        "jawOpen offsets of two identities differ by only {diff} cm"
    );
    assert!(max_abs(a, &model.expression_basis[jaw]) < 1.0);
}

#[test]
fn open_errors_are_typed() {
    let Some(f) = fixture() else { return };
    let dir = tempfile::tempdir().unwrap();
    assert!(matches!(
        Dataset::open(dir.path()),
        Err(DataError::Io { .. })
    ));
    std::fs::write(dir.path().join(DATASET_FILE), "{ not json").unwrap();
    assert!(matches!(
        Dataset::open(dir.path()),
        Err(DataError::Format { .. })
    ));
    let text = std::fs::read_to_string(f.path.join(DATASET_FILE)).unwrap();
    let sha = &f.dataset.face_model_ref().unwrap().sha256;
    let other: String = sha.chars().rev().collect();
    std::fs::write(
        dir.path().join(DATASET_FILE),
        text.replace(sha.as_str(), &other),
    )
    .unwrap();
    let err = Dataset::open(dir.path()).unwrap_err();
    assert!(matches!(err, DataError::FaceModelNotFound { .. }), "{err}");
    std::fs::write(
        dir.path().join(DATASET_FILE),
        text.replace("\"jawOpen\"", "\"jawOpn\""),
    )
    .unwrap();
    let err = Dataset::open(dir.path()).unwrap_err();
    assert!(err.to_string().contains("jawOpn"), "{err}");
}

#[test]
fn synth_reports_a_bad_recipe_file() {
    let Some(model) = model_path() else { return };
    let dir = tempfile::tempdir().unwrap();
    let labels = dir.path().join("labels.toml");
    std::fs::write(
        &labels,
        "[[label]]\nname = \"wink\"\nwhy = \"AU46\"\nweights = { eyeWinkk_L = 1.0 }\n",
    )
    .unwrap();
    let mut opts = SynthOptions::new(model.clone(), dir.path().join("out"));
    opts.identities = 2;
    opts.labels = Some(labels.clone());
    let err = synthesize(&opts, &|_, _| {}).unwrap_err();
    let msg = err.to_string();
    assert!(matches!(err, DataError::Recipe(_)), "{msg}");
    assert!(
        msg.contains("labels.toml") && msg.contains("wink") && msg.contains("eyeWinkk_L"),
        "{msg}"
    );
    std::fs::write(&labels, "[[label]\n").unwrap();
    let err = synthesize(&opts, &|_, _| {}).unwrap_err();
    assert!(err.to_string().contains("malformed"), "{err}");
    // a user recipe file with one custom label works
    std::fs::write(
        &labels,
        "[[label]]\nname = \"wink\"\nwhy = \"AU46\"\nweights = { eyeBlink_L = 1.0, cheekSquint_L = 0.3 }\n",
    )
    .unwrap();
    opts.stats = false;
    let m = synthesize(&opts, &|_, _| {}).unwrap();
    assert_eq!(m.labels, vec!["wink"]);
    // one label: no mixes, only varied sequences beside the grid of 2 identities x 2 profiles
    assert_eq!(m.counts.mixed_sequences, 0);
    assert_eq!(m.counts.sequences - m.counts.varied_sequences, 4);
    let ds = Dataset::open(&dir.path().join("out")).unwrap();
    assert_eq!(ds.sample(1, 3).unwrap().frames.len(), 3);
    let missing = SynthOptions::new(dir.path().join("nope.safetensors"), dir.path().join("o2"));
    assert!(matches!(
        synthesize(&missing, &|_, _| {}),
        Err(DataError::Io { .. })
    ));
}

// ---- CoMA ----

fn write_ascii_ply(path: &Path, mesh: &Mesh) {
    let mut s = format!(
        "ply\nformat ascii 1.0\nelement vertex {}\nproperty float x\nproperty float y\nproperty float z\nelement face {}\nproperty list uchar int vertex_indices\nend_header\n",
        mesh.vertices.len(),
        mesh.faces.len()
    );
    for v in &mesh.vertices {
        s.push_str(&format!("{} {} {}\n", v[0], v[1], v[2]));
    }
    for f in &mesh.faces {
        s.push_str(&format!("3 {} {} {}\n", f[0], f[1], f[2]));
    }
    std::fs::write(path, s).unwrap();
}

/// A 9x9 grid (81 vertices) in metres.
fn grid_template() -> Mesh {
    let mut vertices = Vec::new();
    for y in 0..9 {
        for x in 0..9 {
            vertices.push([x as f32 * 0.01, y as f32 * 0.01, 0.0]);
        }
    }
    let mut faces = Vec::new();
    for y in 0..8u32 {
        for x in 0..8u32 {
            let i = y * 9 + x;
            faces.push([i, i + 1, i + 10]);
            faces.push([i, i + 10, i + 9]);
        }
    }
    Mesh::new(vertices, faces)
}

/// Subject s, expression e, frame k: the template shifted per subject, with a
/// z bump of amplitude `amp(k)`.
fn coma_frame(t: &Mesh, s: usize, amp: f32) -> Mesh {
    let v = t
        .vertices
        .iter()
        .map(|p| {
            [
                p[0] + 0.002 * s as f32,
                p[1],
                p[2] + amp * (p[0] * 50.0).sin(),
            ]
        })
        .collect();
    Mesh::new(v, t.faces.clone())
}

fn write_coma_tree(root: &Path, t: &Mesh) {
    // subject A: bareteeth returns to neutral, mouth_open holds; subject B: one sequence
    let seqs: [(&str, &str, &[f32]); 3] = [
        (
            "FaceTalk_170725_00137_TA",
            "bareteeth",
            &[0.0, 0.004, 0.008, 0.004, 0.0],
        ),
        (
            "FaceTalk_170725_00137_TA",
            "mouth_open",
            &[0.001, 0.003, 0.006, 0.006],
        ),
        (
            "FaceTalk_170728_03272_TA",
            "mouth_open",
            &[0.0, 0.005, 0.01, 0.002],
        ),
    ];
    for (si, (subject, expr, amps)) in seqs.iter().enumerate() {
        let dir = root.join(subject).join(expr);
        std::fs::create_dir_all(&dir).unwrap();
        let s = if si < 2 { 0 } else { 1 };
        for (k, &amp) in amps.iter().enumerate() {
            // frame numbers with gaps, to test numeric sorting; ASCII and binary files
            let frame = 3 + k * 7;
            let path = dir.join(format!("{expr}.{frame:06}.ply"));
            if k % 2 == 0 {
                write_ascii_ply(&path, &coma_frame(t, s, amp));
            } else {
                let options = PlyWriteOptions {
                    encoding: PlyEncoding::BinaryLittleEndian,
                    double: false,
                };
                write_ply(&path, &coma_frame(t, s, amp), options).unwrap();
            }
        }
    }
    std::fs::write(root.join("README.txt"), "not a subject").unwrap();
}

#[test]
fn coma_importer_reads_its_fixture() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("coma");
    let t = grid_template();
    write_coma_tree(&root, &t);
    let layout = scan_coma(&root).unwrap();
    assert_eq!(layout.subjects.len(), 2);
    assert_eq!(layout.sequences.len(), 3);
    assert!(layout.sequences[0].frames[1].ends_with("bareteeth.000010.ply"));
    let lm_file = dir.path().join("lm.txt");
    std::fs::write(
        &lm_file,
        (0..68).map(|i| i.to_string()).collect::<Vec<_>>().join(" "),
    )
    .unwrap();
    let landmarks = read_landmark_ids(&lm_file, t.vertices.len()).unwrap();
    let out = dir.path().join("out");
    let opts = ComaImport {
        root: root.clone(),
        template: t.clone(),
        landmarks,
        out: out.clone(),
        to_cm: 100.0,
    };
    let manifest = import_coma(&opts, read_ply, &|_, _| {}).unwrap();
    assert_eq!(manifest.kind, "coma");
    let ds = Dataset::open(&out).unwrap();
    assert_eq!(ds.kind(), DatasetKind::Meshes);
    assert_eq!(ds.identity_count(), 2);
    assert_eq!(
        &ds.labels()[..12],
        &super::coma::COMA_LABELS.map(String::from)
    );
    assert!(max_abs(&ds.template().vertices[80..], &[[8.0, 8.0, 0.0]]) < 1e-5);
    let s = ds.sequences();
    assert_eq!(s.len(), 3);
    assert_eq!(
        (s[0].identity, s[0].label, s[0].profile),
        (0, 0, Profile::Return)
    );
    assert_eq!(
        (s[1].identity, s[1].label, s[1].profile),
        (0, 9, Profile::Hold)
    );
    assert_eq!(
        (s[2].identity, s[2].label, s[2].profile),
        (1, 9, Profile::Return)
    );
    // subject neutral = first frame of its first sequence, in cm
    let first = read_ply(&layout.sequences[0].frames[0]).unwrap();
    let want: Vec<[f32; 3]> = first
        .vertices
        .iter()
        .map(|p| p.map(|x| x * 100.0))
        .collect();
    assert_eq!(ds.neutral(0).unwrap(), want);
    for seq in 0..3 {
        let smp = ds.sample(seq, 9).unwrap();
        assert!(smp.frames[0] == smp.neutral, "seq {seq}");
        assert!(ds.sample_landmarks(seq, 9).unwrap() == smp.landmarks);
    }
    // mouth_open of subject A starts at amplitude 0.001: stored relative to its
    // own first frame, so its last frame is neutral + (0.006 - 0.001) bump
    let smp = ds.sample(1, 4).unwrap();
    let n = ds.neutral(0).unwrap();
    for (i, p) in smp.frames[3].iter().enumerate() {
        let bump = 100.0 * 0.005 * (t.vertices[i][0] * 50.0).sin();
        assert!((p[2] - (n[i][2] + bump)).abs() < 1e-4, "vertex {i}");
    }
    // resampling: bareteeth at 9 frames hits source frame 2 (the peak) at frame 4
    let bt = ds.sample(0, 9).unwrap();
    let peak = ds.sample(0, 5).unwrap();
    assert!(max_abs(&bt.frames[4], &peak.frames[2]) < 1e-5);
    assert!((ds.apex_time(0).unwrap() - 0.5).abs() < 1e-6);
    assert_eq!(
        ds.split(Split::Train).len() + ds.split(Split::Test).len(),
        3
    );
}

#[test]
fn coma_importer_errors_name_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("coma");
    let t = grid_template();
    write_coma_tree(&root, &t);
    let bad = root.join("FaceTalk_170728_03272_TA/mouth_open/mouth_open.000010.ply");
    let small = Mesh::new(t.vertices[..70].to_vec(), vec![[0, 1, 2]]);
    write_ascii_ply(&bad, &small);
    let opts = ComaImport {
        root: root.clone(),
        template: t.clone(),
        landmarks: (0..68).collect(),
        out: dir.path().join("out"),
        to_cm: 100.0,
    };
    let err = import_coma(&opts, read_ply, &|_, _| {}).unwrap_err();
    assert!(
        matches!(&err, DataError::Mesh { path, .. } if *path == bad),
        "{err}"
    );
    assert!(err.to_string().contains("70 vertices"), "{err}");
    let binary = root.join("FaceTalk_170728_03272_TA/mouth_open/mouth_open.000024.ply");
    let mut bytes = std::fs::read(binary).unwrap();
    bytes.truncate(bytes.len() / 2);
    std::fs::write(&bad, bytes).unwrap();
    let err = import_coma(&opts, read_ply, &|_, _| {}).unwrap_err();
    assert!(
        matches!(&err, DataError::Mesh { path, .. } if *path == bad),
        "{err}"
    );
    assert!(err.to_string().contains("truncated"), "{err}");
    let empty = tempfile::tempdir().unwrap();
    let opts = ComaImport {
        root: empty.path().to_path_buf(),
        ..opts
    };
    assert!(
        import_coma(&opts, read_ply, &|_, _| {})
            .unwrap_err()
            .to_string()
            .contains("FaceTalk_")
    );
    let lm = dir.path().join("lm.json");
    std::fs::write(&lm, "[1, 2, 3]").unwrap();
    assert!(
        read_landmark_ids(&lm, 81)
            .unwrap_err()
            .to_string()
            .contains("3 landmark ids")
    );
    std::fs::write(
        &lm,
        serde_json::to_string(&(10..78).collect::<Vec<u32>>()).unwrap(),
    )
    .unwrap();
    assert!(
        read_landmark_ids(&lm, 70)
            .unwrap_err()
            .to_string()
            .contains("outside")
    );
    assert_eq!(read_landmark_ids(&lm, 81).unwrap()[0], 10);
}

#[test]
fn variations_are_training_only_and_leave_the_pure_grid_unchanged() {
    let Some(f) = fixture() else { return };
    let ds = &f.dataset;
    let Some(model) = model_path() else { return };
    let dir = tempfile::tempdir().unwrap();
    let mut opts = SynthOptions::new(model, dir.path().join("pure"));
    opts.identities = IDENTITIES;
    opts.seed = 5;
    opts.variations = 0;
    opts.stats = false;
    synthesize(&opts, &|_, _| {}).unwrap();
    let pure = Dataset::open(&dir.path().join("pure")).unwrap();
    assert_eq!(pure.sequences().len(), IDENTITIES * 36);
    for s in 0..pure.sequences().len() {
        assert_eq!(pure.sequences()[s], ds.sequences()[s], "sequence {s}");
        assert_eq!(pure.motion(s), ds.motion(s), "sequence {s}'s motion");
    }
    let train: Vec<usize> = dataset::split_identities(IDENTITIES, Split::Train);
    let (mut mixes, mut varied) = (0, 0);
    for s in pure.sequences().len()..ds.sequences().len() {
        let info = ds.sequences()[s];
        assert!(
            train.contains(&info.identity),
            "sequence {s} is not a training identity's"
        );
        let w = ds.label_weights(s).unwrap();
        assert!((w.iter().sum::<f32>() - 1.0).abs() < 1e-5);
        let c = ds.controls(s).unwrap();
        c.timing.validate(info.profile).unwrap();
        match info.kind {
            store::SequenceKind::Mix => {
                mixes += 1;
                let m = ds.mix_of(s).unwrap();
                assert!((0.25..=0.75).contains(&m.weight) && m.label != info.label);
                assert_eq!(w.iter().filter(|&&x| x > 0.0).count(), 2);
            }
            store::SequenceKind::Varied => {
                varied += 1;
                assert_eq!(w[info.label], 1.0);
            }
            store::SequenceKind::Pure => panic!("sequence {s}: a pure sequence after the grid"),
        }
    }
    assert_eq!((mixes, varied), (36, 36));
    // the splits the tables read are the pure grid; the generators' split has the extras too
    assert!(
        ds.split(Split::Train)
            .iter()
            .all(|&s| s < pure.sequences().len())
    );
    assert_eq!(
        ds.split_with_variations(Split::Train).len(),
        ds.split(Split::Train).len() + 72
    );
    assert_eq!(ds.split_with_variations(Split::Test), ds.split(Split::Test));
    // the varied sequences reach controls the pure ones never have
    let widest = |range: std::ops::Range<usize>| {
        range
            .filter_map(|s| ds.controls(s))
            .map(|c| c.asymmetry.abs())
            .fold(0.0f32, f32::max)
    };
    assert!(widest(0..pure.sequences().len()) <= 0.15);
    assert!(widest(pure.sequences().len()..ds.sequences().len()) > 0.3);
}
