//! The crate's one safetensors reader and writer: deterministic writing, and typed,
//! shape-checked reading whose errors name the file and the tensor. The bundle's topology, the
//! face model, the dataset's tensor files and the optimiser state of the training checkpoints
//! all go through it (the formats are in `docs/formats.md`).
//!
//! The writer orders tensors by name and metadata by key, so the same tensors
//! always give the same bytes (the `safetensors` crate keeps metadata in a
//! `HashMap`, whose order varies). Files are parsed with the crate.

use safetensors::{Dtype, SafeTensors};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Reading failures; each names the file and, where it applies, the tensor.
#[derive(Debug, thiserror::Error)]
pub enum TensorFileError {
    #[error("{path} is not a valid safetensors file: {message}")]
    Format { path: PathBuf, message: String },
    #[error("{path}: tensor `{name}` {message}")]
    Tensor {
        path: PathBuf,
        name: String,
        message: String,
    },
}

/// The values of one tensor.
#[derive(Debug, Clone, PartialEq)]
pub enum TensorData {
    F32(Vec<f32>),
    U32(Vec<u32>),
}

impl TensorData {
    fn dtype_name(&self) -> &'static str {
        match self {
            TensorData::F32(_) => "F32",
            TensorData::U32(_) => "U32",
        }
    }

    fn len(&self) -> usize {
        match self {
            TensorData::F32(v) => v.len(),
            TensorData::U32(v) => v.len(),
        }
    }

    fn le_bytes(&self) -> Vec<u8> {
        match self {
            TensorData::F32(v) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
            TensorData::U32(v) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
        }
    }
}

/// A named tensor to write.
#[derive(Debug, Clone, PartialEq)]
pub struct NamedTensor {
    pub name: String,
    pub shape: Vec<usize>,
    pub data: TensorData,
}

impl NamedTensor {
    pub fn f32(name: impl Into<String>, shape: Vec<usize>, data: Vec<f32>) -> Self {
        Self {
            name: name.into(),
            shape,
            data: TensorData::F32(data),
        }
    }

    pub fn u32(name: impl Into<String>, shape: Vec<usize>, data: Vec<u32>) -> Self {
        Self {
            name: name.into(),
            shape,
            data: TensorData::U32(data),
        }
    }
}

/// Serialise tensors (sorted by name) and metadata (sorted by key) to safetensors bytes.
///
/// Panics never; a tensor whose data length disagrees with its shape is a caller bug
/// and is reported as an error.
pub fn serialize(
    tensors: &[NamedTensor],
    metadata: &BTreeMap<String, String>,
) -> Result<Vec<u8>, String> {
    let mut order: Vec<&NamedTensor> = tensors.iter().collect();
    order.sort_by(|a, b| a.name.cmp(&b.name));
    let mut header = String::from("{");
    let quote = |s: &str| serde_json::to_string(s).map_err(|e| e.to_string());
    if !metadata.is_empty() {
        header.push_str("\"__metadata__\":{");
        let entries: Result<Vec<String>, String> = metadata
            .iter()
            .map(|(k, v)| Ok(format!("{}:{}", quote(k)?, quote(v)?)))
            .collect();
        header.push_str(&entries?.join(","));
        header.push('}');
    }
    let mut offset = 0usize;
    let mut body = Vec::new();
    for (i, t) in order.iter().enumerate() {
        if t.shape.iter().product::<usize>() != t.data.len() {
            return Err(format!(
                "tensor `{}`: shape {:?} does not hold {} values",
                t.name,
                t.shape,
                t.data.len()
            ));
        }
        if i > 0 && order[i - 1].name == t.name {
            return Err(format!("tensor `{}` given twice", t.name));
        }
        let bytes = t.data.le_bytes();
        if !metadata.is_empty() || i > 0 {
            header.push(',');
        }
        let shape: Vec<String> = t.shape.iter().map(|d| d.to_string()).collect();
        header.push_str(&format!(
            "{}:{{\"dtype\":\"{}\",\"shape\":[{}],\"data_offsets\":[{},{}]}}",
            quote(&t.name)?,
            t.data.dtype_name(),
            shape.join(","),
            offset,
            offset + bytes.len()
        ));
        offset += bytes.len();
        body.extend_from_slice(&bytes);
    }
    header.push('}');
    while header.len() % 8 != 0 {
        header.push(' ');
    }
    let mut out = Vec::with_capacity(8 + header.len() + body.len());
    out.extend_from_slice(&(header.len() as u64).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    out.extend_from_slice(&body);
    Ok(out)
}

/// Typed, shape-checked access to the tensors of one safetensors file in memory.
pub struct TensorFile<'a> {
    path: PathBuf,
    st: SafeTensors<'a>,
    metadata: BTreeMap<String, String>,
}

impl<'a> TensorFile<'a> {
    /// Parse `bytes`; `path` is only used in messages.
    pub fn parse(path: &Path, bytes: &'a [u8]) -> Result<Self, TensorFileError> {
        let format = |e: safetensors::SafeTensorError| TensorFileError::Format {
            path: path.to_path_buf(),
            message: e.to_string(),
        };
        let (_, header) = SafeTensors::read_metadata(bytes).map_err(format)?;
        let metadata = header
            .metadata()
            .clone()
            .unwrap_or_default()
            .into_iter()
            .collect();
        let st = SafeTensors::deserialize(bytes).map_err(format)?;
        Ok(Self {
            path: path.to_path_buf(),
            st,
            metadata,
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    pub fn metadata(&self) -> &BTreeMap<String, String> {
        &self.metadata
    }

    pub fn has(&self, name: &str) -> bool {
        self.st.tensor(name).is_ok()
    }

    /// A format error about this file.
    pub fn format_err(&self, message: impl Into<String>) -> TensorFileError {
        TensorFileError::Format {
            path: self.path.clone(),
            message: message.into(),
        }
    }

    /// An error about tensor `name` of this file.
    pub fn tensor_err(&self, name: &str, message: impl Into<String>) -> TensorFileError {
        TensorFileError::Tensor {
            path: self.path.clone(),
            name: name.to_string(),
            message: message.into(),
        }
    }

    /// The tensor's shape and bytes; the shape is checked against `shape` unless `None`.
    fn raw(
        &self,
        name: &str,
        dtype: Dtype,
        shape: Option<&[Option<usize>]>,
    ) -> Result<(Vec<usize>, &'a [u8]), TensorFileError> {
        let view = self
            .st
            .tensor(name)
            .map_err(|_| self.tensor_err(name, "is missing"))?;
        if view.dtype() != dtype {
            return Err(self.tensor_err(
                name,
                format!("has dtype {:?}, expected {dtype:?}", view.dtype()),
            ));
        }
        let got = view.shape().to_vec();
        let Some(shape) = shape else {
            return Ok((got, view.data()));
        };
        let ok = got.len() == shape.len()
            && got
                .iter()
                .zip(shape)
                .all(|(g, s)| s.is_none_or(|s| s == *g));
        if !ok {
            let want: Vec<String> = shape
                .iter()
                .map(|s| s.map_or("_".to_string(), |d| d.to_string()))
                .collect();
            return Err(self.tensor_err(
                name,
                format!("has shape {got:?}, expected [{}]", want.join(", ")),
            ));
        }
        Ok((got, view.data()))
    }

    /// An F32 tensor whose shape matches `shape` (`None` = any size); values must be finite.
    pub fn f32s(
        &self,
        name: &str,
        shape: &[Option<usize>],
    ) -> Result<(Vec<usize>, Vec<f32>), TensorFileError> {
        self.f32s_checked(name, Some(shape))
    }

    /// An F32 tensor of any shape (the caller checks it); values must be finite.
    pub fn f32s_any_shape(&self, name: &str) -> Result<(Vec<usize>, Vec<f32>), TensorFileError> {
        self.f32s_checked(name, None)
    }

    fn f32s_checked(
        &self,
        name: &str,
        shape: Option<&[Option<usize>]>,
    ) -> Result<(Vec<usize>, Vec<f32>), TensorFileError> {
        let (s, d) = self.raw(name, Dtype::F32, shape)?;
        let v: Vec<f32> = d
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect();
        if let Some(i) = v.iter().position(|x| !x.is_finite()) {
            return Err(self.tensor_err(name, format!("holds a non-finite value at element {i}")));
        }
        Ok((s, v))
    }

    /// A U32 tensor whose shape matches `shape` (`None` = any size).
    pub fn u32s(
        &self,
        name: &str,
        shape: &[Option<usize>],
    ) -> Result<(Vec<usize>, Vec<u32>), TensorFileError> {
        self.u32s_checked(name, Some(shape))
    }

    /// A U32 tensor of any shape (the caller checks it).
    pub fn u32s_any_shape(&self, name: &str) -> Result<(Vec<usize>, Vec<u32>), TensorFileError> {
        self.u32s_checked(name, None)
    }

    fn u32s_checked(
        &self,
        name: &str,
        shape: Option<&[Option<usize>]>,
    ) -> Result<(Vec<usize>, Vec<u32>), TensorFileError> {
        let (s, d) = self.raw(name, Dtype::U32, shape)?;
        Ok((
            s,
            d.chunks_exact(4)
                .map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect(),
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn written_file_reads_back_with_the_crate() {
        let tensors = vec![
            NamedTensor::u32("zeta", vec![2], vec![7, 9]),
            NamedTensor::f32("alpha", vec![2, 2], vec![1.0, -2.5, 3.0, 0.0]),
        ];
        let mut meta = BTreeMap::new();
        meta.insert("b".to_string(), "2".to_string());
        meta.insert("a".to_string(), "\"quoted\"".to_string());
        let bytes = serialize(&tensors, &meta).unwrap();
        assert_eq!(bytes, serialize(&tensors, &meta).unwrap());
        let f = TensorFile::parse(Path::new("x.safetensors"), &bytes).unwrap();
        assert_eq!(f.metadata(), &meta);
        assert_eq!(
            f.f32s("alpha", &[Some(2), None]).unwrap().1,
            vec![1.0, -2.5, 3.0, 0.0]
        );
        assert_eq!(f.u32s("zeta", &[Some(2)]).unwrap().1, vec![7, 9]);
        let err = f
            .u32s("alpha", &[Some(2), Some(2)])
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("x.safetensors") && err.contains("alpha") && err.contains("dtype"),
            "{err}"
        );
        let err = f.f32s("alpha", &[Some(4)]).unwrap_err().to_string();
        assert!(err.contains("shape"), "{err}");
        // Header is 8-byte aligned, tensors in name order.
        let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
        assert_eq!(n % 8, 0);
        let header = std::str::from_utf8(&bytes[8..8 + n]).unwrap();
        assert!(header.find("alpha").unwrap() < header.find("zeta").unwrap());
    }

    #[test]
    fn shape_mismatch_is_refused_on_write() {
        let t = vec![NamedTensor::u32("a", vec![3], vec![1, 2])];
        assert!(serialize(&t, &BTreeMap::new()).is_err());
    }

    #[test]
    fn non_finite_values_are_refused_on_read() {
        let t = vec![NamedTensor::f32("w", vec![2], vec![1.0, f32::NAN])];
        let bytes = serialize(&t, &BTreeMap::new()).unwrap();
        let f = TensorFile::parse(Path::new("w.safetensors"), &bytes).unwrap();
        assert!(f.f32s("w", &[Some(2)]).is_err());
    }
}
