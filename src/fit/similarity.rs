//! Similarity transforms (scale, rotation, translation) and Umeyama's closed-form estimate of
//! one from point pairs; the automatic start of a fit without landmarks picks among candidates.

use faer::Mat;

/// `x_user = scale * rotation * x_model + translation`.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Similarity {
    pub scale: f64,
    /// Row-major rotation matrix.
    pub rotation: [[f64; 3]; 3],
    pub translation: [f64; 3],
}

impl Default for Similarity {
    fn default() -> Self {
        Self::identity()
    }
}

impl Similarity {
    pub fn identity() -> Self {
        Self {
            scale: 1.0,
            rotation: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
            translation: [0.0; 3],
        }
    }

    /// A rotation about the vertical (y) axis by `radians`.
    pub fn yaw(radians: f64) -> Self {
        let (s, c) = radians.sin_cos();
        Self {
            rotation: [[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]],
            ..Self::identity()
        }
    }

    /// The rotation (and scale) alone applied to a vector.
    pub fn apply_vector(&self, v: [f64; 3]) -> [f64; 3] {
        let r = &self.rotation;
        std::array::from_fn(|i| self.scale * (r[i][0] * v[0] + r[i][1] * v[1] + r[i][2] * v[2]))
    }

    pub fn apply(&self, p: [f64; 3]) -> [f64; 3] {
        let v = self.apply_vector(p);
        std::array::from_fn(|i| v[i] + self.translation[i])
    }

    /// The inverse map (user to model).
    pub fn invert(&self, p: [f64; 3]) -> [f64; 3] {
        let d: [f64; 3] = std::array::from_fn(|i| p[i] - self.translation[i]);
        let r = &self.rotation;
        std::array::from_fn(|i| (r[0][i] * d[0] + r[1][i] * d[1] + r[2][i] * d[2]) / self.scale)
    }

    /// A user-frame direction seen in the model frame (rotation only, no scale).
    pub fn invert_direction(&self, v: [f64; 3]) -> [f64; 3] {
        let r = &self.rotation;
        std::array::from_fn(|i| r[0][i] * v[0] + r[1][i] * v[1] + r[2][i] * v[2])
    }

    /// `self ∘ inner`: first `inner`, then `self`.
    pub fn compose(&self, inner: &Similarity) -> Similarity {
        let r = mat_mul(&self.rotation, &inner.rotation);
        Similarity {
            scale: self.scale * inner.scale,
            rotation: r,
            translation: self.apply(inner.translation),
        }
    }
}

fn mat_mul(a: &[[f64; 3]; 3], b: &[[f64; 3]; 3]) -> [[f64; 3]; 3] {
    std::array::from_fn(|i| std::array::from_fn(|j| (0..3).map(|k| a[i][k] * b[k][j]).sum()))
}

/// The similarity `S` minimising `sum w_i |S(src_i) - dst_i|^2` (Umeyama 1991), or `None` when
/// the weighted points are degenerate (fewer than three, or all on one point).
pub fn umeyama(src: &[[f64; 3]], dst: &[[f64; 3]], weights: &[f64]) -> Option<Similarity> {
    let total: f64 = weights.iter().sum();
    if src.len() < 3 || total <= 0.0 {
        return None;
    }
    let mean = |pts: &[[f64; 3]]| -> [f64; 3] {
        let mut m = [0.0; 3];
        for (p, w) in pts.iter().zip(weights) {
            for k in 0..3 {
                m[k] += w * p[k];
            }
        }
        m.map(|x| x / total)
    };
    let (ms, md) = (mean(src), mean(dst));
    let mut cov = Mat::<f64>::zeros(3, 3);
    let mut var_src = 0.0;
    for ((s, d), w) in src.iter().zip(dst).zip(weights) {
        let (a, b): ([f64; 3], [f64; 3]) = (
            std::array::from_fn(|k| s[k] - ms[k]),
            std::array::from_fn(|k| d[k] - md[k]),
        );
        for i in 0..3 {
            for j in 0..3 {
                cov[(i, j)] += w * b[i] * a[j];
            }
            var_src += w * a[i] * a[i];
        }
    }
    if var_src <= f64::MIN_POSITIVE {
        return None;
    }
    let svd = cov.svd().ok()?;
    let (u, v, sigma) = (svd.U(), svd.V(), svd.S().column_vector());
    let det = |m: faer::MatRef<'_, f64>| {
        m[(0, 0)] * (m[(1, 1)] * m[(2, 2)] - m[(1, 2)] * m[(2, 1)])
            - m[(0, 1)] * (m[(1, 0)] * m[(2, 2)] - m[(1, 2)] * m[(2, 0)])
            + m[(0, 2)] * (m[(1, 0)] * m[(2, 1)] - m[(1, 1)] * m[(2, 0)])
    };
    let sign = if det(u) * det(v) < 0.0 { -1.0 } else { 1.0 };
    let diag = [1.0, 1.0, sign];
    let rotation: [[f64; 3]; 3] = std::array::from_fn(|i| {
        std::array::from_fn(|j| (0..3).map(|k| u[(i, k)] * diag[k] * v[(j, k)]).sum())
    });
    let trace: f64 = (0..3).map(|k| sigma[k] * diag[k]).sum();
    let scale = trace / var_src;
    if !(scale.is_finite() && scale > 0.0) {
        return None;
    }
    let rotated = Similarity {
        scale,
        rotation,
        translation: [0.0; 3],
    }
    .apply(ms);
    Some(Similarity {
        scale,
        rotation,
        translation: std::array::from_fn(|k| md[k] - rotated[k]),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn umeyama_recovers_a_known_similarity() {
        let truth = Similarity {
            scale: 3.5,
            translation: [1.0, -2.0, 0.5],
            ..Similarity::yaw(0.4)
        };
        let src: Vec<[f64; 3]> = (0..20)
            .map(|i| {
                let t = i as f64;
                [t.sin(), (1.3 * t).cos(), 0.1 * t]
            })
            .collect();
        let dst: Vec<[f64; 3]> = src.iter().map(|p| truth.apply(*p)).collect();
        let got = umeyama(&src, &dst, &vec![1.0; src.len()]).unwrap();
        assert!((got.scale - truth.scale).abs() < 1e-9);
        for i in 0..3 {
            assert!((got.translation[i] - truth.translation[i]).abs() < 1e-9);
            for j in 0..3 {
                assert!((got.rotation[i][j] - truth.rotation[i][j]).abs() < 1e-9);
            }
        }
        let back = got.invert(got.apply([0.3, 0.2, 0.1]));
        assert!((back[0] - 0.3).abs() < 1e-12 && (back[2] - 0.1).abs() < 1e-12);
        assert!(umeyama(&src[..2], &dst[..2], &[1.0, 1.0]).is_none());
        assert!(umeyama(&[[1.0; 3]; 4], &[[2.0; 3]; 4], &[1.0; 4]).is_none());
    }

    #[test]
    fn composition_applies_inner_first() {
        let a = Similarity {
            scale: 2.0,
            translation: [1.0, 0.0, 0.0],
            ..Similarity::yaw(0.3)
        };
        let b = Similarity {
            scale: 0.5,
            translation: [0.0, 3.0, 0.0],
            ..Similarity::yaw(-1.1)
        };
        let p = [0.2, -0.4, 0.9];
        let (x, y) = (a.compose(&b).apply(p), a.apply(b.apply(p)));
        for k in 0..3 {
            assert!((x[k] - y[k]).abs() < 1e-12);
        }
    }
}
