//! `bundle pack --weights-dtype f16` on a copy of the shipped bundle: the network files halve,
//! the manifest records f16, the bundle loads and verifies, its output stays within a stated
//! tolerance of the f32 bundle's, packing twice changes nothing, and a tampered or mistyped
//! weights file is refused naming the file.

use fc4dfs::bundle::manifest::ManifestError;
use fc4dfs::bundle::model::{
    BundleError, Limits, MANIFEST_FILE, MIADNET_FILE, ModelBundle, NETWORK_FILES, pack_with_dtype,
    section,
};
use fc4dfs::bundle::weights::WeightsError;
use fc4dfs::bundle::{Manifest, WeightsDtype};
use fc4dfs::core::{GenerateParams, OutputKind, Profile};
use fc4dfs::pipeline::BundleGenerator;
use std::path::Path;

const SHIPPED: &str = "models/default";

/// Largest |f16 - f32| of any generated vertex coordinate, in cm (the bundle's units), over
/// the requests of [`requests`]. Measured 0.00083 cm (0.008 mm) on the shipped bundle, where
/// these requests' displacements reach 1.3 cm.
const F16_TOLERANCE_CM: f32 = 0.005;

fn copy_bundle(from: &Path) -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    for entry in std::fs::read_dir(from).unwrap() {
        let entry = entry.unwrap();
        if entry.file_type().unwrap().is_file() {
            std::fs::copy(entry.path(), dir.path().join(entry.file_name())).unwrap();
        }
    }
    dir
}

fn repack(dir: &Path, dtype: WeightsDtype) -> Manifest {
    let manifest = Manifest::load(&dir.join(MANIFEST_FILE)).unwrap();
    let labels = manifest.labels.clone().unwrap();
    let limits: Limits = section(&dir.join(MANIFEST_FILE), &manifest, "limits").unwrap();
    pack_with_dtype(dir, labels, limits, dtype).unwrap()
}

fn size(path: &Path) -> u64 {
    std::fs::metadata(path).unwrap().len()
}

fn requests() -> Vec<GenerateParams> {
    [("high_smile", Profile::Return), ("surprise", Profile::Hold)]
        .into_iter()
        .map(|(label, profile)| GenerateParams {
            label: label.into(),
            profile,
            frames: 30,
            fps: 30.0,
            neutral: None,
            intensity: 1.0,
            output: OutputKind::Positions,
            include_landmarks: true,
            controls: Default::default(),
        })
        .collect()
}

#[test]
fn f16_pack_halves_the_weights_loads_and_stays_close_to_f32() {
    let dir = copy_bundle(Path::new(SHIPPED));
    let before: Vec<u64> = NETWORK_FILES
        .iter()
        .map(|f| size(&dir.path().join(f)))
        .collect();
    let geometry = ["topology.safetensors", "arkit_basis.safetensors"]
        .map(|f| std::fs::read(dir.path().join(f)).unwrap());

    let manifest = repack(dir.path(), WeightsDtype::F16);
    assert_eq!(manifest.weights_dtype, WeightsDtype::F16);
    let text = std::fs::read_to_string(dir.path().join(MANIFEST_FILE)).unwrap();
    assert!(text.contains("\"weights_dtype\": \"f16\""), "{text}");
    for (f, b) in NETWORK_FILES.iter().zip(&before) {
        let ratio = size(&dir.path().join(f)) as f64 / *b as f64;
        assert!((0.45..0.55).contains(&ratio), "{f}: {ratio}");
    }
    for (f, bytes) in ["topology.safetensors", "arkit_basis.safetensors"]
        .iter()
        .zip(&geometry)
    {
        assert_eq!(&std::fs::read(dir.path().join(f)).unwrap(), bytes, "{f}");
    }

    // the checksums verify, and the output stays within the tolerance of the f32 bundle's
    let f16 = BundleGenerator::load(dir.path()).unwrap();
    let f32 = BundleGenerator::load(Path::new(SHIPPED)).unwrap();
    assert_eq!(f16.bundle().manifest.weights_dtype, WeightsDtype::F16);
    let mut worst = 0.0f32;
    let mut moved = 0.0f32;
    for p in requests() {
        let (a, b) = (f32.generate_all(&p).unwrap(), f16.generate_all(&p).unwrap());
        assert_eq!(a.len(), b.len());
        for (fa, fb) in a.iter().zip(&b) {
            for ((va, vb), v0) in fa.values.iter().zip(&fb.values).zip(&a[0].values) {
                for k in 0..3 {
                    worst = worst.max((va[k] - vb[k]).abs());
                    moved = moved.max((va[k] - v0[k]).abs());
                }
            }
        }
    }
    eprintln!("f16 vs f32: max |difference| {worst} cm, largest displacement {moved} cm");
    assert!(moved > 0.1, "the face barely moved: {moved} cm");
    assert!(worst < F16_TOLERANCE_CM, "f16 vs f32: {worst} cm");
    assert!(worst > 0.0, "f16 weights changed nothing: not f16?");

    // packing again changes no file
    let files: Vec<Vec<u8>> = NETWORK_FILES
        .iter()
        .chain([&MANIFEST_FILE])
        .map(|f| std::fs::read(dir.path().join(f)).unwrap())
        .collect();
    repack(dir.path(), WeightsDtype::F16);
    for (f, bytes) in NETWORK_FILES.iter().chain([&MANIFEST_FILE]).zip(&files) {
        assert_eq!(&std::fs::read(dir.path().join(f)).unwrap(), bytes, "{f}");
    }
    ModelBundle::load(dir.path()).unwrap();

    // a flipped byte of an f16 file still fails its checksum, naming the file
    let path = dir.path().join(MIADNET_FILE);
    let mut bytes = std::fs::read(&path).unwrap();
    let mid = bytes.len() / 2;
    bytes[mid] ^= 0x40;
    std::fs::write(&path, bytes).unwrap();
    let err = ModelBundle::load(dir.path()).err().unwrap();
    assert!(
        matches!(err, BundleError::Manifest(ManifestError::Checksum { .. })),
        "{err}"
    );
    assert!(err.to_string().contains(MIADNET_FILE), "{err}");
}

#[test]
fn f16_then_f32_packs_back_to_f32_files_that_load() {
    let dir = copy_bundle(Path::new(SHIPPED));
    let before = size(&dir.path().join(MIADNET_FILE));
    repack(dir.path(), WeightsDtype::F16);
    let manifest = repack(dir.path(), WeightsDtype::F32);
    assert_eq!(manifest.weights_dtype, WeightsDtype::F32);
    assert_eq!(size(&dir.path().join(MIADNET_FILE)), before);
    let bundle = ModelBundle::load(dir.path()).unwrap();
    assert_eq!(bundle.manifest.weights_dtype, WeightsDtype::F32);
}

#[test]
fn weights_of_another_dtype_are_refused_naming_the_file_and_tensor() {
    let dir = copy_bundle(Path::new(SHIPPED));
    let path = dir.path().join("fc_lstm.safetensors");
    let tensors = candle_core::safetensors::load(&path, &candle_core::Device::Cpu).unwrap();
    let f64s: std::collections::HashMap<String, candle_core::Tensor> = tensors
        .into_iter()
        .map(|(n, t)| (n, t.to_dtype(candle_core::DType::F64).unwrap()))
        .collect();
    candle_core::safetensors::save(&f64s, &path).unwrap();
    // the checksum is right: the dtype is what is refused
    let mpath = dir.path().join(MANIFEST_FILE);
    let mut manifest = Manifest::load(&mpath).unwrap();
    manifest
        .record_file(dir.path(), "fc_lstm.safetensors")
        .unwrap();
    manifest.save(&mpath).unwrap();
    let err = ModelBundle::load(dir.path()).err().unwrap();
    assert!(
        matches!(err, BundleError::Weights(WeightsError::Dtype { .. })),
        "{err}"
    );
    let msg = err.to_string();
    assert!(
        msg.contains("fc_lstm.safetensors") && msg.contains("F64"),
        "{msg}"
    );
}
