//! The `pca` decoder baseline: a linear PCA model of training displacements (or meshes) whose coefficients are fitted to the landmarks by ridge least squares.
//!
//! Each training frame gives a joint row `y = [x_mesh (3V), x_lm (3L)]`: for
//! [`PcaTarget::Displacement`] the mesh displacement `M_t - M_0` and the landmark
//! displacement `lm_t - lm_0`; for [`PcaTarget::Mesh`] the absolute mesh `M_t` and landmarks
//! `lm_t`. PCA of the rows (mean `mu`, orthonormal basis `B` `[K, 3V+3L]`, from the Gram
//! matrix's eigen-decomposition in f64) gives `y ~ mu + B^T c`. At decode time the
//! coefficients are the ridge solution on the landmark block `B_L`:
//! `c = (B_L B_L^T + alpha I)^-1 B_L (x_lm - mu_L)` with `alpha = ridge * trace(B_L B_L^T) / K`,
//! and the output is `mu_M + B_M^T c` (minus `M_0` for the mesh target). The whole map is
//! one precomputed `[3L, 3V]` matrix, so decoding is a single matmul.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Tensor};
use faer::{Mat, Side};
use serde::{Deserialize, Serialize};

use super::{DecoderError, IdentityFeatures, MeshDecoder};

/// Errors of fitting, loading or running the PCA decoder.
#[derive(Debug, thiserror::Error)]
pub enum PcaError {
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    #[error("PCA needs at least 2 training frames, got {0}")]
    TooFewFrames(usize),
    #[error(
        "PCA is fitted from at most {MAX_FIT_FRAMES} frames (an N x N Gram matrix), got {0}; sample fewer"
    )]
    TooManyFrames(usize),
    #[error("PCA training frame {index}: {what} has {got} values, expected {expected}")]
    FrameSize {
        index: usize,
        what: &'static str,
        got: usize,
        expected: usize,
    },
    #[error("PCA training data contains a non-finite value (frame {0})")]
    NonFinite(usize),
    #[error("PCA training data has no variance")]
    NoVariance,
    #[error("eigen-decomposition failed: {0}")]
    Eigen(String),
    #[error("PCA file {path}: {message}")]
    File { path: String, message: String },
}

/// What the PCA models.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum PcaTarget {
    /// Displacements from the neutral (mesh and landmarks).
    #[default]
    Displacement,
    /// Absolute meshes and landmarks.
    Mesh,
}

/// PCA decoder hyper-parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct PcaConfig {
    pub target: PcaTarget,
    /// Number of principal components kept (at most; fewer when the data has lower rank).
    pub components: usize,
    /// Ridge strength relative to the mean diagonal of `B_L B_L^T`.
    pub ridge: f64,
    /// Eigenvalues below `rank_tolerance * largest` are treated as zero.
    pub rank_tolerance: f64,
}

impl Default for PcaConfig {
    fn default() -> Self {
        Self {
            target: PcaTarget::Displacement,
            components: 40,
            ridge: 1e-3,
            rank_tolerance: 1e-10,
        }
    }
}

/// Most frames [`PcaDecoder::fit`] accepts (its Gram matrix is `N x N` f64: 512 MiB at this size).
pub const MAX_FIT_FRAMES: usize = 8192;

/// Training rows for [`PcaDecoder::fit`], built frame by frame.
#[derive(Debug, Clone)]
pub struct PcaFitData {
    target: PcaTarget,
    vertex_count: usize,
    landmark_count: usize,
    rows: Vec<f64>,
    count: usize,
}

impl PcaFitData {
    pub fn new(target: PcaTarget, vertex_count: usize, landmark_count: usize) -> Self {
        Self {
            target,
            vertex_count,
            landmark_count,
            rows: Vec::new(),
            count: 0,
        }
    }

    /// Number of frames pushed.
    pub fn len(&self) -> usize {
        self.count
    }

    pub fn is_empty(&self) -> bool {
        self.count == 0
    }

    fn width(&self) -> usize {
        3 * (self.vertex_count + self.landmark_count)
    }

    /// Adds one frame; all slices are flat xyz (`neutral`, `displacement`: 3V; `lm0`, `delta_lm`: 3L).
    pub fn push_frame(
        &mut self,
        neutral: &[f32],
        lm0: &[f32],
        displacement: &[f32],
        delta_lm: &[f32],
    ) -> Result<(), PcaError> {
        let index = self.count;
        let (nv, nl) = (3 * self.vertex_count, 3 * self.landmark_count);
        for (what, got, expected) in [
            ("neutral", neutral.len(), nv),
            ("displacement", displacement.len(), nv),
            ("lm0", lm0.len(), nl),
            ("delta_lm", delta_lm.len(), nl),
        ] {
            if got != expected {
                return Err(PcaError::FrameSize {
                    index,
                    what,
                    got,
                    expected,
                });
            }
        }
        let start = self.rows.len();
        match self.target {
            PcaTarget::Displacement => {
                self.rows
                    .extend(displacement.iter().chain(delta_lm).map(|&v| v as f64));
            }
            PcaTarget::Mesh => {
                let mesh = neutral
                    .iter()
                    .zip(displacement)
                    .map(|(a, b)| *a as f64 + *b as f64);
                let lm = lm0.iter().zip(delta_lm).map(|(a, b)| *a as f64 + *b as f64);
                self.rows.extend(mesh.chain(lm));
            }
        }
        if self.rows[start..].iter().any(|v| !v.is_finite()) {
            self.rows.truncate(start);
            return Err(PcaError::NonFinite(index));
        }
        self.count += 1;
        Ok(())
    }

    /// Adds every frame of a batch: `neutral` `[1,V,3]`, `lm0` `[68,3]`, `displacement` `[T,V,3]`, `delta_lm` `[T,68,3]`.
    pub fn push_tensors(
        &mut self,
        neutral: &Tensor,
        lm0: &Tensor,
        displacement: &Tensor,
        delta_lm: &Tensor,
    ) -> Result<(), PcaError> {
        let neutral: Vec<f32> = neutral.flatten_all()?.to_vec1()?;
        let lm0: Vec<f32> = lm0.flatten_all()?.to_vec1()?;
        let frames = displacement.dim(0)?;
        let disp: Vec<f32> = displacement.flatten_all()?.to_vec1()?;
        let dlm: Vec<f32> = delta_lm.flatten_all()?.to_vec1()?;
        let (nv, nl) = (3 * self.vertex_count, 3 * self.landmark_count);
        if disp.len() != frames * nv || dlm.len() != frames * nl {
            return Err(PcaError::FrameSize {
                index: self.count,
                what: "batch",
                got: disp.len() + dlm.len(),
                expected: frames * (nv + nl),
            });
        }
        for t in 0..frames {
            self.push_frame(
                &neutral,
                &lm0,
                &disp[t * nv..(t + 1) * nv],
                &dlm[t * nl..(t + 1) * nl],
            )?;
        }
        Ok(())
    }
}

/// The fitted PCA decoder.
#[derive(Debug, Clone)]
pub struct PcaDecoder {
    config: PcaConfig,
    vertex_count: usize,
    landmark_count: usize,
    mean: Tensor,
    basis: Tensor,
    singular_values: Tensor,
    /// `mu_M` `[1, 3V]`, `mu_L` `[1, 3L]`.
    mean_mesh: Tensor,
    mean_lm: Tensor,
    /// `(B_M^T (B_L B_L^T + alpha I)^-1 B_L)^T`: `[3L, 3V]`.
    regressor_t: Tensor,
    /// The same map in factored form: `B_L^T (B_L B_L^T + alpha I)^-1` `[3L, K]` and `B_M` `[K, 3V]`.
    coef: Tensor,
    basis_mesh: Tensor,
}

impl PcaDecoder {
    /// Fits the PCA and the landmark regressor.
    pub fn fit(config: PcaConfig, data: &PcaFitData) -> Result<Self, PcaError> {
        let n = data.count;
        if n < 2 {
            return Err(PcaError::TooFewFrames(n));
        }
        if n > MAX_FIT_FRAMES {
            return Err(PcaError::TooManyFrames(n));
        }
        let width = data.width();
        let dev = Device::Cpu;
        let x = Tensor::from_slice(&data.rows, (n, width), &dev)?;
        let mean = x.mean_keepdim(0)?;
        let centred = x.broadcast_sub(&mean)?;
        let gram = centred.matmul(&centred.t()?)?; // [N, N]
        let (vectors, values) = top_eigen(&gram, config.components.max(1), config.rank_tolerance)?;
        let k = values.len();
        let sigma: Vec<f64> = values.iter().map(|v| v.sqrt()).collect();
        let inv_sigma = Tensor::from_iter(sigma.iter().map(|s| 1.0 / s), &dev)?.reshape((k, 1))?;
        let u = Tensor::from_vec(vectors, (n, k), &dev)?;
        let basis = u.t()?.matmul(&centred)?.broadcast_mul(&inv_sigma)?; // [K, width], orthonormal rows
        let singular_values = Tensor::from_vec(sigma, k, &dev)?;
        Self::from_parts(
            config,
            data.vertex_count,
            data.landmark_count,
            mean.squeeze(0)?.to_dtype(DType::F32)?,
            basis.to_dtype(DType::F32)?,
            singular_values.to_dtype(DType::F32)?,
        )
    }

    /// Assembles a decoder from a mean `[W]`, basis `[K, W]` and singular values `[K]` (W = 3V + 3L).
    fn from_parts(
        config: PcaConfig,
        vertex_count: usize,
        landmark_count: usize,
        mean: Tensor,
        basis: Tensor,
        singular_values: Tensor,
    ) -> Result<Self, PcaError> {
        let (nv, nl) = (3 * vertex_count, 3 * landmark_count);
        let b = basis.to_dtype(DType::F64)?;
        let k = b.dim(0)?;
        let b_mesh = b.narrow(1, 0, nv)?;
        let b_lm = b.narrow(1, nv, nl)?;
        let a = b_lm.matmul(&b_lm.t()?)?; // [K, K]
        let trace: f64 = a
            .to_vec2::<f64>()?
            .iter()
            .enumerate()
            .map(|(i, r)| r[i])
            .sum();
        let alpha = config.ridge * trace / k as f64;
        let inverse = ridge_inverse(&a, alpha)?;
        let coef = b_lm.t()?.matmul(&inverse)?;
        let regressor_t = coef.matmul(&b_mesh)?.to_dtype(DType::F32)?;
        let coef = coef.to_dtype(DType::F32)?;
        let basis_mesh = b_mesh.to_dtype(DType::F32)?;
        let mean_mesh = mean.narrow(0, 0, nv)?.reshape((1, nv))?;
        let mean_lm = mean.narrow(0, nv, nl)?.reshape((1, nl))?;
        Ok(Self {
            config,
            vertex_count,
            landmark_count,
            mean,
            basis,
            singular_values,
            mean_mesh,
            mean_lm,
            regressor_t,
            coef,
            basis_mesh,
        })
    }

    /// The displacement map in factored form, for a linear prior:
    /// `D = ((delta - mu_L) C) B_M + mu_M` as `[mu_L [1, 3L], C [3L, K], B_M [K, 3V], mu_M [1, 3V]]`.
    /// Only a [`PcaTarget::Displacement`] model is a map of the displacements alone.
    pub fn linear_parts(&self) -> Result<[Tensor; 4], PcaError> {
        if self.config.target != PcaTarget::Displacement {
            return Err(PcaError::File {
                path: "(fitted model)".into(),
                message: "only a displacement PCA is a linear prior".into(),
            });
        }
        Ok([
            self.mean_lm.clone(),
            self.coef.clone(),
            self.basis_mesh.contiguous()?,
            self.mean_mesh.clone(),
        ])
    }

    pub fn config(&self) -> &PcaConfig {
        &self.config
    }

    /// Number of components actually kept.
    pub fn components(&self) -> usize {
        self.basis.dims()[0]
    }

    pub fn landmark_count(&self) -> usize {
        self.landmark_count
    }

    /// Singular values of the centred training rows, largest first.
    pub fn singular_values(&self) -> Result<Vec<f32>, PcaError> {
        Ok(self.singular_values.to_vec1()?)
    }

    /// Writes `mean`, `basis`, `singular_values` and the config (metadata) as safetensors.
    pub fn save(&self, path: &Path) -> Result<(), PcaError> {
        let file_err = |message: String| PcaError::File {
            path: path.display().to_string(),
            message,
        };
        let mut meta = HashMap::new();
        let config = serde_json::to_string(&self.config).map_err(|e| file_err(e.to_string()))?;
        meta.insert("config".to_string(), config);
        meta.insert("vertex_count".to_string(), self.vertex_count.to_string());
        meta.insert(
            "landmark_count".to_string(),
            self.landmark_count.to_string(),
        );
        let tensors = [
            ("basis", &self.basis),
            ("mean", &self.mean),
            ("singular_values", &self.singular_values),
        ];
        safetensors::tensor::serialize_to_file(tensors, Some(meta), path)
            .map_err(|e| file_err(e.to_string()))
    }

    /// Reads a file written by [`Self::save`], checking shapes and finiteness.
    pub fn load(path: &Path) -> Result<Self, PcaError> {
        let file_err = |message: String| PcaError::File {
            path: path.display().to_string(),
            message,
        };
        let bytes = std::fs::read(path).map_err(|e| file_err(e.to_string()))?;
        let (_, header) =
            safetensors::SafeTensors::read_metadata(&bytes).map_err(|e| file_err(e.to_string()))?;
        let meta = header.metadata().clone().unwrap_or_default();
        let field = |name: &str| {
            meta.get(name)
                .ok_or_else(|| file_err(format!("metadata has no {name:?}")))
        };
        let config: PcaConfig =
            serde_json::from_str(field("config")?).map_err(|e| file_err(format!("config: {e}")))?;
        let count = |name: &str| -> Result<usize, PcaError> {
            field(name)?
                .parse()
                .map_err(|e| file_err(format!("{name}: {e}")))
        };
        let (vertex_count, landmark_count) = (count("vertex_count")?, count("landmark_count")?);
        let mut tensors = candle_core::safetensors::load_buffer(&bytes, &Device::Cpu)
            .map_err(|e| file_err(e.to_string()))?;
        let mut take = |name: &str| {
            tensors
                .remove(name)
                .ok_or_else(|| file_err(format!("missing tensor {name:?}")))
                .and_then(|t| t.to_dtype(DType::F32).map_err(|e| file_err(e.to_string())))
        };
        let (mean, basis, sv) = (take("mean")?, take("basis")?, take("singular_values")?);
        let width = 3 * (vertex_count + landmark_count);
        let k = basis.dims().first().copied().unwrap_or(0);
        if mean.dims() != [width] || basis.dims() != [k, width] || sv.dims() != [k] || k == 0 {
            return Err(file_err(format!(
                "shapes mean {:?}, basis {:?}, singular_values {:?} do not fit {vertex_count} vertices and {landmark_count} landmarks",
                mean.dims(),
                basis.dims(),
                sv.dims()
            )));
        }
        for (name, t) in [("mean", &mean), ("basis", &basis), ("singular_values", &sv)] {
            let finite = t
                .flatten_all()?
                .to_vec1::<f32>()?
                .iter()
                .all(|v| v.is_finite());
            if !finite {
                return Err(file_err(format!("{name} has non-finite values")));
            }
        }
        Self::from_parts(config, vertex_count, landmark_count, mean, basis, sv)
    }

    /// Displacements `[T, V, 3]` from flattened landmark inputs.
    fn decode_flat(
        &self,
        neutral: &Tensor,
        delta_lm: &Tensor,
        lm0: &Tensor,
    ) -> Result<Tensor, PcaError> {
        let frames = delta_lm.dim(0)?;
        let nl = 3 * self.landmark_count;
        let delta = delta_lm.reshape((frames, nl))?;
        let x = match self.config.target {
            PcaTarget::Displacement => delta,
            PcaTarget::Mesh => delta.broadcast_add(&lm0.reshape((1, nl))?)?,
        };
        let y = x
            .broadcast_sub(&self.mean_lm)?
            .matmul(&self.regressor_t)?
            .broadcast_add(&self.mean_mesh)?;
        let y = y.reshape((frames, self.vertex_count, 3))?;
        Ok(match self.config.target {
            PcaTarget::Displacement => y,
            PcaTarget::Mesh => y.broadcast_sub(neutral)?,
        })
    }
}

impl MeshDecoder for PcaDecoder {
    fn vertex_count(&self) -> usize {
        self.vertex_count
    }

    fn encode(&self, neutral: &Tensor) -> Result<IdentityFeatures, DecoderError> {
        IdentityFeatures::neutral_only(neutral, self.vertex_count)
    }

    fn decode(
        &self,
        features: &IdentityFeatures,
        delta_lm: &Tensor,
        lm0: &Tensor,
    ) -> Result<Tensor, DecoderError> {
        let nl = 3 * self.landmark_count;
        let frames = delta_lm.dims().first().copied().unwrap_or(0);
        if frames == 0 || delta_lm.elem_count() != frames * nl || lm0.elem_count() != nl {
            return Err(DecoderError::Input(format!(
                "landmarks must be [T, {0}, 3] and [{0}, 3], got {1:?} and {2:?}",
                self.landmark_count,
                delta_lm.dims(),
                lm0.dims()
            )));
        }
        Ok(self.decode_flat(&features.neutral, delta_lm, lm0)?)
    }
}

/// The top-`k` eigenpairs (eigenvalue above `tol * largest`) of a symmetric f64 matrix:
/// eigenvectors as a row-major `[n, k]` buffer and the eigenvalues, largest first.
fn top_eigen(matrix: &Tensor, k: usize, tol: f64) -> Result<(Vec<f64>, Vec<f64>), PcaError> {
    let rows = matrix.to_vec2::<f64>()?;
    let n = rows.len();
    let m = Mat::<f64>::from_fn(n, n, |i, j| rows[i][j]);
    let evd = m
        .self_adjoint_eigen(Side::Lower)
        .map_err(|e| PcaError::Eigen(format!("{e:?}")))?;
    let values = evd.S().column_vector();
    let vectors = evd.U();
    let largest = values[n - 1];
    if largest.partial_cmp(&0.0) != Some(std::cmp::Ordering::Greater) {
        return Err(PcaError::NoVariance);
    }
    let chosen: Vec<usize> = (0..n)
        .rev()
        .take(k)
        .filter(|&i| values[i] > tol * largest)
        .collect();
    if chosen.is_empty() {
        return Err(PcaError::NoVariance);
    }
    let mut out = vec![0f64; n * chosen.len()];
    for (c, &j) in chosen.iter().enumerate() {
        for i in 0..n {
            out[i * chosen.len() + c] = vectors[(i, j)];
        }
    }
    Ok((out, chosen.iter().map(|&i| values[i]).collect()))
}

/// `(a + alpha I)^-1` for a symmetric positive semi-definite f64 `[K, K]` tensor.
fn ridge_inverse(a: &Tensor, alpha: f64) -> Result<Tensor, PcaError> {
    let rows = a.to_vec2::<f64>()?;
    let k = rows.len();
    let m = Mat::<f64>::from_fn(k, k, |i, j| rows[i][j]);
    let evd = m
        .self_adjoint_eigen(Side::Lower)
        .map_err(|e| PcaError::Eigen(format!("{e:?}")))?;
    let (u, s) = (evd.U(), evd.S().column_vector());
    let floor = f64::EPSILON * s[k - 1].abs().max(1.0);
    let mut out = vec![0f64; k * k];
    for i in 0..k {
        for j in 0..k {
            out[i * k + j] = (0..k)
                .map(|l| u[(i, l)] * u[(j, l)] / (s[l] + alpha).max(floor))
                .sum();
        }
    }
    Ok(Tensor::from_vec(out, (k, k), &Device::Cpu)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::test_support::max_abs_diff_slices;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    const V: usize = 40;
    const L: usize = 6;

    /// Low-rank synthetic frames whose landmarks are vertices `0, 7, 14, ...` of the mesh.
    fn low_rank_frames(rank: usize, frames: usize, seed: u64) -> (Vec<[Vec<f32>; 4]>, Vec<usize>) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let modes: Vec<Vec<f32>> = (0..rank)
            .map(|_| (0..3 * V).map(|_| rng.random_range(-1.0..1.0)).collect())
            .collect();
        let neutral: Vec<f32> = (0..3 * V).map(|_| rng.random_range(-1.0..1.0)).collect();
        let lm_ids: Vec<usize> = (0..L).map(|i| i * 7).collect();
        let pick = |v: &[f32]| {
            lm_ids
                .iter()
                .flat_map(|&i| v[3 * i..3 * i + 3].to_vec())
                .collect::<Vec<f32>>()
        };
        let out = (0..frames)
            .map(|_| {
                let mut d = vec![0f32; 3 * V];
                for m in &modes {
                    let a: f32 = rng.random_range(-1.0..1.0);
                    d.iter_mut().zip(m).for_each(|(x, y)| *x += a * y);
                }
                [neutral.clone(), pick(&neutral), pick(&d), d]
            })
            .collect();
        (out, lm_ids)
    }

    fn fit(target: PcaTarget, frames: &[[Vec<f32>; 4]]) -> PcaDecoder {
        let mut data = PcaFitData::new(target, V, L);
        for [n, lm0, dlm, d] in frames {
            data.push_frame(n, lm0, d, dlm).unwrap();
        }
        let config = PcaConfig {
            target,
            ridge: 1e-9,
            ..PcaConfig::default()
        };
        PcaDecoder::fit(config, &data).unwrap()
    }

    fn decode(model: &PcaDecoder, frame: &[Vec<f32>; 4]) -> Vec<f32> {
        let dev = Device::Cpu;
        let neutral = Tensor::from_slice(&frame[0], (V, 3), &dev).unwrap();
        let lm0 = Tensor::from_slice(&frame[1], (L, 3), &dev).unwrap();
        let dlm = Tensor::from_slice(&frame[2], (1, L, 3), &dev).unwrap();
        let feats = model.encode(&neutral).unwrap();
        model
            .decode(&feats, &dlm, &lm0)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap()
    }

    #[test]
    fn fit_reconstructs_low_rank_training_data_exactly() {
        let (all, _) = low_rank_frames(3, 33, 1);
        let (frames, unseen) = all.split_at(30);
        for target in [PcaTarget::Displacement, PcaTarget::Mesh] {
            let model = fit(target, frames);
            assert_eq!(model.components(), 3, "{target:?}: rank detection");
            for frame in frames {
                let got = decode(&model, frame);
                let err = max_abs_diff_slices(&got, &frame[3]);
                assert!(err < 1e-3, "{target:?}: reconstruction error {err}");
            }
            // unseen frames of the same low-rank family are also reproduced (the map is exact, not memorised)
            for frame in unseen {
                let got = decode(&model, frame);
                let err = max_abs_diff_slices(&got, &frame[3]);
                assert!(err < 1e-3, "{target:?}: unseen error {err}");
            }
        }
    }

    #[test]
    fn linear_parts_give_the_same_map() {
        let (frames, _) = low_rank_frames(3, 30, 3);
        let model = fit(PcaTarget::Displacement, &frames);
        let [mu_l, c, b, mu_m] = model.linear_parts().unwrap();
        assert_eq!(c.dims(), [3 * L, 3]);
        assert_eq!(b.dims(), [3, 3 * V]);
        for frame in &frames[..3] {
            let dlm = Tensor::from_slice(&frame[2], (1, 3 * L), &Device::Cpu).unwrap();
            let got: Vec<f32> = dlm
                .broadcast_sub(&mu_l)
                .unwrap()
                .matmul(&c)
                .unwrap()
                .matmul(&b)
                .unwrap()
                .broadcast_add(&mu_m)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1()
                .unwrap();
            let want = decode(&model, frame);
            let err = max_abs_diff_slices(&got, &want);
            assert!(err < 1e-4, "factored vs full map: {err}");
        }
        assert!(fit(PcaTarget::Mesh, &frames).linear_parts().is_err());
    }

    #[test]
    fn save_and_load_round_trip() {
        let (frames, _) = low_rank_frames(4, 20, 2);
        let model = fit(PcaTarget::Displacement, &frames);
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("pca.safetensors");
        model.save(&path).unwrap();
        let loaded = PcaDecoder::load(&path).unwrap();
        assert_eq!(loaded.config(), model.config());
        assert_eq!(decode(&loaded, &frames[3]), decode(&model, &frames[3]));
        std::fs::write(&path, b"not a safetensors file").unwrap();
        assert!(matches!(
            PcaDecoder::load(&path),
            Err(PcaError::File { .. })
        ));
    }

    #[test]
    fn bad_training_data_is_an_error() {
        let mut data = PcaFitData::new(PcaTarget::Displacement, V, L);
        assert!(matches!(
            PcaDecoder::fit(PcaConfig::default(), &data),
            Err(PcaError::TooFewFrames(0))
        ));
        let z = vec![0f32; 3 * V];
        let zl = vec![0f32; 3 * L];
        assert!(matches!(
            data.push_frame(&z, &zl, &z[1..], &zl),
            Err(PcaError::FrameSize { .. })
        ));
        let mut nan = z.clone();
        nan[0] = f32::NAN;
        assert!(matches!(
            data.push_frame(&z, &zl, &nan, &zl),
            Err(PcaError::NonFinite(0))
        ));
        data.push_frame(&z, &zl, &z, &zl).unwrap();
        data.push_frame(&z, &zl, &z, &zl).unwrap();
        assert!(matches!(
            PcaDecoder::fit(PcaConfig::default(), &data),
            Err(PcaError::NoVariance)
        ));
    }
}
