//! `arkit_basis.safetensors`: the generic ICT expression shapes a bundle's ARKit rig is made from
//! (the face model's shapes that have an ARKit name, cropped to the template's region, f32), with
//! the ICT-FaceKit MIT notice. `template build` writes it; the bundle loader reads it.

use crate::face_model::FaceModel;
use crate::mesh::rows3;
use crate::tensors::{NamedTensor, TensorFile, TensorFileError, serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// File name of the ARKit basis inside a bundle.
pub const ARKIT_BASIS_FILE: &str = "arkit_basis.safetensors";

const FORMAT: &str = "fc4dfs-arkit-basis";
const FORMAT_VERSION: &str = "1";

/// The ICT-FaceKit notice that travels with the shapes (they are derived data of the model).
pub const ICT_NOTICE: &str = "Expression shapes of the ICT Face Model Light (ICT-FaceKit), MIT \
License, Copyright (c) 2020 USC Institute for Creative Technologies. Permission is hereby \
granted, free of charge, to any person obtaining a copy of this software and associated \
documentation files, to deal in the Software without restriction, subject to the condition that \
the above copyright notice and this permission notice shall be included in all copies or \
substantial portions of the Software. THE SOFTWARE IS PROVIDED \"AS IS\", WITHOUT WARRANTY OF \
ANY KIND.";

/// ICT shapes without an ARKit name, left out of the file.
const LEFT_OUT: [&str; 2] = ["cheekRaiser_L", "cheekRaiser_R"];

/// Failures reading or writing the file.
#[derive(Debug, thiserror::Error)]
pub enum ArkitBasisError {
    #[error(transparent)]
    Tensors(#[from] TensorFileError),
    #[error("{path}: {message}")]
    Invalid { path: PathBuf, message: String },
    #[error("cannot read or write {path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
}

/// The generic neutral and the named ICT shapes (offsets from it).
#[derive(Debug, Clone, PartialEq)]
pub struct ArkitBasisFile {
    pub neutral: Vec<[f32; 3]>,
    pub names: Vec<String>,
    pub shapes: Vec<Vec<[f32; 3]>>,
}

impl ArkitBasisFile {
    /// The face model's shapes that have an ARKit name (cheekRaiser is left out), on its region.
    pub fn from_model(model: &FaceModel) -> Self {
        let keep: Vec<usize> = (0..model.expression_names.len())
            .filter(|&i| !LEFT_OUT.contains(&model.expression_names[i].as_str()))
            .collect();
        Self {
            neutral: model.neutral.vertices.clone(),
            names: keep
                .iter()
                .map(|&i| model.expression_names[i].clone())
                .collect(),
            shapes: keep
                .iter()
                .map(|&i| model.expression_basis[i].clone())
                .collect(),
        }
    }

    /// Deterministic bytes (same shapes, same bytes).
    pub fn to_bytes(&self, source: &str) -> Result<Vec<u8>, String> {
        let v = self.neutral.len();
        let mut meta = BTreeMap::new();
        meta.insert("format".to_string(), FORMAT.to_string());
        meta.insert("format_version".to_string(), FORMAT_VERSION.to_string());
        meta.insert(
            "names".to_string(),
            serde_json::to_string(&self.names).map_err(|e| e.to_string())?,
        );
        meta.insert("source".to_string(), source.to_string());
        meta.insert("license".to_string(), ICT_NOTICE.to_string());
        let flat = |vs: &[[f32; 3]]| vs.iter().flatten().copied().collect::<Vec<f32>>();
        let shapes: Vec<f32> = self.shapes.iter().flat_map(|s| flat(s)).collect();
        let tensors = [
            NamedTensor::f32("neutral", vec![v, 3], flat(&self.neutral)),
            NamedTensor::f32("shapes", vec![self.shapes.len(), v, 3], shapes),
        ];
        serialize(&tensors, &meta)
    }

    /// Write `path` (atomically).
    pub fn save(&self, path: &Path, source: &str) -> Result<(), ArkitBasisError> {
        let bytes = self
            .to_bytes(source)
            .map_err(|message| ArkitBasisError::Invalid {
                path: path.to_path_buf(),
                message,
            })?;
        crate::files::write_atomic(path, &bytes).map_err(|e| ArkitBasisError::Invalid {
            path: path.to_path_buf(),
            message: e.to_string(),
        })
    }

    /// Read and check `path` against a template of `vertex_count` vertices.
    pub fn load(path: &Path, vertex_count: usize) -> Result<Self, ArkitBasisError> {
        let bytes = std::fs::read(path).map_err(|source| ArkitBasisError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Self::from_bytes(path, &bytes, vertex_count)
    }

    pub fn from_bytes(
        path: &Path,
        bytes: &[u8],
        vertex_count: usize,
    ) -> Result<Self, ArkitBasisError> {
        let invalid = |message: String| ArkitBasisError::Invalid {
            path: path.to_path_buf(),
            message,
        };
        let file = TensorFile::parse(path, bytes)?;
        if file.metadata().get("format").map(String::as_str) != Some(FORMAT) {
            return Err(invalid(format!("is not an {FORMAT} file")));
        }
        let names: Vec<String> = file
            .metadata()
            .get("names")
            .map(|s| serde_json::from_str(s))
            .transpose()
            .map_err(|e| invalid(format!("metadata `names` is not a JSON list: {e}")))?
            .ok_or_else(|| invalid("has no `names` metadata".into()))?;
        let (_, neutral) = file.f32s("neutral", &[Some(vertex_count), Some(3)])?;
        let (shape, data) =
            file.f32s("shapes", &[Some(names.len()), Some(vertex_count), Some(3)])?;
        Ok(Self {
            neutral: rows3(&neutral),
            names,
            shapes: data.chunks_exact(shape[1] * 3).map(rows3).collect(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> ArkitBasisFile {
        ArkitBasisFile {
            neutral: vec![[0.0, 1.0, 2.0], [3.0, 4.0, 5.0]],
            names: vec!["jawOpen".into(), "eyeBlink_L".into()],
            shapes: vec![vec![[0.1; 3], [0.2; 3]], vec![[0.0; 3], [-0.5; 3]]],
        }
    }

    #[test]
    fn round_trips_deterministically_and_checks_the_vertex_count() {
        let bytes = sample().to_bytes("test").unwrap();
        assert_eq!(bytes, sample().to_bytes("test").unwrap());
        let back = ArkitBasisFile::from_bytes(Path::new("a"), &bytes, 2).unwrap();
        assert_eq!(back, sample());
        let err = ArkitBasisFile::from_bytes(Path::new("a"), &bytes, 3).unwrap_err();
        assert!(err.to_string().contains("neutral"), "{err}");
        let err = ArkitBasisFile::from_bytes(Path::new("a"), b"nonsense", 2).unwrap_err();
        assert!(err.to_string().contains("a"), "{err}");
    }
}
