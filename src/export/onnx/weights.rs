//! A network's weights file read for export: each tensor fetched by name as f32 values, its
//! shape checked, errors naming the file and the tensor.

use super::OnnxExportError;
use candle_core::{DType, Device, Tensor};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// The tensors of one safetensors weights file.
pub struct Weights {
    path: PathBuf,
    tensors: HashMap<String, Tensor>,
}

impl Weights {
    pub fn load(path: &Path) -> Result<Self, OnnxExportError> {
        let tensors = candle_core::safetensors::load(path, &Device::Cpu)
            .map_err(|e| weights_err(path, e.to_string()))?;
        Ok(Self {
            path: path.to_path_buf(),
            tensors,
        })
    }

    /// Whether the file has `name`.
    pub fn has(&self, name: &str) -> bool {
        self.tensors.contains_key(name)
    }

    /// Tensor `name` as row-major f32 values, checked to have shape `dims`.
    pub fn get(&self, name: &str, dims: &[usize]) -> Result<Vec<f32>, OnnxExportError> {
        let t = self
            .tensors
            .get(name)
            .ok_or_else(|| weights_err(&self.path, format!("has no tensor `{name}`")))?;
        if t.dims() != dims {
            return Err(weights_err(
                &self.path,
                format!("tensor `{name}` is {:?}, expected {dims:?}", t.dims()),
            ));
        }
        t.to_dtype(DType::F32)
            .and_then(|t| t.flatten_all())
            .and_then(|t| t.to_vec1::<f32>())
            .map_err(|e| weights_err(&self.path, format!("tensor `{name}`: {e}")))
    }
}

fn weights_err(path: &Path, message: String) -> OnnxExportError {
    OnnxExportError::Weights {
        file: path.to_path_buf(),
        message,
    }
}
