//! A bundle's network weight files on disk: their dtypes checked (f32 or f16, every loader
//! upcasts to f32) and rewritten in another dtype by `bundle pack --weights-dtype`.

use super::manifest::WeightsDtype;
use crate::files::{FileError, write_atomic};
use safetensors::tensor::TensorView;
use safetensors::{Dtype, SafeTensors};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// Why a weights file was refused or could not be rewritten; every variant names the file.
#[derive(Debug, thiserror::Error)]
pub enum WeightsError {
    #[error(transparent)]
    Io(#[from] FileError),
    #[error("bundle {}: cannot be read as safetensors: {message}", path.display())]
    Format { path: PathBuf, message: String },
    #[error(
        "bundle {}: tensor `{tensor}` is {dtype}; network weights must be F32 or F16",
        path.display()
    )]
    Dtype {
        path: PathBuf,
        tensor: String,
        dtype: String,
    },
    #[error(
        "bundle {}: tensor `{tensor}` holds {value}, beyond f16's range (65504): keep it f32",
        path.display()
    )]
    F16Overflow {
        path: PathBuf,
        tensor: String,
        value: f32,
    },
}

fn format_err(path: &Path, e: impl std::fmt::Display) -> WeightsError {
    WeightsError::Format {
        path: path.to_path_buf(),
        message: e.to_string(),
    }
}

/// Check that every tensor of the safetensors `bytes` (read from `path`) is F32 or F16.
pub fn check_float_dtypes(path: &Path, bytes: &[u8]) -> Result<(), WeightsError> {
    let (_, header) = SafeTensors::read_metadata(bytes).map_err(|e| format_err(path, e))?;
    let mut infos: Vec<_> = header.tensors().into_iter().collect();
    infos.sort_by(|a, b| a.0.cmp(&b.0));
    for (name, info) in infos {
        if !matches!(info.dtype, Dtype::F32 | Dtype::F16) {
            return Err(WeightsError::Dtype {
                path: path.to_path_buf(),
                tensor: name,
                dtype: info.dtype.to_string(),
            });
        }
    }
    Ok(())
}

/// What a rewrite did to one file.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Converted {
    /// Tensors whose dtype changed.
    pub tensors: usize,
    /// File size before and after, in bytes.
    pub bytes_before: u64,
    pub bytes_after: u64,
}

/// Rewrite the weights file `path` so that its float tensors are `to`, except those for which
/// `keep_f32(name)` holds (stored f32 whatever `to` is). The file's metadata is kept; a file
/// already in that form is left untouched (packing twice is a no-op); otherwise it is replaced
/// atomically. f16 -> f32 is exact but does not bring back the precision f16 dropped.
pub fn convert_weights_file(
    path: &Path,
    to: WeightsDtype,
    keep_f32: &dyn Fn(&str) -> bool,
) -> Result<Converted, WeightsError> {
    let bytes = std::fs::read(path).map_err(|e| FileError::new(path, e))?;
    check_float_dtypes(path, &bytes)?;
    let st = SafeTensors::deserialize(&bytes).map_err(|e| format_err(path, e))?;
    let (_, header) = SafeTensors::read_metadata(&bytes).map_err(|e| format_err(path, e))?;
    let metadata: Option<HashMap<String, String>> = header.metadata().clone();
    let mut changed = 0;
    let mut converted: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> = Vec::new();
    let mut tensors = st.tensors();
    tensors.sort_by(|a, b| a.0.cmp(&b.0));
    for (name, view) in &tensors {
        let target = match (to, keep_f32(name)) {
            (WeightsDtype::F16, false) => Dtype::F16,
            _ => Dtype::F32,
        };
        let data = match (view.dtype(), target) {
            (Dtype::F32, Dtype::F16) => f32_to_f16_bytes(path, name, view.data())?,
            (Dtype::F16, Dtype::F32) => f16_to_f32_bytes(view.data()),
            _ => continue,
        };
        changed += 1;
        converted.push((name.clone(), target, view.shape().to_vec(), data));
    }
    let before = bytes.len() as u64;
    if changed == 0 {
        return Ok(Converted {
            tensors: 0,
            bytes_before: before,
            bytes_after: before,
        });
    }
    let mut views: Vec<(String, TensorView<'_>)> = Vec::with_capacity(tensors.len());
    for (name, dtype, shape, data) in &converted {
        let view = TensorView::new(*dtype, shape.clone(), data).map_err(|e| format_err(path, e))?;
        views.push((name.clone(), view));
    }
    for (name, view) in &tensors {
        if !converted.iter().any(|c| &c.0 == name) {
            views.push((name.clone(), view.clone()));
        }
    }
    let out = safetensors::serialize(views, metadata).map_err(|e| format_err(path, e))?;
    write_atomic(path, &out)?;
    Ok(Converted {
        tensors: changed,
        bytes_before: before,
        bytes_after: out.len() as u64,
    })
}

/// Little-endian f32 values as little-endian f16 (round to nearest even); a finite value
/// that f16 cannot hold is refused rather than stored as infinity.
fn f32_to_f16_bytes(path: &Path, name: &str, data: &[u8]) -> Result<Vec<u8>, WeightsError> {
    let mut out = Vec::with_capacity(data.len() / 2);
    for chunk in data.chunks_exact(4) {
        let x = f32::from_le_bytes([chunk[0], chunk[1], chunk[2], chunk[3]]);
        let h = half::f16::from_f32(x);
        if x.is_finite() && !h.is_finite() {
            return Err(WeightsError::F16Overflow {
                path: path.to_path_buf(),
                tensor: name.to_string(),
                value: x,
            });
        }
        out.extend_from_slice(&h.to_le_bytes());
    }
    Ok(out)
}

/// Little-endian f16 values as little-endian f32 (exact).
fn f16_to_f32_bytes(data: &[u8]) -> Vec<u8> {
    data.chunks_exact(2)
        .flat_map(|c| {
            half::f16::from_le_bytes([c[0], c[1]])
                .to_f32()
                .to_le_bytes()
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write(path: &Path, tensors: &[(&str, Dtype, Vec<usize>, Vec<u8>)]) {
        let views: Vec<_> = tensors
            .iter()
            .map(|(n, d, s, b)| (n.to_string(), TensorView::new(*d, s.clone(), b).unwrap()))
            .collect();
        let mut meta = HashMap::new();
        meta.insert("config".to_string(), "{}".to_string());
        std::fs::write(path, safetensors::serialize(views, Some(meta)).unwrap()).unwrap();
    }

    fn f32_bytes(v: &[f32]) -> Vec<u8> {
        v.iter().flat_map(|x| x.to_le_bytes()).collect()
    }

    #[test]
    fn f16_halves_the_values_keeps_metadata_and_twice_is_a_no_op() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("w.safetensors");
        let w: Vec<f32> = (0..256).map(|i| (i as f32 - 128.0) * 0.013).collect();
        write(
            &path,
            &[
                ("a.weight", Dtype::F32, vec![16, 16], f32_bytes(&w)),
                ("prior.basis", Dtype::F32, vec![256], f32_bytes(&w)),
            ],
        );
        let keep = |n: &str| n.starts_with("prior.");
        let c = convert_weights_file(&path, WeightsDtype::F16, &keep).unwrap();
        assert_eq!(c.tensors, 1);
        assert!(c.bytes_after < c.bytes_before);
        let bytes = std::fs::read(&path).unwrap();
        let (_, header) = SafeTensors::read_metadata(&bytes).unwrap();
        assert_eq!(header.metadata().as_ref().unwrap()["config"], "{}");
        let st = SafeTensors::deserialize(&bytes).unwrap();
        let a = st.tensor("a.weight").unwrap();
        assert_eq!((a.dtype(), a.shape()), (Dtype::F16, &[16usize, 16][..]));
        assert_eq!(st.tensor("prior.basis").unwrap().dtype(), Dtype::F32);
        for (got, want) in f16_to_f32_bytes(a.data()).chunks_exact(4).zip(&w) {
            let got = f32::from_le_bytes([got[0], got[1], got[2], got[3]]);
            assert!((got - want).abs() <= want.abs() * 1e-3, "{got} {want}");
        }
        let again = convert_weights_file(&path, WeightsDtype::F16, &keep).unwrap();
        assert_eq!(again.tensors, 0);
        assert_eq!(std::fs::read(&path).unwrap(), bytes);
        // and back: f32 again, the f16 values exactly
        let back = convert_weights_file(&path, WeightsDtype::F32, &keep).unwrap();
        assert_eq!(back.tensors, 1);
        check_float_dtypes(&path, &std::fs::read(&path).unwrap()).unwrap();
    }

    #[test]
    fn other_dtypes_and_f16_overflow_are_typed_errors() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("w.safetensors");
        write(&path, &[("ids", Dtype::U32, vec![2], vec![0; 8])]);
        let bytes = std::fs::read(&path).unwrap();
        let err = check_float_dtypes(&path, &bytes).unwrap_err();
        assert!(matches!(err, WeightsError::Dtype { .. }), "{err}");
        let msg = err.to_string();
        assert!(msg.contains("w.safetensors") && msg.contains("`ids`") && msg.contains("U32"));
        let err = convert_weights_file(&path, WeightsDtype::F16, &|_| false).unwrap_err();
        assert!(matches!(err, WeightsError::Dtype { .. }), "{err}");

        write(
            &path,
            &[("big", Dtype::F32, vec![2], f32_bytes(&[1.0, 1e6]))],
        );
        let before = std::fs::read(&path).unwrap();
        let err = convert_weights_file(&path, WeightsDtype::F16, &|_| false).unwrap_err();
        assert!(matches!(err, WeightsError::F16Overflow { .. }), "{err}");
        assert_eq!(
            std::fs::read(&path).unwrap(),
            before,
            "a refused file is left as it was"
        );

        std::fs::write(&path, b"not a safetensors file").unwrap();
        let err = check_float_dtypes(&path, b"not a safetensors file").unwrap_err();
        assert!(matches!(err, WeightsError::Format { .. }), "{err}");
    }
}
