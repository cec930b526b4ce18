//! The on-disk form of a dataset: `dataset.json` (what `Dataset::open` reads)
//! and `manifest.json` (a human-readable summary with the seed and every count).
//!
//! A synthetic dataset stores parameters only (identity coefficients and
//! per-sequence motion); an imported one (CoMA) stores meshes in safetensors
//! files next to `dataset.json`.

use super::Profile;
use super::dataset::DataError;
use super::motion::{MotionConfig, MotionParams};
use crate::face_model::Region;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// `format` of `dataset.json`.
pub const DATASET_FORMAT: &str = "fc4dfs-dataset";
/// `format_version` this code writes and reads.
pub const DATASET_VERSION: u32 = 1;
/// The parameter file's name inside a dataset directory.
pub const DATASET_FILE: &str = "dataset.json";
/// The manifest's name inside a dataset directory.
pub const MANIFEST_FILE: &str = "manifest.json";

/// `dataset.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StoredDataset {
    pub format: String,
    pub format_version: u32,
    pub units: String,
    pub labels: Vec<String>,
    pub source: StoredSource,
}

/// Where a dataset's meshes come from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum StoredSource {
    /// ICT-4D: identities and motion drawn from the face model.
    Synthetic(SyntheticStore),
    /// Imported meshes (CoMA).
    Meshes(MeshStore),
}

/// The face model a synthetic dataset was made from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FaceModelRef {
    /// The path as given to `data synth`.
    pub path: String,
    /// The same path made absolute when the dataset was written.
    pub absolute_path: String,
    /// sha256 of the file; a dataset only opens with the very same model.
    pub sha256: String,
    pub region: Region,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SyntheticStore {
    pub face_model: FaceModelRef,
    pub seed: u64,
    pub identities: Vec<SynthIdentity>,
    pub sequences: Vec<SynthSequence>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SynthIdentity {
    /// The identity's random stream under the dataset seed.
    pub stream: u64,
    pub coefficients: Vec<f32>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SynthSequence {
    pub identity: usize,
    pub label: usize,
    pub profile: Profile,
    /// The seed the motion was drawn with.
    pub seed: u64,
    pub motion: MotionParams,
    /// Pure (the dataset's grid), varied (wider controls) or a two-label mix.
    #[serde(default, skip_serializing_if = "SequenceKind::is_pure")]
    pub kind: SequenceKind,
    /// A mix's second label and its weight (the first, `label`, has `1 - weight`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mix: Option<MixPart>,
}

/// What a sequence of ICT-4D is for. Only `pure` sequences form the dataset's grid (one per
/// identity, label and profile, seeded by those coordinates) that the tables and the decoder
/// and classifier training read; `varied` and `mix` sequences (training identities only) teach
/// the landmark generators the controls and label blends.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SequenceKind {
    #[default]
    Pure,
    /// One label with controls drawn from [`MotionConfig::varied`](super::motion::MotionConfig::varied).
    Varied,
    /// Two labels blended, controls drawn from the varied ranges.
    Mix,
}

impl SequenceKind {
    pub fn is_pure(&self) -> bool {
        *self == SequenceKind::Pure
    }
}

/// The second label of a mixed sequence.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MixPart {
    pub label: usize,
    /// In (0, 1).
    pub weight: f32,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MeshStore {
    /// safetensors with `vertices` [V,3] f32, `faces` [F,3] u32, `landmarks` [68] u32.
    pub template: String,
    /// safetensors with `neutrals` [S,V,3] f32 (one neutral per subject).
    pub neutrals: String,
    /// safetensors with `seq{i}` [n_i,68,3] f32: landmark displacements per source frame.
    pub landmarks: String,
    /// Subject names, in identity order.
    pub subjects: Vec<String>,
    pub sequences: Vec<MeshSequence>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MeshSequence {
    pub identity: usize,
    pub label: usize,
    pub profile: Profile,
    /// Where it came from (relative to the import root).
    pub origin: String,
    /// Number of source frames, evenly spread over t in [0, 1].
    pub frames: usize,
    /// safetensors with `displacements` [frames,V,3] f32 from the subject's neutral
    /// frame-0-aligned: displacement 0 is exactly zero.
    pub file: String,
}

/// `manifest.json`: the summary written beside `dataset.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    pub format: String,
    pub format_version: u32,
    pub kind: String,
    pub generator: String,
    pub seed: Option<u64>,
    pub units: String,
    pub face_model: Option<FaceModelRef>,
    pub recipes: Option<RecipesRef>,
    pub counts: Counts,
    pub labels: Vec<String>,
    pub profiles: Vec<String>,
    pub splits: Splits,
    pub motion: Option<MotionConfig>,
    /// The ranges of the varied and mixed sequences' controls.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub motion_varied: Option<MotionConfig>,
    /// sha256 of each file of the dataset directory that `Dataset::open` reads.
    pub files: Vec<FileHash>,
    /// Per label: per-vertex displacement at apex from the neutral, in mm.
    pub apex_displacement_mm: Vec<LabelDisplacement>,
    /// How much least-squares deformation transfer changed the generic offsets.
    pub transfer: Option<TransferChange>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RecipesRef {
    pub file: String,
    pub sha256: String,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Counts {
    pub identities: usize,
    pub labels: usize,
    pub profiles: usize,
    pub sequences_per_label: Option<usize>,
    pub sequences: usize,
    pub vertices: usize,
    pub triangles: usize,
    pub landmarks: usize,
    pub expression_shapes: Option<usize>,
    pub identity_modes: Option<usize>,
    /// Varied and mixed training sequences, beside the `sequences_per_label` grid.
    #[serde(default)]
    pub varied_sequences: usize,
    #[serde(default)]
    pub mixed_sequences: usize,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Splits {
    /// `train` = first three quarters of the identities, `test` = the last quarter.
    pub train_identities: Vec<usize>,
    pub test_identities: Vec<usize>,
    /// Identity folds for cross-validation: fold k's test identities.
    pub folds: Vec<Vec<usize>>,
    pub train_sequences: usize,
    pub test_sequences: usize,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FileHash {
    pub file: String,
    pub sha256: String,
    pub bytes: u64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LabelDisplacement {
    pub label: String,
    pub sequences: usize,
    /// Mean over sequences of the mean per-vertex displacement.
    pub mean_mm: f64,
    /// Largest per-vertex displacement over the sequences.
    pub max_mm: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TransferChange {
    pub identities: usize,
    /// Mean over identities and shapes of ||u - d|| / ||d|| (Euclidean norms over vertices).
    pub mean_relative_change: f64,
    /// Mean over identities and shapes of sum |u - d| / sum |d|.
    pub mean_relative_change_l1: f64,
    /// Largest |u - d| at any vertex, mm.
    pub max_change_mm: f64,
}

/// Read and check `dir/dataset.json`.
pub fn read_dataset(dir: &Path) -> Result<StoredDataset, DataError> {
    let path = dir.join(DATASET_FILE);
    let text = std::fs::read_to_string(&path).map_err(|error| DataError::Io {
        path: path.clone(),
        error,
    })?;
    let stored: StoredDataset = serde_json::from_str(&text).map_err(|e| DataError::Format {
        path: path.clone(),
        message: e.to_string(),
    })?;
    if stored.format != DATASET_FORMAT || stored.format_version != DATASET_VERSION {
        return Err(DataError::Format {
            path,
            message: format!(
                "format {} v{} is not {DATASET_FORMAT} v{DATASET_VERSION}",
                stored.format, stored.format_version
            ),
        });
    }
    Ok(stored)
}

/// Write bytes to `path` atomically ([`crate::files::write_atomic`]).
/// Reads a dataset directory's `manifest.json`.
pub fn read_manifest(dir: &Path) -> Result<Manifest, DataError> {
    let path = dir.join(MANIFEST_FILE);
    let text = std::fs::read_to_string(&path).map_err(|error| DataError::Io {
        path: path.clone(),
        error,
    })?;
    serde_json::from_str(&text).map_err(|e| DataError::Format {
        path,
        message: e.to_string(),
    })
}

pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), DataError> {
    crate::files::write_atomic(path, bytes).map_err(|e| DataError::Write {
        path: e.path,
        error: e.source,
    })
}

/// sha256 of a file, hex, and its length ([`crate::files::sha256_file`]).
pub fn sha256_file(path: &Path) -> Result<(String, u64), DataError> {
    crate::files::sha256_file(path).map_err(|e| DataError::Io {
        path: e.path,
        error: e.source,
    })
}
