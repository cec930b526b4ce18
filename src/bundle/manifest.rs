//! The bundle manifest (`manifest.json`): what the bundle holds, its topology
//! summary and the sha256 of every file; sections added later by other tools
//! (labels, fps, networks, training, ...) are kept on load and save.

use super::topology::Topology;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// The manifest format this code writes.
pub const MANIFEST_FORMAT_VERSION: u32 = 1;

/// Manifest failures; each names the file.
#[derive(Debug, thiserror::Error)]
pub enum ManifestError {
    #[error("cannot access {path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("manifest {path} is not valid: {message}")]
    Json { path: PathBuf, message: String },
    #[error(
        "bundle file {path} does not match its manifest checksum (expected {expected}, found {found})"
    )]
    Checksum {
        path: PathBuf,
        expected: String,
        found: String,
    },
}

/// `manifest.json` of a model bundle.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    pub format_version: u32,
    pub name: String,
    /// Length unit of the template and of all generated meshes (`cm`).
    pub units: String,
    pub vertex_count: usize,
    pub landmark_count: usize,
    /// Expression labels, in label-index order (added when the networks are trained).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub labels: Option<Vec<String>>,
    pub topology: TopologySection,
    /// File name (relative to the bundle) -> lowercase hex sha256.
    #[serde(default)]
    pub files: BTreeMap<String, String>,
    /// The dtype `bundle pack` stored the networks' float weights in (absent in the manifest:
    /// `f32`, so manifests written before this field load as they are).
    #[serde(default, skip_serializing_if = "WeightsDtype::is_f32")]
    pub weights_dtype: WeightsDtype,
    /// Every other top-level section (fps, networks, training, ...), kept as is.
    #[serde(flatten)]
    pub extra: BTreeMap<String, serde_json::Value>,
}

/// The on-disk dtype of a bundle's network weights; every loader computes in f32 either way.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum WeightsDtype {
    /// 4 bytes a value, as training writes them.
    #[default]
    F32,
    /// IEEE half precision, 2 bytes a value: about half the size, upcast to f32 on load.
    F16,
}

impl WeightsDtype {
    /// `f32` or `f16`.
    pub fn as_str(self) -> &'static str {
        match self {
            WeightsDtype::F32 => "f32",
            WeightsDtype::F16 => "f16",
        }
    }

    /// Whether this is the default, [`WeightsDtype::F32`].
    pub fn is_f32(&self) -> bool {
        *self == WeightsDtype::F32
    }
}

impl std::fmt::Display for WeightsDtype {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// The topology file's summary.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TopologySection {
    pub file: String,
    /// Face-model region the template was cut from (`narrow` or `full`).
    pub region: String,
    pub level_vertex_counts: Vec<usize>,
    pub level_face_counts: Vec<usize>,
    pub spiral_lengths: Vec<usize>,
    pub spiral_dilations: Vec<usize>,
    /// Spiral reference vertex of the template.
    pub reference_vertex: u32,
    /// The landmark index the reference vertex was taken from, if any.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reference_landmark: Option<usize>,
    /// The reference vertex tracked onto every level.
    pub level_reference_vertices: Vec<u32>,
    /// Where the template came from (e.g. the face model's file name and sha256).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub source: Option<BTreeMap<String, String>>,
}

impl TopologySection {
    /// Summarise `topo`, stored as `file` in the bundle.
    pub fn describe(topo: &Topology, file: &str, region: &str) -> Self {
        Self {
            file: file.to_string(),
            region: region.to_string(),
            level_vertex_counts: topo.levels.iter().map(|l| l.vertex_count).collect(),
            level_face_counts: topo.levels.iter().map(|l| l.faces.len()).collect(),
            spiral_lengths: topo.levels.iter().map(|l| l.spiral_len).collect(),
            spiral_dilations: topo.levels.iter().map(|l| l.spiral_dilation).collect(),
            reference_vertex: topo.reference_vertex,
            reference_landmark: None,
            level_reference_vertices: topo.level_references(),
            source: None,
        }
    }
}

impl Manifest {
    /// Read `path` (a `manifest.json`).
    pub fn load(path: &Path) -> Result<Self, ManifestError> {
        let text = std::fs::read_to_string(path).map_err(|source| ManifestError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        serde_json::from_str(&text).map_err(|e| ManifestError::Json {
            path: path.to_path_buf(),
            message: e.to_string(),
        })
    }

    /// Pretty JSON with a trailing newline; keys of maps sorted, so output is deterministic.
    pub fn to_json(&self) -> Result<String, serde_json::Error> {
        let mut s = serde_json::to_string_pretty(self)?;
        s.push('\n');
        Ok(s)
    }

    /// Write `path` atomically (a temporary sibling renamed over it).
    pub fn save(&self, path: &Path) -> Result<(), ManifestError> {
        let text = self.to_json().map_err(|e| ManifestError::Json {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
        crate::files::write_atomic(path, text.as_bytes()).map_err(|e| ManifestError::Io {
            path: e.path,
            source: e.source,
        })
    }

    /// Record `dir/name`'s sha256 under `name`.
    pub fn record_file(&mut self, dir: &Path, name: &str) -> Result<(), ManifestError> {
        let digest = sha256_file(&dir.join(name))?;
        self.files.insert(name.to_string(), digest);
        Ok(())
    }

    /// Check every listed file of the bundle in `dir` against its sha256.
    pub fn verify_files(&self, dir: &Path) -> Result<(), ManifestError> {
        for (name, expected) in &self.files {
            let path = dir.join(name);
            let found = sha256_file(&path)?;
            if !found.eq_ignore_ascii_case(expected) {
                return Err(ManifestError::Checksum {
                    path,
                    expected: expected.clone(),
                    found,
                });
            }
        }
        Ok(())
    }
}

pub use crate::files::sha256_hex;

/// Lowercase hex sha256 of a file ([`crate::files::sha256_file`]).
pub fn sha256_file(path: &Path) -> Result<String, ManifestError> {
    crate::files::sha256_file(path)
        .map(|(hex, _)| hex)
        .map_err(|e| ManifestError::Io {
            path: e.path,
            source: e.source,
        })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> Manifest {
        Manifest {
            format_version: MANIFEST_FORMAT_VERSION,
            name: "default".to_string(),
            units: "cm".to_string(),
            vertex_count: 6706,
            landmark_count: 68,
            labels: None,
            topology: TopologySection {
                file: "topology.safetensors".to_string(),
                region: "narrow".to_string(),
                level_vertex_counts: vec![6706, 1677, 420, 105, 27],
                level_face_counts: vec![13120, 3200, 780, 180, 40],
                spiral_lengths: vec![15, 14, 9, 9, 7],
                spiral_dilations: vec![2, 2, 1, 1, 1],
                reference_vertex: 4857,
                reference_landmark: Some(30),
                level_reference_vertices: vec![4857, 1200, 300, 75, 19],
                source: None,
            },
            files: BTreeMap::new(),
            weights_dtype: WeightsDtype::F32,
            extra: BTreeMap::new(),
        }
    }

    #[test]
    fn weights_dtype_defaults_to_f32_and_round_trips() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("manifest.json");
        let mut m = sample();
        m.save(&path).unwrap();
        let text = std::fs::read_to_string(&path).unwrap();
        // an f32 manifest is written as before the field existed, and such a manifest loads
        assert!(!text.contains("weights_dtype"), "{text}");
        assert_eq!(
            Manifest::load(&path).unwrap().weights_dtype,
            WeightsDtype::F32
        );
        m.weights_dtype = WeightsDtype::F16;
        m.save(&path).unwrap();
        let text = std::fs::read_to_string(&path).unwrap();
        assert!(text.contains("\"weights_dtype\": \"f16\""), "{text}");
        let back = Manifest::load(&path).unwrap();
        assert_eq!(back, m);
        assert!(!back.extra.contains_key("weights_dtype"));
    }

    #[test]
    fn sha256_of_known_input() {
        assert_eq!(
            sha256_hex(b"abc"),
            "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"
        );
    }

    #[test]
    fn round_trip_keeps_unknown_sections() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("manifest.json");
        let mut m = sample();
        m.extra
            .insert("fps".to_string(), serde_json::json!({"min": 1, "max": 240}));
        m.labels = Some(vec!["happy".to_string()]);
        m.save(&path).unwrap();
        let back = Manifest::load(&path).unwrap();
        assert_eq!(back, m);
        let text = std::fs::read_to_string(&path).unwrap();
        assert!(text.contains("\"fps\"") && text.ends_with("}\n"));
    }

    #[test]
    fn checksums_are_recorded_and_verified() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("a.bin"), b"abc").unwrap();
        let mut m = sample();
        m.record_file(dir.path(), "a.bin").unwrap();
        assert_eq!(m.files["a.bin"], sha256_hex(b"abc"));
        m.verify_files(dir.path()).unwrap();
        std::fs::write(dir.path().join("a.bin"), b"abd").unwrap();
        let err = m.verify_files(dir.path()).unwrap_err();
        assert!(matches!(err, ManifestError::Checksum { .. }), "{err}");
        assert!(err.to_string().contains("a.bin"));
    }

    #[test]
    fn bad_json_names_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("manifest.json");
        std::fs::write(&path, "{\"format_version\": 1").unwrap();
        let err = Manifest::load(&path).unwrap_err();
        assert!(matches!(err, ManifestError::Json { .. }));
        assert!(err.to_string().contains("manifest.json"));
    }
}
