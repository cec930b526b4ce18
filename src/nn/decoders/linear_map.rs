//! The linear prior of `miad-lp`: a reduced-rank ridge regression from landmark displacements to vertex displacements, fitted in closed form.
//!
//! Over training frames `(x, y)` (`x = delta lm` `[3L]`, `y = D` `[3V]`, normalised units),
//! with means `mu_x`, `mu_y` and covariances `C_xx`, `C_xy`, the ridge map is
//! `W = (C_xx + alpha I)^-1 C_xy` (`alpha = ridge * trace(C_xx) / 3L`), the linear predictor
//! with the least expected squared vertex error. Its fitted values `(x - mu_x) W` span at most
//! `3L` directions of the `3V`-dimensional output; keeping the `K` strongest (reduced-rank
//! regression: the top right singular vectors `V_K` of `C_xx^{1/2} W`) gives the factored map
//! `D = ((x - mu_x) C) B + mu_y` with `C = W V_K` `[3L, K]` and `B = V_K^T` `[K, 3V]`, the
//! form [`super::miadnet::LinearPrior`] stores. Unlike the `pca` baseline, which fits
//! a joint PCA to the landmarks and reads the mesh off it, this map minimises the vertex
//! error directly, and its sufficient statistics stream (no frame-count limit).
//!
//! The map is the same for every face, yet the data's displacements are not: deformation
//! transfer bends each expression to the identity's own triangles. [`IdentityCode`] gives the
//! prior a first-order identity dependence: a neutral's code `c` (`M` values) is its
//! projection on the training neutrals' `M` principal directions (unit variance), and the
//! regression's input becomes `x (x) [1, c]` (`3L (M + 1)` values, [`identity_features`]), so the
//! fitted map is `D = W_0 x + sum_m c_m W_m x`: bilinear in landmarks and identity, still one
//! closed-form solve.

use candle_core::{DType, Device, Tensor};
use faer::{Mat, Side};

/// Errors of fitting the linear map.
#[derive(Debug, thiserror::Error)]
pub enum LinearMapError {
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    #[error("the linear map needs at least 2 frames, got {0}")]
    TooFewFrames(usize),
    #[error("frame batch: {0}")]
    Shape(String),
    #[error("the landmark displacements have no variance")]
    NoVariance,
    #[error("eigen-decomposition failed: {0}")]
    Eigen(String),
}

type Result<T> = std::result::Result<T, LinearMapError>;

/// A neutral's identity code: its projection on the training neutrals' principal
/// directions, each scaled to unit variance over the training identities.
#[derive(Debug, Clone)]
pub struct IdentityCode {
    /// `[1, 3V]` the training neutrals' mean (normalised units).
    pub mean: Tensor,
    /// `[3V, M]` the principal directions divided by their standard deviations.
    pub directions: Tensor,
}

impl IdentityCode {
    /// The `modes` strongest directions of `neutrals` (each flattened `[3V]`, normalised
    /// units). Needs more neutrals than modes.
    pub fn fit(neutrals: &[Vec<f32>], modes: usize) -> Result<Self> {
        let n = neutrals.len();
        let dim = neutrals.first().map_or(0, Vec::len);
        if modes == 0 || n <= modes || neutrals.iter().any(|v| v.len() != dim) || dim == 0 {
            return Err(LinearMapError::Shape(format!(
                "{modes} identity modes need more than {modes} neutrals of one size, got {n}"
            )));
        }
        let mean: Vec<f64> = (0..dim)
            .map(|j| neutrals.iter().map(|v| f64::from(v[j])).sum::<f64>() / n as f64)
            .collect();
        let centred: Vec<Vec<f64>> = neutrals
            .iter()
            .map(|v| {
                v.iter()
                    .zip(&mean)
                    .map(|(&a, m)| f64::from(a) - m)
                    .collect()
            })
            .collect();
        let gram: Vec<Vec<f64>> = centred
            .iter()
            .map(|a| centred.iter().map(|b| dot(a, b)).collect())
            .collect();
        let (values, vectors) = eigen(&gram)?;
        let mut directions = vec![0f64; dim * modes];
        for m in 0..modes {
            let lambda = values[m];
            if lambda.is_nan() || lambda <= values[0] * 1e-12 {
                return Err(LinearMapError::NoVariance);
            }
            // unit direction X^T v / sqrt(lambda), then / its standard deviation sqrt(lambda / n)
            let scale = (n as f64).sqrt() / lambda;
            for (i, row) in centred.iter().enumerate() {
                let w = vectors[i][m] * scale;
                for (j, x) in row.iter().enumerate() {
                    directions[j * modes + m] += w * x;
                }
            }
        }
        let dev = Device::Cpu;
        let mean: Vec<f32> = mean.iter().map(|&x| x as f32).collect();
        let directions: Vec<f32> = directions.iter().map(|&x| x as f32).collect();
        Ok(Self {
            mean: Tensor::from_vec(mean, (1, dim), &dev)?,
            directions: Tensor::from_vec(directions, (dim, modes), &dev)?,
        })
    }

    pub fn modes(&self) -> usize {
        self.directions.dims().get(1).copied().unwrap_or(0)
    }

    /// The code `[1, M]` of a neutral (any shape with `3V` values, normalised units).
    pub fn code(&self, neutral: &Tensor) -> Result<Tensor> {
        let dim = self.mean.elem_count();
        if neutral.elem_count() != dim {
            return Err(LinearMapError::Shape(format!(
                "a neutral of {} values for an identity code of {dim}",
                neutral.elem_count()
            )));
        }
        let flat = neutral.reshape((1, dim))?.to_dtype(DType::F32)?;
        Ok(flat
            .broadcast_sub(&self.mean.detach())?
            .matmul(&self.directions.detach())?)
    }
}

/// The regression input of landmark displacements `delta` `[T, 3L]` for a face of code `code`
/// `[1, M]`: `[delta, c_1 delta, ..., c_M delta]` `[T, 3L (M + 1)]` (`delta` itself when `M` = 0).
pub fn identity_features(delta: &Tensor, code: &Tensor) -> candle_core::Result<Tensor> {
    let modes = code.elem_count();
    if modes == 0 {
        return Ok(delta.clone());
    }
    let (t, inputs) = delta.dims2()?;
    let one = Tensor::ones((1, 1), code.dtype(), code.device())?;
    let weights = Tensor::cat(&[&one, &code.reshape((1, modes))?], 1)?.to_dtype(delta.dtype())?;
    delta
        .unsqueeze(1)?
        .broadcast_mul(&weights.reshape((1, modes + 1, 1))?)?
        .reshape((t, inputs * (modes + 1)))
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// Streaming sums of the training frames.
#[derive(Debug, Clone)]
pub struct LinearMapFit {
    inputs: usize,
    outputs: usize,
    count: usize,
    sum_x: Tensor,
    sum_y: Tensor,
    sxx: Tensor,
    sxy: Tensor,
}

impl LinearMapFit {
    /// For inputs of `inputs` values and outputs of `outputs` values per frame.
    pub fn new(inputs: usize, outputs: usize) -> Result<Self> {
        let dev = Device::Cpu;
        let z = |shape: (usize, usize)| Tensor::zeros(shape, DType::F64, &dev);
        Ok(Self {
            inputs,
            outputs,
            count: 0,
            sum_x: z((1, inputs))?,
            sum_y: z((1, outputs))?,
            sxx: z((inputs, inputs))?,
            sxy: z((inputs, outputs))?,
        })
    }

    pub fn frames(&self) -> usize {
        self.count
    }

    /// Adds `x` `[T, inputs]` and `y` `[T, outputs]` (any float dtype; other shapes are
    /// flattened per frame).
    pub fn push(&mut self, x: &Tensor, y: &Tensor) -> Result<()> {
        let t = x.dims().first().copied().unwrap_or(0);
        if t == 0
            || x.elem_count() != t * self.inputs
            || y.elem_count() != t * self.outputs
            || y.dims().first() != Some(&t)
        {
            return Err(LinearMapError::Shape(format!(
                "inputs {:?} and outputs {:?} for {} and {} values per frame",
                x.dims(),
                y.dims(),
                self.inputs,
                self.outputs
            )));
        }
        let x = x.reshape((t, self.inputs))?.to_dtype(DType::F64)?;
        let y = y.reshape((t, self.outputs))?.to_dtype(DType::F64)?;
        self.sum_x = (&self.sum_x + x.sum_keepdim(0)?)?;
        self.sum_y = (&self.sum_y + y.sum_keepdim(0)?)?;
        let xt = x.t()?;
        self.sxx = (&self.sxx + xt.matmul(&x)?)?;
        self.sxy = (&self.sxy + xt.matmul(&y)?)?;
        self.count += t;
        Ok(())
    }

    /// The factored map `[mu_x [1, in], C [in, K], B [K, out], mu_y [1, out]]` (f32), keeping
    /// at most `rank` directions (fewer when the fitted values have lower rank).
    pub fn fit(&self, rank: usize, ridge: f64) -> Result<[Tensor; 4]> {
        let n = self.count;
        if n < 2 {
            return Err(LinearMapError::TooFewFrames(n));
        }
        let nf = n as f64;
        let mu_x = (&self.sum_x / nf)?;
        let mu_y = (&self.sum_y / nf)?;
        let cxx = ((&self.sxx / nf)? - mu_x.t()?.matmul(&mu_x)?)?;
        let cxy = ((&self.sxy / nf)? - mu_x.t()?.matmul(&mu_y)?)?;
        let cxx_rows = cxx.to_vec2::<f64>()?;
        let trace: f64 = (0..self.inputs).map(|i| cxx_rows[i][i]).sum();
        if !(trace.is_finite() && trace > 0.0) {
            return Err(LinearMapError::NoVariance);
        }
        let alpha = ridge.max(0.0) * trace / self.inputs as f64 + trace * 1e-12;
        let (values, vectors) = eigen(&cxx_rows)?;
        // (C_xx + alpha I)^-1 and C_xx^{1/2} from the one eigen-decomposition
        let inverse = from_eigen(&values, &vectors, |l| 1.0 / (l.max(0.0) + alpha))?;
        let root = from_eigen(&values, &vectors, |l| l.max(0.0).sqrt())?;
        let w = inverse.matmul(&cxy)?; // [in, out]
        let a = root.matmul(&w)?; // [in, out]
        let m = a.matmul(&a.t()?)?.to_vec2::<f64>()?; // [in, in]
        let (sv2, u) = eigen(&m)?;
        let largest = sv2.first().copied().unwrap_or(0.0);
        let keep: Vec<usize> = (0..sv2.len())
            .filter(|&k| sv2[k] > largest * 1e-12)
            .take(rank.max(1))
            .collect();
        if keep.is_empty() {
            return Err(LinearMapError::NoVariance);
        }
        let dev = Device::Cpu;
        let k = keep.len();
        // right singular vectors V_K = A^T U_K / sigma_k, [out, K]
        let mut uk = Vec::with_capacity(self.inputs * k);
        for row in u.iter() {
            for &j in &keep {
                uk.push(row[j] / sv2[j].sqrt());
            }
        }
        let uk = Tensor::from_vec(uk, (self.inputs, k), &dev)?;
        let vk = a.t()?.matmul(&uk)?; // [out, K]
        let coef = w.matmul(&vk)?; // [in, K]
        let basis = vk.t()?.contiguous()?; // [K, out]
        let f32s = |t: Tensor| t.to_dtype(DType::F32);
        Ok([f32s(mu_x)?, f32s(coef)?, f32s(basis)?, f32s(mu_y)?])
    }
}

/// Eigenvalues (descending) and eigenvectors (row `i`, column `k` = component `i` of vector
/// `k`) of a symmetric matrix.
fn eigen(rows: &[Vec<f64>]) -> Result<(Vec<f64>, Vec<Vec<f64>>)> {
    let n = rows.len();
    let mat = Mat::<f64>::from_fn(n, n, |i, j| 0.5 * (rows[i][j] + rows[j][i]));
    let eig = mat
        .self_adjoint_eigen(Side::Lower)
        .map_err(|e| LinearMapError::Eigen(format!("{e:?}")))?;
    let s = eig.S().column_vector();
    let u = eig.U();
    let mut order: Vec<usize> = (0..n).collect();
    order.sort_by(|&a, &b| s[b].total_cmp(&s[a]));
    let values = order.iter().map(|&k| s[k]).collect();
    let vectors = (0..n)
        .map(|i| order.iter().map(|&k| u[(i, k)]).collect())
        .collect();
    Ok((values, vectors))
}

/// `U f(Lambda) U^T` as an f64 tensor.
fn from_eigen(values: &[f64], vectors: &[Vec<f64>], f: impl Fn(f64) -> f64) -> Result<Tensor> {
    let n = values.len();
    let scaled: Vec<f64> = vectors
        .iter()
        .flat_map(|row| row.iter().zip(values).map(|(u, &l)| u * f(l)))
        .collect();
    let plain: Vec<f64> = vectors.iter().flatten().copied().collect();
    let dev = Device::Cpu;
    let us = Tensor::from_vec(scaled, (n, n), &dev)?;
    let u = Tensor::from_vec(plain, (n, n), &dev)?;
    Ok(us.matmul(&u.t()?)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::test_support::max_abs_diff;

    fn apply(parts: &[Tensor; 4], x: &Tensor) -> Tensor {
        x.broadcast_sub(&parts[0])
            .unwrap()
            .matmul(&parts[1])
            .unwrap()
            .matmul(&parts[2])
            .unwrap()
            .broadcast_add(&parts[3])
            .unwrap()
    }

    #[test]
    fn recovers_a_known_linear_map() {
        let dev = Device::Cpu;
        let (inputs, outputs, t) = (6, 40, 200);
        let w = Tensor::randn(0f32, 1.0, (inputs, outputs), &dev).unwrap();
        let b = Tensor::randn(0f32, 1.0, (1, outputs), &dev).unwrap();
        let mut fit = LinearMapFit::new(inputs, outputs).unwrap();
        for _ in 0..3 {
            let x = Tensor::randn(0.3f32, 2.0, (t, inputs), &dev).unwrap();
            let y = x.matmul(&w).unwrap().broadcast_add(&b).unwrap();
            fit.push(&x, &y).unwrap();
        }
        assert_eq!(fit.frames(), 3 * t);
        let parts = fit.fit(inputs, 0.0).unwrap();
        assert_eq!(parts[1].dims(), [inputs, inputs]);
        assert_eq!(parts[2].dims(), [inputs, outputs]);
        let x = Tensor::randn(0f32, 1.0, (5, inputs), &dev).unwrap();
        let want = x.matmul(&w).unwrap().broadcast_add(&b).unwrap();
        let err = max_abs_diff(&apply(&parts, &x), &want);
        assert!(err < 1e-3, "full-rank fit: {err}");
    }

    /// Two fixed orthonormal rows `[2, n]`.
    fn orthonormal_pair(n: usize) -> Tensor {
        let a: Vec<f32> = (0..n).map(|i| (0.7 * i as f32 + 0.3).sin()).collect();
        let b: Vec<f32> = (0..n).map(|i| (1.9 * i as f32 + 1.1).cos()).collect();
        let dot = |x: &[f32], y: &[f32]| x.iter().zip(y).map(|(p, q)| p * q).sum::<f32>();
        let na = dot(&a, &a).sqrt();
        let a: Vec<f32> = a.iter().map(|x| x / na).collect();
        let proj = dot(&a, &b);
        let b: Vec<f32> = b.iter().zip(&a).map(|(y, x)| y - proj * x).collect();
        let nb = dot(&b, &b).sqrt();
        let rows: Vec<f32> = a.into_iter().chain(b.iter().map(|y| y / nb)).collect();
        Tensor::from_vec(rows, (2, n), &Device::Cpu).unwrap()
    }

    #[test]
    fn a_low_rank_map_is_exact_at_its_rank_and_truncation_keeps_the_strongest_directions() {
        let dev = Device::Cpu;
        let (inputs, outputs, t) = (8, 30, 400);
        // rank-2 map with one strong and one weak direction, orthonormal on both sides so that
        // the best rank-1 map is exactly the strong term (random directions would mix them)
        let u = orthonormal_pair(inputs).t().unwrap().contiguous().unwrap();
        let v = orthonormal_pair(outputs);
        let scale = Tensor::from_slice(&[10f32, 0.1], (2, 1), &dev).unwrap();
        let w = u.matmul(&v.broadcast_mul(&scale).unwrap()).unwrap();
        let mut fit = LinearMapFit::new(inputs, outputs).unwrap();
        let x = Tensor::randn(0f32, 1.0, (t, inputs), &dev).unwrap();
        fit.push(&x, &x.matmul(&w).unwrap()).unwrap();
        let exact = fit.fit(2, 0.0).unwrap();
        assert_eq!(exact[1].dims()[1], 2);
        let probe = Tensor::randn(0f32, 1.0, (7, inputs), &dev).unwrap();
        let want = probe.matmul(&w).unwrap();
        assert!(max_abs_diff(&apply(&exact, &probe), &want) < 1e-2);
        // more components than the fitted values' rank: still 2
        assert_eq!(fit.fit(8, 0.0).unwrap()[1].dims()[1], 2);
        // rank 1 keeps the strong direction: the error is the weak one's size
        let one = fit.fit(1, 0.0).unwrap();
        let weak = u
            .narrow(1, 1, 1)
            .unwrap()
            .matmul(&(v.narrow(0, 1, 1).unwrap() * 0.1).unwrap())
            .unwrap();
        let err = max_abs_diff(&apply(&one, &probe), &want);
        let weak_out = probe.matmul(&weak).unwrap();
        let weak_size = max_abs_diff(&weak_out, &weak_out.zeros_like().unwrap());
        assert!(err < 1.5 * weak_size + 1e-3, "{err} vs {weak_size}");
    }

    #[test]
    fn identity_codes_have_zero_mean_and_unit_variance_over_the_fitted_neutrals() {
        let dev = Device::Cpu;
        let (n, dim) = (12, 30);
        // neutrals = mean + two strong modes + a weak one
        let modes = Tensor::randn(0f32, 1.0, (3, dim), &dev).unwrap();
        let weights = Tensor::randn(0f32, 1.0, (n, 3), &dev)
            .unwrap()
            .broadcast_mul(&Tensor::from_slice(&[5f32, 2.0, 0.01], (1, 3), &dev).unwrap())
            .unwrap();
        let neutrals: Vec<Vec<f32>> = (weights.matmul(&modes).unwrap() + 0.7)
            .unwrap()
            .to_vec2()
            .unwrap();
        let code = IdentityCode::fit(&neutrals, 2).unwrap();
        assert_eq!(code.modes(), 2);
        let codes: Vec<Vec<f32>> = neutrals
            .iter()
            .map(|v| {
                let t = Tensor::from_slice(v, (dim / 3, 3), &dev).unwrap();
                code.code(&t)
                    .unwrap()
                    .flatten_all()
                    .unwrap()
                    .to_vec1()
                    .unwrap()
            })
            .collect();
        for m in 0..2 {
            let mean: f32 = codes.iter().map(|c| c[m]).sum::<f32>() / n as f32;
            let var: f32 = codes.iter().map(|c| (c[m] - mean).powi(2)).sum::<f32>() / n as f32;
            assert!(
                mean.abs() < 1e-3 && (var - 1.0).abs() < 1e-3,
                "mode {m}: {mean} {var}"
            );
        }
        // the two codes are uncorrelated
        let cov: f32 = codes.iter().map(|c| c[0] * c[1]).sum::<f32>() / n as f32;
        assert!(cov.abs() < 1e-3, "{cov}");
        // too few neutrals, ragged neutrals and wrong-sized inputs are refused
        assert!(IdentityCode::fit(&neutrals[..2], 2).is_err());
        let mut ragged = neutrals.clone();
        ragged[3].pop();
        assert!(IdentityCode::fit(&ragged, 2).is_err());
        let wrong = Tensor::zeros((1, dim + 3), DType::F32, &dev).unwrap();
        assert!(code.code(&wrong).is_err());
    }

    #[test]
    fn identity_features_let_the_fit_recover_a_bilinear_map() {
        let dev = Device::Cpu;
        let (inputs, outputs, t) = (6, 20, 40);
        let w0 = Tensor::randn(0f32, 1.0, (inputs, outputs), &dev).unwrap();
        let w1 = Tensor::randn(0f32, 1.0, (inputs, outputs), &dev).unwrap();
        let truth = |x: &Tensor, c: f32| {
            (x.matmul(&w0).unwrap() + (x.matmul(&w1).unwrap() * f64::from(c)).unwrap()).unwrap()
        };
        let mut plain = LinearMapFit::new(inputs, outputs).unwrap();
        let mut bilinear = LinearMapFit::new(2 * inputs, outputs).unwrap();
        for i in 0..10 {
            let c = (i as f32 - 4.5) / 3.0;
            let code = Tensor::from_slice(&[c], (1, 1), &dev).unwrap();
            let x = Tensor::randn(0f32, 1.0, (t, inputs), &dev).unwrap();
            let y = truth(&x, c);
            let features = identity_features(&x, &code).unwrap();
            assert_eq!(features.dims(), [t, 2 * inputs]);
            // [x, c x]
            let second = features.narrow(1, inputs, inputs).unwrap();
            assert!(max_abs_diff(&second, &(&x * f64::from(c)).unwrap()) < 1e-6);
            plain.push(&x, &y).unwrap();
            bilinear.push(&features, &y).unwrap();
        }
        let (c, code) = (0.9f32, Tensor::from_slice(&[0.9f32], (1, 1), &dev).unwrap());
        let probe = Tensor::randn(0f32, 1.0, (5, inputs), &dev).unwrap();
        let want = truth(&probe, c);
        let parts = bilinear.fit(2 * inputs, 0.0).unwrap();
        let got = apply(&parts, &identity_features(&probe, &code).unwrap());
        assert!(
            max_abs_diff(&got, &want) < 1e-2,
            "{}",
            max_abs_diff(&got, &want)
        );
        // one map for every face cannot: its error is of the size of the identity term
        let flat = apply(&plain.fit(inputs, 0.0).unwrap(), &probe);
        assert!(max_abs_diff(&flat, &want) > 0.1);
        // no modes: the features are the displacements themselves
        let none = Tensor::zeros((1, 0), DType::F32, &dev).unwrap();
        assert_eq!(
            max_abs_diff(&identity_features(&probe, &none).unwrap(), &probe),
            0.0
        );
    }

    #[test]
    fn bad_data_is_an_error() {
        let dev = Device::Cpu;
        let mut fit = LinearMapFit::new(3, 4).unwrap();
        assert!(matches!(
            fit.fit(2, 0.0),
            Err(LinearMapError::TooFewFrames(0))
        ));
        let x = Tensor::zeros((2, 3), DType::F32, &dev).unwrap();
        let bad = Tensor::zeros((2, 5), DType::F32, &dev).unwrap();
        assert!(matches!(fit.push(&x, &bad), Err(LinearMapError::Shape(_))));
        let y = Tensor::zeros((2, 4), DType::F32, &dev).unwrap();
        fit.push(&x, &y).unwrap();
        assert!(matches!(fit.fit(2, 0.0), Err(LinearMapError::NoVariance)));
    }
}
