//! A loaded model bundle: manifest, checksums, topology and the networks, all checked at load.

use super::arkit_basis::{ARKIT_BASIS_FILE, ArkitBasisFile};
use super::manifest::{Manifest, ManifestError, WeightsDtype};
use super::topology::{Topology, TopologyError};
use super::weights::{WeightsError, check_float_dtypes, convert_weights_file};
use crate::nn::classifier::{ClassifierConfig, ExpressionClassifier};
use crate::nn::decoders::MeshDecoder;
use crate::nn::decoders::miadnet::{MiadConfig, MiadNet, Variant as DecoderVariant};
use crate::nn::decoders::pca::PcaDecoder;
use crate::nn::landmarks::fc_lstm::LandmarkNormalizer;
use crate::nn::landmarks::{LandmarkGenerator, LandmarkModel, ModelSpec};
use crate::nn::ops::Precision;
use crate::nn::spiral_conv::{LevelSpec, MeshHierarchy, TransitionSpec};
use candle_core::{DType, Device};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// File names inside a bundle directory.
pub const MANIFEST_FILE: &str = "manifest.json";
pub const TOPOLOGY_FILE: &str = "topology.safetensors";
pub const FC_LSTM_FILE: &str = "fc_lstm.safetensors";
pub const MIADNET_FILE: &str = "miadnet.safetensors";
pub const CLASSIFIER_FILE: &str = "classifier.safetensors";

/// Manifest keys of the sections this module adds.
pub const KEY_NORMALIZATION: &str = "normalization";
pub const KEY_FC_LSTM: &str = "fc_lstm";
pub const KEY_DECODER: &str = "miadnet";
pub const KEY_CLASSIFIER: &str = "classifier";
pub const KEY_LIMITS: &str = "limits";

/// Why a bundle was refused; every variant names the file at fault.
#[derive(Debug, thiserror::Error)]
pub enum BundleError {
    #[error(transparent)]
    Manifest(#[from] ManifestError),
    #[error(transparent)]
    Topology(#[from] TopologyError),
    /// A weights file that is not safetensors, holds a dtype other than F32/F16, or cannot be
    /// stored in the dtype `pack` was asked for.
    #[error(transparent)]
    Weights(#[from] WeightsError),
    #[error("bundle {dir}: {file} is missing")]
    Missing { dir: PathBuf, file: String },
    #[error("bundle {file}: {message}")]
    Invalid { file: PathBuf, message: String },
}

/// Generation limits recorded in the manifest.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Limits {
    pub fps_min: f32,
    pub fps_max: f32,
    pub max_frames: usize,
}

impl Default for Limits {
    fn default() -> Self {
        Self {
            fps_min: 1.0,
            fps_max: 240.0,
            max_frames: 2000,
        }
    }
}

/// The decoder section of the manifest: a MIADNet variant or the PCA baseline.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DecoderSection {
    pub variant: DecoderVariant,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub config: Option<MiadConfig>,
}

/// A mesh decoder of any variant.
// One decoder per loaded bundle: the variants' size difference costs nothing.
#[allow(clippy::large_enum_variant)]
pub enum Decoder {
    Miad(MiadNet),
    Pca(PcaDecoder),
}

impl Decoder {
    pub fn as_dyn(&self) -> &(dyn MeshDecoder + Send + Sync) {
        match self {
            Decoder::Miad(m) => m,
            Decoder::Pca(p) => p,
        }
    }

    /// A MIADNet streaming the linear prior's and the landmark MLP's matrices in `precision`
    /// (f16 by default; f32: the weights as stored; the model card's *Inference precision*).
    /// Set it before the decoder decodes or encodes anything: operands already made keep
    /// theirs. The `pca` decoder has no such matrices and is returned as it is.
    pub fn with_decode_precision(self, precision: Precision) -> Self {
        match self {
            Decoder::Miad(m) => Decoder::Miad(m.with_decode_precision(precision)),
            pca => pca,
        }
    }

    /// What [`Self::with_decode_precision`] set ([`MiadNet::decode_precision`]); the `pca`
    /// decoder multiplies its stored f32 weights.
    pub fn decode_precision(&self) -> Precision {
        match self {
            Decoder::Miad(m) => m.decode_precision(),
            Decoder::Pca(_) => Precision::F32,
        }
    }
}

/// Everything inference needs, loaded and checked.
pub struct ModelBundle {
    pub dir: PathBuf,
    pub manifest: Manifest,
    pub topology: Topology,
    pub labels: Vec<String>,
    pub normalizer: LandmarkNormalizer,
    pub limits: Limits,
    pub landmarks: LandmarkGenerator,
    pub decoder: Decoder,
    pub classifier: Option<ExpressionClassifier>,
    /// The generic shapes of the ARKit rig, when the bundle ships `arkit_basis.safetensors`.
    pub arkit_basis: Option<ArkitBasisFile>,
}

impl ModelBundle {
    /// `miad`, `s2d`, ... or `pca`.
    pub fn decoder_variant_name(&self) -> &'static str {
        match &self.decoder {
            Decoder::Miad(m) => m.config().variant.as_str(),
            Decoder::Pca(_) => DecoderVariant::Pca.as_str(),
        }
    }

    /// The bundle with its decoder's [`Decoder::with_decode_precision`]; before
    /// [`crate::pipeline::BundleGenerator::new`], which encodes the template.
    pub fn with_decode_precision(mut self, precision: Precision) -> Self {
        self.decoder = self.decoder.with_decode_precision(precision);
        self
    }

    /// Load `dir`: manifest, every file's sha256, topology, networks, finite weights.
    pub fn load(dir: &Path) -> Result<Self, BundleError> {
        let manifest_path = dir.join(MANIFEST_FILE);
        if !manifest_path.exists() {
            return Err(BundleError::Missing {
                dir: dir.to_path_buf(),
                file: MANIFEST_FILE.into(),
            });
        }
        let manifest = Manifest::load(&manifest_path)?;
        for required in [TOPOLOGY_FILE, FC_LSTM_FILE, MIADNET_FILE] {
            if !manifest.files.contains_key(required) {
                return Err(invalid(
                    &manifest_path,
                    format!("lists no checksum for {required}"),
                ));
            }
        }
        for name in manifest.files.keys() {
            if !dir.join(name).exists() {
                return Err(BundleError::Missing {
                    dir: dir.to_path_buf(),
                    file: name.clone(),
                });
            }
        }
        manifest.verify_files(dir)?;
        let topology = Topology::load(&dir.join(TOPOLOGY_FILE))?;
        check_manifest_against_topology(&manifest_path, &manifest, &topology)?;
        let labels = manifest
            .labels
            .clone()
            .filter(|l| !l.is_empty())
            .ok_or_else(|| invalid(&manifest_path, "has no labels".into()))?;
        let normalizer: LandmarkNormalizer = section(&manifest_path, &manifest, KEY_NORMALIZATION)?;
        let limits: Limits = section(&manifest_path, &manifest, KEY_LIMITS)?;
        let landmarks = load_landmarks(dir, &manifest_path, &manifest, labels.len())?;
        let decoder = load_decoder(dir, &manifest_path, &manifest, &topology)?;
        let classifier = load_classifier(dir, &manifest_path, &manifest)?;
        let arkit_basis = load_arkit_basis(dir, &manifest, topology.template.vertices.len())?;
        Ok(Self {
            dir: dir.to_path_buf(),
            manifest,
            topology,
            labels,
            normalizer,
            limits,
            landmarks,
            decoder,
            classifier,
            arkit_basis,
        })
    }
}

/// The ARKit basis, if the manifest lists it (checksummed with the other files).
fn load_arkit_basis(
    dir: &Path,
    manifest: &Manifest,
    vertex_count: usize,
) -> Result<Option<ArkitBasisFile>, BundleError> {
    if !manifest.files.contains_key(ARKIT_BASIS_FILE) {
        return Ok(None);
    }
    let path = dir.join(ARKIT_BASIS_FILE);
    ArkitBasisFile::load(&path, vertex_count)
        .map(Some)
        .map_err(|e| invalid(&path, e.to_string()))
}

fn invalid(file: &Path, message: String) -> BundleError {
    BundleError::Invalid {
        file: file.to_path_buf(),
        message,
    }
}

/// Deserialize one named section of the manifest's extra fields.
pub fn section<T: serde::de::DeserializeOwned>(
    manifest_path: &Path,
    manifest: &Manifest,
    key: &str,
) -> Result<T, BundleError> {
    let value = manifest
        .extra
        .get(key)
        .ok_or_else(|| invalid(manifest_path, format!("has no `{key}` section")))?;
    serde_json::from_value(value.clone())
        .map_err(|e| invalid(manifest_path, format!("section `{key}`: {e}")))
}

fn check_manifest_against_topology(
    manifest_path: &Path,
    manifest: &Manifest,
    topology: &Topology,
) -> Result<(), BundleError> {
    let v = topology.template.vertices.len();
    if manifest.vertex_count != v {
        return Err(invalid(
            manifest_path,
            format!(
                "says {} vertices but the topology has {v}",
                manifest.vertex_count
            ),
        ));
    }
    if manifest.landmark_count != topology.landmarks.len() {
        return Err(invalid(
            manifest_path,
            format!(
                "says {} landmarks but the topology has {}",
                manifest.landmark_count,
                topology.landmarks.len()
            ),
        ));
    }
    Ok(())
}

/// Every tensor of a weights file must be F32 or F16 ([`BundleError::Weights`] otherwise) and
/// finite.
pub fn check_weights_finite(path: &Path) -> Result<(), BundleError> {
    let bytes = std::fs::read(path).map_err(|e| invalid(path, format!("cannot be read: {e}")))?;
    check_float_dtypes(path, &bytes)?;
    let tensors = candle_core::safetensors::load_buffer(&bytes, &Device::Cpu)
        .map_err(|e| invalid(path, format!("cannot be read as safetensors: {e}")))?;
    let mut names: Vec<_> = tensors.keys().cloned().collect();
    names.sort();
    for name in names {
        let t = &tensors[&name];
        let values = t
            .to_dtype(DType::F32)
            .and_then(|t| t.flatten_all())
            .and_then(|t| t.to_vec1::<f32>())
            .map_err(|e| invalid(path, format!("tensor `{name}`: {e}")))?;
        if values.iter().any(|x| !x.is_finite()) {
            return Err(invalid(
                path,
                format!("tensor `{name}` holds NaN or infinite values"),
            ));
        }
    }
    Ok(())
}

fn load_landmarks(
    dir: &Path,
    manifest_path: &Path,
    manifest: &Manifest,
    n_labels: usize,
) -> Result<LandmarkGenerator, BundleError> {
    let path = dir.join(FC_LSTM_FILE);
    check_weights_finite(&path)?;
    let spec: ModelSpec = section(manifest_path, manifest, KEY_FC_LSTM)?;
    if spec.config.n_labels != n_labels {
        return Err(invalid(
            manifest_path,
            format!(
                "fc_lstm is sized for {} labels but the manifest lists {n_labels}",
                spec.config.n_labels
            ),
        ));
    }
    let model = LandmarkModel::load(&path, spec, &Device::Cpu)
        .map_err(|e| invalid(&path, e.to_string()))?;
    model.frozen().map_err(|e| invalid(&path, e.to_string()))
}

/// The runtime hierarchy of a topology.
pub fn hierarchy_of(topology: &Topology) -> Result<MeshHierarchy, String> {
    let levels: Vec<LevelSpec> = topology
        .levels
        .iter()
        .map(|l| LevelSpec {
            vertex_count: l.vertex_count,
            spiral_len: l.spiral_len,
            spirals: &l.spirals,
        })
        .collect();
    let transitions: Vec<TransitionSpec> = topology
        .transitions
        .iter()
        .map(|t| TransitionSpec {
            down: &t.down,
            up_ids: &t.up_ids,
            up_weights: &t.up_weights,
        })
        .collect();
    MeshHierarchy::new(&levels, &transitions).map_err(|e| e.to_string())
}

fn load_decoder(
    dir: &Path,
    manifest_path: &Path,
    manifest: &Manifest,
    topology: &Topology,
) -> Result<Decoder, BundleError> {
    let sec: DecoderSection = section(manifest_path, manifest, KEY_DECODER)?;
    load_decoder_file(&dir.join(MIADNET_FILE), &sec, topology)
}

/// A decoder from its weights file and its section (the manifest's, or an ablation's
/// `<stem>.json`), over `topology`'s hierarchy; weights are checked finite and shaped.
pub fn load_decoder_file(
    path: &Path,
    sec: &DecoderSection,
    topology: &Topology,
) -> Result<Decoder, BundleError> {
    check_weights_finite(path)?;
    if sec.variant == DecoderVariant::Pca {
        let pca = PcaDecoder::load(path).map_err(|e| invalid(path, e.to_string()))?;
        return Ok(Decoder::Pca(pca));
    }
    let config = sec
        .config
        .clone()
        .ok_or_else(|| invalid(path, "decoder section has no config".into()))?;
    let hierarchy = hierarchy_of(topology).map_err(|m| invalid(path, format!("topology: {m}")))?;
    let (model, _) = MiadNet::load(config, Arc::new(hierarchy), path)
        .map_err(|e| invalid(path, e.to_string()))?;
    // a bundle's decoder only ever runs inference
    Ok(Decoder::Miad(model.frozen()))
}

fn load_classifier(
    dir: &Path,
    manifest_path: &Path,
    manifest: &Manifest,
) -> Result<Option<ExpressionClassifier>, BundleError> {
    if !manifest.files.contains_key(CLASSIFIER_FILE) {
        return Ok(None);
    }
    let path = dir.join(CLASSIFIER_FILE);
    check_weights_finite(&path)?;
    let cfg: ClassifierConfig = section(manifest_path, manifest, KEY_CLASSIFIER)?;
    let tensors = candle_core::safetensors::load(&path, &Device::Cpu)
        .map_err(|e| invalid(&path, e.to_string()))?;
    let vb = candle_nn::VarBuilder::from_tensors(tensors, DType::F32, &Device::Cpu);
    ExpressionClassifier::new(&cfg, vb)
        .map(Some)
        .map_err(|e| invalid(&path, e.to_string()))
}

/// Gather the spec files that the `train` commands leave in a bundle directory into its
/// manifest (labels, normaliser, network sections, limits) and record every file's sha256;
/// the network weights are stored f32 ([`pack_with_dtype`]).
pub fn pack(dir: &Path, labels: Vec<String>, limits: Limits) -> Result<Manifest, BundleError> {
    pack_with_dtype(dir, labels, limits, WeightsDtype::F32)
}

/// The network weight files `pack` rewrites in the asked dtype. The topology and the ARKit
/// basis are geometry, not weights, and stay f32.
pub const NETWORK_FILES: [&str; 3] = [FC_LSTM_FILE, MIADNET_FILE, CLASSIFIER_FILE];

/// [`pack`], with the network weights ([`NETWORK_FILES`], each that exists) first rewritten
/// atomically in `dtype` and the dtype recorded in the manifest. Every float tensor of them
/// goes f16, the decoder's frozen linear prior (`prior.*`, 8 of its 9 MB) included: on the
/// shipped bundle the f16 pack moves E_mesh by +0.00002 mm, and keeping the prior f32 would
/// cost 4.1 MB (`docs/formats.md#f16-weights`). Packing again is safe: files already in `dtype` are left
/// as they are.
pub fn pack_with_dtype(
    dir: &Path,
    labels: Vec<String>,
    limits: Limits,
    dtype: WeightsDtype,
) -> Result<Manifest, BundleError> {
    let manifest_path = dir.join(MANIFEST_FILE);
    let mut manifest = Manifest::load(&manifest_path)?;
    let read_json = |name: &str| -> Result<serde_json::Value, BundleError> {
        let path = dir.join(name);
        let text = std::fs::read_to_string(&path).map_err(|e| BundleError::Missing {
            dir: dir.to_path_buf(),
            file: format!("{name} ({e})"),
        })?;
        serde_json::from_str(&text).map_err(|e| invalid(&path, e.to_string()))
    };
    let lstm_spec: ModelSpec = serde_json::from_value(read_json("fc_lstm.json")?)
        .map_err(|e| invalid(&dir.join("fc_lstm.json"), e.to_string()))?;
    let normalizer = lstm_spec
        .normalizer
        .ok_or_else(|| invalid(&dir.join("fc_lstm.json"), "has no normalizer".into()))?;
    let decoder = read_json("miadnet.json")?;
    let extra = &mut manifest.extra;
    extra.insert(KEY_NORMALIZATION.into(), json(&normalizer, &manifest_path)?);
    extra.insert(KEY_FC_LSTM.into(), json(&lstm_spec, &manifest_path)?);
    extra.insert(KEY_DECODER.into(), decoder);
    extra.insert(KEY_LIMITS.into(), json(&limits, &manifest_path)?);
    let mut files = vec![TOPOLOGY_FILE, FC_LSTM_FILE, MIADNET_FILE];
    if dir.join(ARKIT_BASIS_FILE).exists() {
        files.push(ARKIT_BASIS_FILE);
    }
    if dir.join(CLASSIFIER_FILE).exists() {
        let cls = read_json("classifier.json")?;
        let cfg = cls
            .get("config")
            .cloned()
            .ok_or_else(|| invalid(&dir.join("classifier.json"), "has no config".into()))?;
        extra.insert(KEY_CLASSIFIER.into(), cfg);
        files.push(CLASSIFIER_FILE);
    }
    for name in NETWORK_FILES {
        let path = dir.join(name);
        if path.exists() {
            let c = convert_weights_file(&path, dtype, &crate::nn::decoders::miadnet::keeps_f32)?;
            if c.tensors > 0 {
                tracing::info!(
                    file = name,
                    %dtype,
                    tensors = c.tensors,
                    bytes_before = c.bytes_before,
                    bytes_after = c.bytes_after,
                    "weights rewritten"
                );
            }
        }
    }
    manifest.weights_dtype = dtype;
    manifest.labels = Some(labels);
    manifest.files.clear();
    for f in files {
        manifest.record_file(dir, f)?;
    }
    manifest.save(&manifest_path)?;
    Ok(manifest)
}

fn json<T: Serialize>(v: &T, file: &Path) -> Result<serde_json::Value, BundleError> {
    serde_json::to_value(v).map_err(|e| invalid(file, e.to_string()))
}

/// Write a complete bundle with freshly initialised (untrained) networks over `topology_file`:
/// for tests and for exercising the server before training. Not a model to ship.
pub fn write_random_bundle(
    dir: &Path,
    topology_file: &Path,
    labels: &[String],
    seed: u64,
) -> Result<(), BundleError> {
    use crate::nn::landmarks::Variant as LmVariant;
    let io = |e: std::io::Error| invalid(dir, e.to_string());
    std::fs::create_dir_all(dir).map_err(io)?;
    let topology = Topology::load(topology_file)?;
    std::fs::copy(topology_file, dir.join(TOPOLOGY_FILE)).map_err(io)?;
    let lms = crate::mesh::gather_points(&topology.template.vertices, &topology.landmarks);
    let normalizer = LandmarkNormalizer::fit([lms.as_slice()])
        .map_err(|e| invalid(topology_file, e.to_string()))?;
    let config = crate::nn::landmarks::fc_lstm::LandmarkGeneratorConfig {
        n_labels: labels.len(),
        ..Default::default()
    };
    let spec = ModelSpec {
        variant: LmVariant::Fc,
        config,
        normalizer: Some(normalizer),
    };
    let lm =
        LandmarkModel::new(spec, &Device::Cpu, seed).map_err(|e| invalid(dir, e.to_string()))?;
    lm.save_weights(&dir.join(FC_LSTM_FILE))
        .map_err(|e| invalid(dir, e.to_string()))?;
    lm.save_spec(&dir.join("fc_lstm.json"))
        .map_err(|e| invalid(dir, e.to_string()))?;
    let config = MiadConfig::default();
    let hierarchy = hierarchy_of(&topology).map_err(|m| invalid(topology_file, m))?;
    let (_, varmap) = MiadNet::fresh_seeded(config.clone(), Arc::new(hierarchy), seed)
        .map_err(|e| invalid(dir, e.to_string()))?;
    MiadNet::save(&varmap, &dir.join(MIADNET_FILE)).map_err(|e| invalid(dir, e.to_string()))?;
    let section = DecoderSection {
        variant: DecoderVariant::Miad,
        config: Some(config),
    };
    let text = serde_json::to_string_pretty(&section).map_err(|e| invalid(dir, e.to_string()))?;
    std::fs::write(dir.join("miadnet.json"), text).map_err(io)?;
    let manifest = Manifest {
        format_version: super::manifest::MANIFEST_FORMAT_VERSION,
        name: "random-untrained".into(),
        units: "cm".into(),
        vertex_count: topology.template.vertices.len(),
        landmark_count: topology.landmarks.len(),
        labels: None,
        topology: super::manifest::TopologySection::describe(&topology, TOPOLOGY_FILE, "unknown"),
        files: Default::default(),
        weights_dtype: WeightsDtype::F32,
        extra: Default::default(),
    };
    manifest.save(&dir.join(MANIFEST_FILE))?;
    pack(dir, labels.to_vec(), Limits::default())?;
    Ok(())
}
