//! The ICT Face Model Light: loading, validation and region cropping.
//!
//! File format: `../shared/data/ict-face-light/README.md` (safetensors with
//! `neutral`, `faces`, `identity_basis`, `expression_basis`, `landmarks68`).
//! Also: random identities (truncated-normal coefficients, seeded) and
//! least-squares deformation transfer of the expression shapes to an identity
//! ([`DeformationTransfer`], in the `transfer` submodule).

mod transfer;

pub use transfer::{DeformationTransfer, TransferError};

use crate::mesh::{Mesh, rows3};
use crate::tensors::{TensorFile, TensorFileError};
use rand::Rng;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use std::path::{Path, PathBuf};

/// Identity coefficients are drawn from N(0, 1) truncated to `[-2.5, 2.5]`.
pub const IDENTITY_TRUNCATION: f32 = 2.5;

/// Face-model loading failures; each names the file.
#[derive(Debug, thiserror::Error)]
pub enum FaceModelError {
    #[error("cannot read face model {path}: {error}")]
    Io {
        path: PathBuf,
        error: std::io::Error,
    },
    #[error("face model {path} is not a valid safetensors file: {message}")]
    Format { path: PathBuf, message: String },
    #[error("face model {path}: tensor `{name}` {message}")]
    Tensor {
        path: PathBuf,
        name: String,
        message: String,
    },
    #[error("face model {path}: {message}")]
    Coefficients { path: PathBuf, message: String },
}

/// Which part of the ICT face to use.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Region {
    /// Vertices 0..6706 and the first 13120 triangles: a clean face mask.
    Narrow,
    /// All 9409 vertices.
    Full,
}

impl Region {
    pub fn as_str(self) -> &'static str {
        match self {
            Region::Narrow => "narrow",
            Region::Full => "full",
        }
    }
}

/// The morphable model, cropped to a region. Bases are offsets from `neutral`.
#[derive(Debug, Clone)]
pub struct FaceModel {
    pub path: PathBuf,
    pub region: Region,
    pub units: String,
    pub neutral: Mesh,
    /// [K][V] offsets per identity mode.
    pub identity_basis: Vec<Vec<[f32; 3]>>,
    /// [J][V] offsets per expression shape, in `expression_names` order.
    pub expression_basis: Vec<Vec<[f32; 3]>>,
    pub expression_names: Vec<String>,
    pub landmarks: Vec<u32>,
}

impl FaceModel {
    /// Load and validate the model, cropped to `region`.
    pub fn load(path: &Path, region: Region) -> Result<Self, FaceModelError> {
        let bytes = std::fs::read(path).map_err(|error| FaceModelError::Io {
            path: path.to_path_buf(),
            error,
        })?;
        Self::from_bytes(path, &bytes, region)
    }

    /// Parse a model from bytes already in memory; `path` is only for messages.
    pub fn from_bytes(path: &Path, bytes: &[u8], region: Region) -> Result<Self, FaceModelError> {
        let r = TensorFile::parse(path, bytes)?;
        let neutral_flat = r.f32s("neutral", &[None, Some(3)])?;
        let v_full = neutral_flat.0[0];
        let faces_flat = r.u32s("faces", &[None, Some(3)])?;
        let id_flat = r.f32s("identity_basis", &[None, Some(v_full), Some(3)])?;
        let ex_flat = r.f32s("expression_basis", &[None, Some(v_full), Some(3)])?;
        let lm = r.u32s("landmarks68", &[Some(68)])?;
        let meta = r.metadata().clone();
        let units = meta
            .get("units")
            .cloned()
            .unwrap_or_else(|| "cm".to_string());
        let expression_names: Vec<String> = meta
            .get("expression_names")
            .map(|s| serde_json::from_str(s))
            .transpose()
            .map_err(|e| {
                r.format_err(format!("metadata expression_names is not a JSON list: {e}"))
            })?
            .ok_or_else(|| r.format_err("metadata has no expression_names".to_string()))?;
        if expression_names.len() != ex_flat.0[0] {
            return Err(r
                .format_err(format!(
                    "{} expression names for {} expression shapes",
                    expression_names.len(),
                    ex_flat.0[0]
                ))
                .into());
        }
        let (v_keep, f_keep) = match region {
            Region::Full => (v_full, faces_flat.0[0]),
            Region::Narrow => (
                meta_usize(&r, &meta, "narrow_face_vertices")?,
                meta_usize(&r, &meta, "narrow_face_triangles")?,
            ),
        };
        if v_keep > v_full || f_keep > faces_flat.0[0] {
            return Err(r
                .format_err(format!(
                    "region {} ({v_keep} vertices, {f_keep} triangles) exceeds the model",
                    region.as_str()
                ))
                .into());
        }
        let vertices = rows3(&neutral_flat.1[..v_keep * 3]);
        let faces: Vec<[u32; 3]> = faces_flat.1[..f_keep * 3]
            .chunks_exact(3)
            .map(|c| [c[0], c[1], c[2]])
            .collect();
        if let Some(bad) = faces.iter().flatten().find(|&&i| i as usize >= v_keep) {
            return Err(r
                .tensor_err(
                    "faces",
                    format!("references vertex {bad} outside the region"),
                )
                .into());
        }
        if let Some(bad) = lm.1.iter().find(|&&i| i as usize >= v_keep) {
            return Err(r
                .tensor_err(
                    "landmarks68",
                    format!("holds vertex {bad} outside the region"),
                )
                .into());
        }
        let crop_basis = |flat: &[f32], k: usize| -> Vec<Vec<[f32; 3]>> {
            (0..k)
                .map(|i| rows3(&flat[i * v_full * 3..i * v_full * 3 + v_keep * 3]))
                .collect()
        };
        let model = FaceModel {
            path: path.to_path_buf(),
            region,
            units,
            neutral: Mesh::new(vertices, faces),
            identity_basis: crop_basis(&id_flat.1, id_flat.0[0]),
            expression_basis: crop_basis(&ex_flat.1, ex_flat.0[0]),
            expression_names,
            landmarks: lm.1,
        };
        model.check_finite()?;
        Ok(model)
    }

    fn check_finite(&self) -> Result<(), FaceModelError> {
        let err = |name: &str| FaceModelError::Tensor {
            path: self.path.clone(),
            name: name.to_string(),
            message: "holds NaN or infinite values".to_string(),
        };
        let finite = |vs: &[[f32; 3]]| vs.iter().flatten().all(|x| x.is_finite());
        if !finite(&self.neutral.vertices) {
            return Err(err("neutral"));
        }
        if !self.identity_basis.iter().all(|b| finite(b)) {
            return Err(err("identity_basis"));
        }
        if !self.expression_basis.iter().all(|b| finite(b)) {
            return Err(err("expression_basis"));
        }
        Ok(())
    }

    /// Index of an expression shape by its ARKit name.
    pub fn expression_index(&self, name: &str) -> Option<usize> {
        self.expression_names.iter().position(|n| n == name)
    }

    /// Number of identity modes.
    pub fn identity_modes(&self) -> usize {
        self.identity_basis.len()
    }

    /// Number of expression shapes.
    pub fn expression_count(&self) -> usize {
        self.expression_basis.len()
    }

    /// The identity's neutral face: `neutral + sum_k coefficients[k] * identity_basis[k]`.
    ///
    /// `coefficients` may be shorter than the number of modes (missing ones are 0),
    /// never longer.
    pub fn identity_neutral(&self, coefficients: &[f32]) -> Result<Vec<[f32; 3]>, FaceModelError> {
        if coefficients.len() > self.identity_basis.len() {
            return Err(FaceModelError::Coefficients {
                path: self.path.clone(),
                message: format!(
                    "{} identity coefficients for a model with {} identity modes",
                    coefficients.len(),
                    self.identity_basis.len()
                ),
            });
        }
        if let Some(bad) = coefficients.iter().find(|c| !c.is_finite()) {
            return Err(FaceModelError::Coefficients {
                path: self.path.clone(),
                message: format!("identity coefficient {bad} is not finite"),
            });
        }
        let mut out: Vec<[f64; 3]> = self
            .neutral
            .vertices
            .iter()
            .map(|v| [v[0] as f64, v[1] as f64, v[2] as f64])
            .collect();
        for (basis, &w) in self.identity_basis.iter().zip(coefficients) {
            if w == 0.0 {
                continue;
            }
            let w = w as f64;
            for (o, b) in out.iter_mut().zip(basis) {
                for k in 0..3 {
                    o[k] += w * b[k] as f64;
                }
            }
        }
        Ok(out
            .iter()
            .map(|v| [v[0] as f32, v[1] as f32, v[2] as f32])
            .collect())
    }

    /// A random identity's coefficients, reproducible from `(seed, identity)`.
    pub fn sample_identity(&self, seed: u64, identity: u64) -> Vec<f32> {
        let mut rng = identity_rng(seed, identity);
        sample_identity_coefficients(&mut rng, self.identity_basis.len(), IDENTITY_TRUNCATION)
    }
}

/// The random stream of identity `identity` under dataset seed `seed`.
pub fn identity_rng(seed: u64, identity: u64) -> ChaCha8Rng {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(identity);
    rng
}

/// `modes` coefficients, each N(0, 1) truncated to `[-truncation, truncation]` by rejection.
pub fn sample_identity_coefficients<R: Rng + ?Sized>(
    rng: &mut R,
    modes: usize,
    truncation: f32,
) -> Vec<f32> {
    let bound = truncation.abs().max(0.5);
    (0..modes)
        .map(|_| {
            loop {
                let x: f32 = rng.sample(StandardNormal);
                if x.abs() <= bound {
                    break x;
                }
            }
        })
        .collect()
}

fn meta_usize(
    r: &TensorFile<'_>,
    meta: &std::collections::BTreeMap<String, String>,
    key: &str,
) -> Result<usize, FaceModelError> {
    meta.get(key)
        .and_then(|s| s.trim().parse().ok())
        .ok_or_else(|| {
            r.format_err(format!("metadata `{key}` missing or not a number"))
                .into()
        })
}

impl From<TensorFileError> for FaceModelError {
    fn from(e: TensorFileError) -> Self {
        match e {
            TensorFileError::Format { path, message } => FaceModelError::Format { path, message },
            TensorFileError::Tensor {
                path,
                name,
                message,
            } => FaceModelError::Tensor {
                path,
                name,
                message,
            },
        }
    }
}

/// Test support: the real face model, shared (loaded once), or `None` with a
/// message when it is absent (a failure when `FC4DFS_REQUIRE_FACE_MODEL=1`).
#[cfg(test)]
pub(crate) mod test_support {
    use super::*;
    use std::sync::OnceLock;

    pub(crate) fn model_path() -> Option<PathBuf> {
        let p = crate::face_model_path();
        if p.exists() {
            Some(p)
        } else if std::env::var("FC4DFS_REQUIRE_FACE_MODEL").as_deref() == Ok("1") {
            panic!("face model required but missing at {}", p.display());
        } else {
            eprintln!(
                "skipping: face model not found at {} (set FC4DFS_FACE_MODEL)",
                p.display()
            );
            None
        }
    }

    /// The narrow-region model and its deformation transfer, built once.
    pub(crate) fn model_and_transfer() -> Option<&'static (FaceModel, DeformationTransfer)> {
        static CELL: OnceLock<Option<(FaceModel, DeformationTransfer)>> = OnceLock::new();
        let p = model_path()?;
        CELL.get_or_init(|| {
            let m = FaceModel::load(&p, Region::Narrow).expect("face model loads");
            let dt = DeformationTransfer::from_model(&m).expect("transfer builds");
            Some((m, dt))
        })
        .as_ref()
    }
}

#[cfg(test)]
mod tests {
    use super::test_support::{model_and_transfer, model_path};
    use super::*;
    use std::collections::HashMap;

    #[test]
    fn loads_narrow_region() {
        let Some(p) = model_path() else { return };
        let m = FaceModel::load(&p, Region::Narrow).unwrap();
        assert_eq!(m.neutral.vertices.len(), 6706);
        assert_eq!(m.neutral.faces.len(), 13120);
        assert_eq!(m.identity_basis.len(), 100);
        assert_eq!(m.expression_basis.len(), 55);
        assert_eq!(m.landmarks.len(), 68);
        // Multi-PIE landmark 30 is the nose tip: on the midline, almost the frontmost vertex.
        let tip = m.neutral.vertices[m.landmarks[30] as usize];
        let max_z = m
            .neutral
            .vertices
            .iter()
            .map(|v| v[2])
            .fold(f32::MIN, f32::max);
        assert!(tip[0].abs() < 1e-3 && max_z - tip[2] < 0.1, "tip {tip:?}");
        assert!(m.expression_index("jawOpen").is_some());
    }

    #[test]
    fn truncated_file_is_an_error() {
        let Some(p) = model_path() else { return };
        let bytes = std::fs::read(&p).unwrap();
        let err = FaceModel::from_bytes(&p, &bytes[..bytes.len() / 2], Region::Narrow).unwrap_err();
        assert!(matches!(err, FaceModelError::Format { .. }), "{err}");
    }

    #[test]
    fn missing_file_is_an_io_error_naming_it() {
        let err =
            FaceModel::load(Path::new("/nonexistent/ict.safetensors"), Region::Narrow).unwrap_err();
        assert!(matches!(err, FaceModelError::Io { .. }), "{err}");
        assert!(err.to_string().contains("/nonexistent/ict.safetensors"));
    }

    /// A tiny model file: 4 vertices, 2 triangles, `v_expr` vertices in the expression basis.
    fn tiny_model(v_expr: usize, names: &[&str]) -> Vec<u8> {
        use safetensors::Dtype;
        use safetensors::tensor::TensorView;
        let f32b = |v: &[f32]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
        let u32b = |v: &[u32]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
        let neutral = f32b(&[0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 1.0, 1.0, 0.0, 0.0, 1.0, 0.0]);
        let faces = u32b(&[0, 1, 2, 0, 2, 3]);
        let id = f32b(&[0.1; 2 * 4 * 3]);
        let ex = f32b(&vec![0.2; v_expr * 3]);
        let lm = u32b(&[0; 68]);
        let tensors = vec![
            (
                "neutral",
                TensorView::new(Dtype::F32, vec![4, 3], &neutral).unwrap(),
            ),
            (
                "faces",
                TensorView::new(Dtype::U32, vec![2, 3], &faces).unwrap(),
            ),
            (
                "identity_basis",
                TensorView::new(Dtype::F32, vec![2, 4, 3], &id).unwrap(),
            ),
            (
                "expression_basis",
                TensorView::new(Dtype::F32, vec![1, v_expr, 3], &ex).unwrap(),
            ),
            (
                "landmarks68",
                TensorView::new(Dtype::U32, vec![68], &lm).unwrap(),
            ),
        ];
        let mut meta = HashMap::new();
        meta.insert(
            "expression_names".to_string(),
            serde_json::to_string(names).unwrap(),
        );
        meta.insert("narrow_face_vertices".to_string(), "4".to_string());
        meta.insert("narrow_face_triangles".to_string(), "2".to_string());
        safetensors::serialize(tensors, Some(meta)).unwrap()
    }

    #[test]
    fn mis_shaped_tensors_are_errors_naming_the_tensor() {
        let p = Path::new("tiny.safetensors");
        let ok = FaceModel::from_bytes(p, &tiny_model(4, &["jawOpen"]), Region::Narrow).unwrap();
        assert_eq!(ok.neutral.vertices.len(), 4);
        let err =
            FaceModel::from_bytes(p, &tiny_model(5, &["jawOpen"]), Region::Narrow).unwrap_err();
        assert!(
            matches!(&err, FaceModelError::Tensor { name, .. } if name == "expression_basis"),
            "{err}"
        );
        assert!(err.to_string().contains("tiny.safetensors"));
        let err =
            FaceModel::from_bytes(p, &tiny_model(4, &["a", "b"]), Region::Narrow).unwrap_err();
        assert!(matches!(err, FaceModelError::Format { .. }), "{err}");
        let err = FaceModel::from_bytes(p, b"not a safetensors file", Region::Narrow).unwrap_err();
        assert!(matches!(err, FaceModelError::Format { .. }), "{err}");
    }

    #[test]
    fn identity_coefficients_are_reproducible_and_truncated() {
        let a = sample_identity_coefficients(&mut identity_rng(7, 3), 100, IDENTITY_TRUNCATION);
        let b = sample_identity_coefficients(&mut identity_rng(7, 3), 100, IDENTITY_TRUNCATION);
        assert_eq!(a, b);
        assert_ne!(
            a,
            sample_identity_coefficients(&mut identity_rng(8, 3), 100, IDENTITY_TRUNCATION)
        );
        assert_ne!(
            a,
            sample_identity_coefficients(&mut identity_rng(7, 4), 100, IDENTITY_TRUNCATION)
        );
        let many: Vec<f32> = (0..200)
            .flat_map(|i| {
                sample_identity_coefficients(&mut identity_rng(1, i), 100, IDENTITY_TRUNCATION)
            })
            .collect();
        assert!(many.iter().all(|w| w.abs() <= 2.5));
        let mean = many.iter().sum::<f32>() / many.len() as f32;
        let var = many.iter().map(|w| (w - mean).powi(2)).sum::<f32>() / many.len() as f32;
        assert!(mean.abs() < 0.03, "mean {mean}");
        // N(0,1) truncated at +-2.5 has variance 1 - 5 phi(2.5) / (2 Phi(2.5) - 1) = 0.9113
        assert!((var - 0.9113).abs() < 0.03, "variance {var}");
    }

    #[test]
    fn sampled_identity_is_reproducible_and_differs_from_generic() {
        let Some((m, _)) = model_and_transfer() else {
            return;
        };
        let c1 = m.sample_identity(11, 0);
        assert_eq!(c1, m.sample_identity(11, 0));
        assert_eq!(c1.len(), 100);
        let n1 = m.identity_neutral(&c1).unwrap();
        assert_eq!(n1, m.identity_neutral(&m.sample_identity(11, 0)).unwrap());
        let n2 = m.identity_neutral(&m.sample_identity(11, 1)).unwrap();
        let diff = |a: &[[f32; 3]], b: &[[f32; 3]]| {
            a.iter()
                .zip(b)
                .map(|(x, y)| (0..3).map(|k| (x[k] - y[k]).abs()).fold(0.0f32, f32::max))
                .fold(0.0f32, f32::max)
        };
        assert!(
            diff(&n1, &m.neutral.vertices) > 0.1,
            "identity moved less than 1 mm"
        );
        assert!(diff(&n1, &n2) > 0.1);
        assert_eq!(m.identity_neutral(&[]).unwrap(), m.neutral.vertices);
        assert!(m.identity_neutral(&[0.0; 101]).is_err());
        assert!(m.identity_neutral(&[f32::NAN]).is_err());
    }

    #[test]
    fn transfer_to_the_generic_face_returns_the_basis() {
        let Some((m, dt)) = model_and_transfer() else {
            return;
        };
        let out = dt.transfer_all(&m.neutral.vertices).unwrap();
        let mut worst = 0.0f32;
        for (u, d) in out.iter().zip(&m.expression_basis) {
            for (a, b) in u.iter().zip(d) {
                for k in 0..3 {
                    worst = worst.max((a[k] - b[k]).abs());
                }
            }
        }
        eprintln!("generic transfer: max |u - d| = {worst:e} cm");
        assert!(worst < 1e-5, "max deviation {worst} cm");
    }

    #[test]
    fn transfer_to_a_scaled_face_scales_the_offsets() {
        let Some((m, dt)) = model_and_transfer() else {
            return;
        };
        let n = m.neutral.vertices.len() as f64;
        let c: [f64; 3] = std::array::from_fn(|k| {
            m.neutral.vertices.iter().map(|v| v[k] as f64).sum::<f64>() / n
        });
        let scaled: Vec<[f32; 3]> = m
            .neutral
            .vertices
            .iter()
            .map(|v| std::array::from_fn(|k| (c[k] + 1.1 * (v[k] as f64 - c[k])) as f32))
            .collect();
        let out = dt.transfer_all(&scaled).unwrap();
        let mut worst = 0.0f64;
        for (s, (u, d)) in out.iter().zip(&m.expression_basis).enumerate() {
            let (mut num, mut den) = (0.0f64, 0.0f64);
            for (a, b) in u.iter().zip(d) {
                for k in 0..3 {
                    let want = 1.1 * b[k] as f64;
                    num += (a[k] as f64 - want).powi(2);
                    den += want * want;
                }
            }
            if den > 0.0 {
                let rel = (num / den).sqrt();
                assert!(
                    rel < 1e-4,
                    "shape {} ({}): relative error {rel:e}",
                    s,
                    m.expression_names[s]
                );
                worst = worst.max(rel);
            }
        }
        eprintln!("scaled transfer: worst relative error {worst:e}");
    }

    #[test]
    fn transfer_to_sampled_identities_changes_offsets_moderately() {
        let Some((m, dt)) = model_and_transfer() else {
            return;
        };
        let (mut rel_l2, mut rel_l1, mut count, mut max_change) = (0.0f64, 0.0f64, 0usize, 0.0f32);
        for i in 0..10 {
            let neutral = m.identity_neutral(&m.sample_identity(99, i)).unwrap();
            let out = dt.transfer_all(&neutral).unwrap();
            for (u, d) in out.iter().zip(&m.expression_basis) {
                let (mut e1, mut d1, mut e2, mut d2) = (0.0f64, 0.0f64, 0.0f64, 0.0f64);
                for (a, b) in u.iter().zip(d) {
                    let e = ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2))
                        as f64;
                    let n = (b[0] * b[0] + b[1] * b[1] + b[2] * b[2]) as f64;
                    max_change = max_change.max(e.sqrt() as f32);
                    (e1, d1, e2, d2) = (e1 + e.sqrt(), d1 + n.sqrt(), e2 + e, d2 + n);
                }
                if d2 > 1e-12 {
                    rel_l2 += (e2 / d2).sqrt();
                    rel_l1 += e1 / d1;
                    count += 1;
                }
            }
        }
        let (l2, l1) = (rel_l2 / count as f64, rel_l1 / count as f64);
        eprintln!(
            "10 identities x 55 shapes: |u - d| / |d| = {:.2}% on average (L1 ratio {:.2}%), max change {:.2} mm",
            100.0 * l2,
            100.0 * l1,
            10.0 * max_change
        );
        assert_eq!(count, 550);
        assert!((0.02..=0.15).contains(&l2), "mean relative change {l2}");
        assert!(max_change < 1.0, "max change {max_change} cm");
    }

    #[test]
    fn stretch_damping_touches_few_triangles() {
        let Some((m, dt)) = model_and_transfer() else {
            return;
        };
        let counts = dt.damping_counts();
        let jaw = m.expression_index("jawOpen").unwrap();
        assert!(
            counts[jaw].2 > 0,
            "jawOpen tears the lip corners apart: some triangles are fully damped"
        );
        for (s, &(deformed, damped, _)) in counts.iter().enumerate() {
            assert!(
                damped * 10 < deformed.max(1),
                "{}: {damped} of {deformed} triangles damped",
                m.expression_names[s]
            );
        }
    }
}
