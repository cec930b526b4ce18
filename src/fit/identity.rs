//! The ICT identity coefficients of a fit: regularised least squares of the identity modes on
//! closest-point pairs (and landmarks), `(B^T W B + lambda I) c = B^T W (q - n)`. `B^T B` is
//! made once per template: a solve only corrects it by the rows whose weight is not 1 (rejected
//! pairs, landmarks), a fraction of the template.

use faer::linalg::solvers::Solve;
use faer::{Accum, Mat, Par, Side};

/// The template's neutral and its identity modes (offsets), both in the model frame.
pub struct IdentityModes {
    neutral: Vec<[f64; 3]>,
    /// `3V x K`, row `3 i + k` is coordinate k of vertex i.
    basis: Mat<f64>,
    /// `B^T B` (`K x K`).
    gram: Mat<f64>,
}

impl IdentityModes {
    /// `modes[k][i]` is mode k's offset of vertex i; every mode has one offset per vertex.
    pub fn new(neutral: &[[f32; 3]], modes: &[Vec<[f32; 3]>]) -> Self {
        let basis = Mat::from_fn(3 * neutral.len(), modes.len(), |r, k| {
            f64::from(modes[k][r / 3][r % 3])
        });
        // Sequential products: faer's parallel ones spin at barriers, slower on a busy machine.
        let mut gram = Mat::<f64>::zeros(modes.len(), modes.len());
        faer::linalg::matmul::matmul(
            &mut gram,
            Accum::Replace,
            basis.transpose(),
            &basis,
            1.0,
            Par::Seq,
        );
        Self {
            neutral: neutral.iter().map(|v| v.map(f64::from)).collect(),
            basis,
            gram,
        }
    }

    pub fn mode_count(&self) -> usize {
        self.basis.ncols()
    }

    /// The face of coefficients `c`: `n + B c`.
    pub fn face(&self, c: &[f64]) -> Vec<[f64; 3]> {
        let mut out = self.neutral.clone();
        for (k, &w) in c.iter().enumerate().take(self.mode_count()) {
            if w == 0.0 {
                continue;
            }
            let col = self.basis.col(k);
            for (i, o) in out.iter_mut().enumerate() {
                for d in 0..3 {
                    o[d] += w * col[3 * i + d];
                }
            }
        }
        out
    }

    /// The coefficients minimising `sum_i w_i |n_i + B_i c - q_i|^2 + lambda |c|^2`; `None` when
    /// the system cannot be solved (no weight at all and no regulariser).
    pub fn solve(&self, targets: &[[f64; 3]], weights: &[f64], lambda: f64) -> Option<Vec<f64>> {
        let n = self.neutral.len();
        if lambda <= 0.0 && !weights.iter().any(|&w| w > 0.0) {
            return None;
        }
        let k = self.mode_count();
        let mut gram = self.gram.clone();
        let lighter: Vec<usize> = (0..n).filter(|&i| weights[i] < 1.0).collect();
        let heavier: Vec<usize> = (0..n).filter(|&i| weights[i] > 1.0).collect();
        self.add_rows(&mut gram, &lighter, weights, -1.0);
        self.add_rows(&mut gram, &heavier, weights, 1.0);
        for j in 0..k {
            gram[(j, j)] += lambda;
        }
        let residual = Mat::from_fn(3 * n, 1, |r, _| {
            let (i, d) = (r / 3, r % 3);
            if weights[i] > 0.0 {
                weights[i] * (targets[i][d] - self.neutral[i][d])
            } else {
                0.0
            }
        });
        let mut rhs = Mat::<f64>::zeros(k, 1);
        faer::linalg::matmul::matmul(
            &mut rhs,
            Accum::Replace,
            self.basis.transpose(),
            &residual,
            1.0,
            Par::Seq,
        );
        let solved = gram.llt(Side::Lower).ok()?.solve(&rhs);
        let c: Vec<f64> = (0..k).map(|j| solved[(j, 0)]).collect();
        c.iter().all(|x| x.is_finite()).then_some(c)
    }

    /// `gram += sign sum_i |w_i - 1| B_i^T B_i` over the vertices `rows`: the weight-1 Gram
    /// `B^T B` corrected to `B^T W B` there.
    fn add_rows(&self, gram: &mut Mat<f64>, rows: &[usize], weights: &[f64], sign: f64) {
        if rows.is_empty() {
            return;
        }
        let scaled = Mat::from_fn(3 * rows.len(), self.mode_count(), |r, j| {
            let i = rows[r / 3];
            (weights[i] - 1.0).abs().sqrt() * self.basis[(3 * i + r % 3, j)]
        });
        faer::linalg::matmul::matmul(
            &mut *gram,
            Accum::Add,
            scaled.transpose(),
            &scaled,
            sign,
            Par::Seq,
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn recovers_the_coefficients_of_a_face_made_from_the_modes() {
        let neutral: Vec<[f32; 3]> = (0..30)
            .map(|i| [i as f32, (i * i % 7) as f32, 0.0])
            .collect();
        let modes: Vec<Vec<[f32; 3]>> = (0..4)
            .map(|k| {
                (0..30)
                    .map(|i| [((i + k) % 5) as f32, 0.0, ((i * (k + 1)) % 3) as f32])
                    .collect()
            })
            .collect();
        let m = IdentityModes::new(&neutral, &modes);
        let truth = [0.5, -1.0, 0.25, 2.0];
        let target = m.face(&truth);
        let got = m.solve(&target, &[1.0; 30], 1e-9).unwrap();
        for (g, t) in got.iter().zip(truth) {
            assert!((g - t).abs() < 1e-6, "{got:?}");
        }
        // Rejected vertices (weight 0) and heavier ones (landmarks) correct the template's Gram.
        let mut weights = [1.0; 30];
        for i in (0..30).step_by(4) {
            weights[i] = 0.0;
        }
        weights[5] = 20.0;
        let mut moved = target.clone();
        for i in (0..30).step_by(4) {
            moved[i] = [100.0, -50.0, 7.0];
        }
        let got = m.solve(&moved, &weights, 1e-9).unwrap();
        for (g, t) in got.iter().zip(truth) {
            assert!((g - t).abs() < 1e-6, "{got:?}");
        }
        assert!(m.solve(&target, &[0.0; 30], 0.0).is_none());
        let damped = m.solve(&target, &[1.0; 30], 1e6).unwrap();
        assert!(damped.iter().all(|c| c.abs() < 0.1), "{damped:?}");
    }
}
