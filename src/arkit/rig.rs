//! One neutral's ARKit rig: its 52 shapes (offsets), the precomputed Gram matrix with its ridge,
//! and the per-frame bounded solve that turns a displacement into 52 weights and a residual.

use super::names::ARKIT_COUNT;
use super::solve::{BoxQp, QpError};
use faer::{Accum, Mat, Par};

/// Ridge per shape, relative to the shape's own squared norm (`lambda_j = RIDGE * |B_j|^2`): it
/// keeps nearly collinear shape pairs stable while moving an exact fit by about `RIDGE` relative.
pub const RIDGE: f64 = 1e-6;

/// A shape whose every offset is below this (model units) is treated as absent (pinned at 0).
const EMPTY_SHAPE: f32 = 1e-9;

/// Why a rig or a solve was refused.
#[derive(Debug, thiserror::Error)]
pub enum ArkitError {
    #[error("ARKit rig: {count} shapes given, expected {expected}")]
    ShapeCount { count: usize, expected: usize },
    #[error("ARKit rig: shape {shape} has {count} offsets for a {expected}-vertex neutral")]
    ShapeSize {
        shape: usize,
        count: usize,
        expected: usize,
    },
    #[error("ARKit rig: a displacement has {count} vertices, the rig {expected}")]
    FrameSize { count: usize, expected: usize },
    #[error("ARKit rig: {what} holds NaN or infinite values")]
    NotFinite { what: String },
    #[error("ARKit rig: {0}")]
    Solve(#[from] QpError),
    #[error("ARKit rig: {0}")]
    Transfer(#[from] crate::face_model::TransferError),
    #[error("ARKit basis {path}: {message}")]
    Basis { path: String, message: String },
}

/// One frame's curves.
#[derive(Debug, Clone, PartialEq)]
pub struct ArkitFrame {
    /// The 52 weights in [0, 1], in [`super::ARKIT_NAMES`] order.
    pub weights: Vec<f32>,
    /// RMS over the vertices of `|B w - D|`, in millimetres.
    pub residual_mm: f32,
}

/// The rig of one neutral.
pub struct ArkitRig {
    vertex_count: usize,
    /// `[3V, 52]`: column `j` is shape `j`'s offsets, flattened `x, y, z` per vertex.
    basis: Mat<f64>,
    /// `B^T B`, row-major (for the residual).
    gram: Vec<f64>,
    qp: BoxQp,
    mm_per_unit: f64,
}

impl std::fmt::Debug for ArkitRig {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ArkitRig")
            .field("vertex_count", &self.vertex_count)
            .field("mm_per_unit", &self.mm_per_unit)
            .finish()
    }
}

impl ArkitRig {
    /// A rig from the 52 shapes' offsets on the neutral (in [`super::ARKIT_NAMES`] order), in a
    /// unit of `mm_per_unit` millimetres.
    pub fn new(shapes: &[Vec<[f32; 3]>], mm_per_unit: f64) -> Result<Self, ArkitError> {
        if shapes.len() != ARKIT_COUNT {
            return Err(ArkitError::ShapeCount {
                count: shapes.len(),
                expected: ARKIT_COUNT,
            });
        }
        let v = shapes[0].len();
        for (j, shape) in shapes.iter().enumerate() {
            if shape.len() != v {
                return Err(ArkitError::ShapeSize {
                    shape: j,
                    count: shape.len(),
                    expected: v,
                });
            }
            if shape.iter().flatten().any(|x| !x.is_finite()) {
                return Err(ArkitError::NotFinite {
                    what: format!("shape {}", super::ARKIT_NAMES[j]),
                });
            }
        }
        let basis = Mat::from_fn(3 * v, ARKIT_COUNT, |r, j| {
            f64::from(shapes[j][r / 3][r % 3])
        });
        let mut gram_mat = Mat::<f64>::zeros(ARKIT_COUNT, ARKIT_COUNT);
        faer::linalg::matmul::matmul(
            &mut gram_mat,
            Accum::Replace,
            basis.transpose(),
            &basis,
            1.0,
            Par::Seq,
        );
        let n = ARKIT_COUNT;
        let gram: Vec<f64> = (0..n * n).map(|k| gram_mat[(k / n, k % n)]).collect();
        let pinned: Vec<bool> = shapes
            .iter()
            .map(|s| s.iter().flatten().all(|x| x.abs() <= EMPTY_SHAPE))
            .collect();
        let mut ridged = gram.clone();
        for j in 0..n {
            ridged[j * n + j] *= 1.0 + RIDGE;
            if pinned[j] {
                ridged[j * n + j] = 1.0;
            }
        }
        let qp = BoxQp::new(n, ridged, pinned)?;
        Ok(Self {
            vertex_count: v,
            basis,
            gram,
            qp,
            mm_per_unit,
        })
    }

    pub fn vertex_count(&self) -> usize {
        self.vertex_count
    }

    /// Shape `j`'s offsets (model units), e.g. a GLB morph target.
    pub fn shape(&self, j: usize) -> Vec<[f32; 3]> {
        let col = self.basis.col(j);
        (0..self.vertex_count)
            .map(|i| std::array::from_fn(|c| col[3 * i + c] as f32))
            .collect()
    }

    /// All 52 shapes' offsets.
    pub fn shapes(&self) -> Vec<Vec<[f32; 3]>> {
        (0..ARKIT_COUNT).map(|j| self.shape(j)).collect()
    }

    /// `sum_j w_j B_j`: the displacement that `weights` give.
    pub fn displacement(&self, weights: &[f32]) -> Vec<[f32; 3]> {
        let mut out = vec![[0.0f32; 3]; self.vertex_count];
        for (j, &w) in weights.iter().enumerate().take(ARKIT_COUNT) {
            if w == 0.0 {
                continue;
            }
            let col = self.basis.col(j);
            for (i, o) in out.iter_mut().enumerate() {
                for c in 0..3 {
                    o[c] += w * col[3 * i + c] as f32;
                }
            }
        }
        out
    }

    /// The curves of a sequence of displacements (model units, from the neutral), each frame
    /// warm-started from the one before.
    pub fn solve_sequence(
        &self,
        displacements: &[&[[f32; 3]]],
    ) -> Result<Vec<ArkitFrame>, ArkitError> {
        let (projections, norms) = self.project(displacements)?;
        let mut out = Vec::with_capacity(displacements.len());
        let mut warm: Option<Vec<f64>> = None;
        for (t, norm) in norms.iter().enumerate() {
            let b: Vec<f64> = (0..ARKIT_COUNT).map(|j| projections[(j, t)]).collect();
            let frame = self.solve_projected(&b, *norm, warm.as_deref());
            warm = Some(frame.weights.iter().map(|&w| f64::from(w)).collect());
            out.push(frame);
        }
        Ok(out)
    }

    /// One frame's curves, warm-started from `warm` (e.g. the previous frame's weights).
    pub fn solve(
        &self,
        displacement: &[[f32; 3]],
        warm: Option<&[f32]>,
    ) -> Result<ArkitFrame, ArkitError> {
        let (projections, norms) = self.project(&[displacement])?;
        let b: Vec<f64> = (0..ARKIT_COUNT).map(|j| projections[(j, 0)]).collect();
        let warm: Option<Vec<f64>> = warm.map(|w| w.iter().map(|&x| f64::from(x)).collect());
        Ok(self.solve_projected(&b, norms[0], warm.as_deref()))
    }

    /// `B^T D` for each frame (`[52, T]`) and each frame's `|D|^2`.
    fn project(&self, displacements: &[&[[f32; 3]]]) -> Result<(Mat<f64>, Vec<f64>), ArkitError> {
        let v = self.vertex_count;
        for (t, d) in displacements.iter().enumerate() {
            if d.len() != v {
                return Err(ArkitError::FrameSize {
                    count: d.len(),
                    expected: v,
                });
            }
            if d.iter().flatten().any(|x| !x.is_finite()) {
                return Err(ArkitError::NotFinite {
                    what: format!("displacement {t}"),
                });
            }
        }
        let frames = Mat::from_fn(3 * v, displacements.len(), |r, t| {
            f64::from(displacements[t][r / 3][r % 3])
        });
        let norms = (0..displacements.len())
            .map(|t| frames.col(t).iter().map(|x| x * x).sum())
            .collect();
        let mut projections = Mat::<f64>::zeros(ARKIT_COUNT, displacements.len());
        faer::linalg::matmul::matmul(
            &mut projections,
            Accum::Replace,
            self.basis.transpose(),
            &frames,
            1.0,
            Par::Seq,
        );
        Ok((projections, norms))
    }

    /// The bounded solve for the projection `b = B^T D` of a frame with `|D|^2 = norm`; the
    /// residual comes from `|B w - D|^2 = w^T G w - 2 b^T w + |D|^2` (all in f64).
    pub fn solve_projected(&self, b: &[f64], norm: f64, warm: Option<&[f64]>) -> ArkitFrame {
        let solution = self.qp.solve(b, warm);
        if !solution.converged {
            tracing::debug!(
                steps = solution.steps,
                "ARKit solve stopped at its step limit"
            );
        }
        let w = &solution.weights;
        let n = ARKIT_COUNT;
        let quad: f64 = (0..n)
            .map(|i| w[i] * (0..n).map(|j| self.gram[i * n + j] * w[j]).sum::<f64>())
            .sum();
        let linear: f64 = (0..n).map(|i| b[i] * w[i]).sum();
        let squared = (quad - 2.0 * linear + norm).max(0.0);
        let rms = (squared / self.vertex_count.max(1) as f64).sqrt();
        ArkitFrame {
            weights: w.iter().map(|&x| x as f32).collect(),
            residual_mm: (rms * self.mm_per_unit) as f32,
        }
    }

    /// `B^T D` of one displacement, for timing the bounded solve apart from the projection.
    pub fn projection(&self, displacement: &[[f32; 3]]) -> Result<(Vec<f64>, f64), ArkitError> {
        let (p, norms) = self.project(&[displacement])?;
        Ok(((0..ARKIT_COUNT).map(|j| p[(j, 0)]).collect(), norms[0]))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// 52 random shapes on 40 vertices (shape 51 empty, like `tongueOut`).
    fn random_shapes(seed: u64) -> Vec<Vec<[f32; 3]>> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        (0..ARKIT_COUNT)
            .map(|j| {
                (0..60)
                    .map(|_| {
                        if j == 51 {
                            [0.0; 3]
                        } else {
                            std::array::from_fn(|_| rng.random_range(-1.0..1.0))
                        }
                    })
                    .collect()
            })
            .collect()
    }

    #[test]
    fn exact_weights_come_back_with_zero_residual() {
        let rig = ArkitRig::new(&random_shapes(3), 10.0).unwrap();
        let mut truth = vec![0.0f32; ARKIT_COUNT];
        for (j, w) in [(0, 1.0), (5, 0.3), (17, 0.75), (30, 0.01), (43, 0.5)] {
            truth[j] = w;
        }
        let d = rig.displacement(&truth);
        let f = rig.solve(&d, None).unwrap();
        for (j, (got, want)) in f.weights.iter().zip(&truth).enumerate() {
            assert!((got - want).abs() < 1e-4, "{j}: {got}");
        }
        assert_eq!(f.weights[51], 0.0);
        assert!(f.residual_mm < 1e-3, "{}", f.residual_mm);
    }

    #[test]
    fn residual_is_the_rms_distance_to_the_fit() {
        let rig = ArkitRig::new(&random_shapes(4), 10.0).unwrap();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
        let d: Vec<[f32; 3]> = (0..60)
            .map(|_| std::array::from_fn(|_| rng.random_range(-2.0..2.0)))
            .collect();
        let f = rig.solve(&d, None).unwrap();
        assert!(f.weights.iter().all(|w| (0.0..=1.0).contains(w)));
        let fit = rig.displacement(&f.weights);
        let sq: f64 = fit
            .iter()
            .zip(&d)
            .map(|(a, b)| (0..3).map(|c| f64::from(a[c] - b[c]).powi(2)).sum::<f64>())
            .sum();
        let direct = (sq / 60.0).sqrt() * 10.0;
        assert!(
            (f64::from(f.residual_mm) - direct).abs() < 1e-3 * direct,
            "{} vs {direct}",
            f.residual_mm
        );
        let seq = rig.solve_sequence(&[&d, &d]).unwrap();
        assert!((seq[1].residual_mm - f.residual_mm).abs() < 1e-4);
    }

    #[test]
    fn bad_frames_are_refused() {
        let rig = ArkitRig::new(&random_shapes(5), 10.0).unwrap();
        assert!(matches!(
            rig.solve(&[[0.0; 3]; 3], None),
            Err(ArkitError::FrameSize { .. })
        ));
        let mut d = vec![[0.0f32; 3]; 60];
        d[7][1] = f32::NAN;
        assert!(matches!(
            rig.solve(&d, None),
            Err(ArkitError::NotFinite { .. })
        ));
        assert!(matches!(
            ArkitRig::new(&random_shapes(5)[..3], 10.0),
            Err(ArkitError::ShapeCount { .. })
        ));
    }
}
