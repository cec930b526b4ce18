//! Similarity transforms (scale, rotation, translation) and Umeyama's closed-form estimate of
//! one from point pairs; the automatic start of a fit without landmarks picks among candidates.

use crate::mesh::vec3::{cross, dot, sub};
use faer::Mat;
use faer::linalg::solvers::Solve;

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

/// One linearised point-to-plane step (Chen and Medioni 1991, with a scale): the similarity,
/// close to the identity, that moves `src` toward the planes through `dst` with unit `normals`,
/// minimising `sum w_i ((S(src_i) - dst_i) . n_i)^2` to first order. Unlike a point-to-point
/// step it does not hold a point back from sliding along the surface to where its pair will be
/// next, so it settles in a few steps where point-to-point creeps. `None` when degenerate.
pub fn point_to_plane(
    src: &[[f64; 3]],
    dst: &[[f64; 3]],
    normals: &[[f64; 3]],
    weights: &[f64],
) -> Option<Similarity> {
    let total: f64 = weights.iter().sum();
    if src.len() < 7 || total <= 0.0 {
        return None;
    }
    let mut centre = [0.0; 3];
    for (p, w) in src.iter().zip(weights) {
        for k in 0..3 {
            centre[k] += w * p[k] / total;
        }
    }
    // Unknowns: rotation vector, translation, log scale (about the centre).
    let mut a = Mat::<f64>::zeros(7, 7);
    let mut b = Mat::<f64>::zeros(7, 1);
    for (((p, q), n), &w) in src.iter().zip(dst).zip(normals).zip(weights) {
        if w <= 0.0 {
            continue;
        }
        let x = sub(*p, centre);
        let c = cross(x, *n);
        let j = [c[0], c[1], c[2], n[0], n[1], n[2], dot(x, *n)];
        let d = dot(sub(*p, *q), *n);
        for r in 0..7 {
            b[(r, 0)] -= w * d * j[r];
            for s in 0..=r {
                a[(r, s)] += w * j[r] * j[s];
            }
        }
    }
    let trace: f64 = (0..7).map(|r| a[(r, r)]).sum();
    if !(trace.is_finite() && trace > 0.0) {
        return None;
    }
    // A light damping leaves the directions the planes do not fix (a flat patch's slide) still.
    for r in 0..7 {
        a[(r, r)] += 1e-6 * trace / 7.0;
        for s in 0..r {
            a[(s, r)] = a[(r, s)];
        }
    }
    let theta = a.llt(faer::Side::Lower).ok()?.solve(&b);
    let t: [f64; 7] = std::array::from_fn(|r| theta[(r, 0)]);
    if !t.iter().all(|x| x.is_finite()) {
        return None;
    }
    let scale = t[6].exp();
    let rotation = rodrigues([t[0], t[1], t[2]]);
    let turned = Similarity {
        scale,
        rotation,
        translation: [0.0; 3],
    }
    .apply(centre);
    Some(Similarity {
        scale,
        rotation,
        translation: std::array::from_fn(|k| centre[k] + t[3 + k] - turned[k]),
    })
}

/// The rotation by the rotation vector `w` (axis times angle).
fn rodrigues(w: [f64; 3]) -> [[f64; 3]; 3] {
    let angle = dot(w, w).sqrt();
    if angle < 1e-12 {
        return Similarity::identity().rotation;
    }
    let k = w.map(|x| x / angle);
    let (s, c) = angle.sin_cos();
    let kx = [[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]];
    std::array::from_fn(|i| {
        std::array::from_fn(|j| {
            let kk: f64 = (0..3).map(|m| kx[i][m] * kx[m][j]).sum();
            f64::from(u8::from(i == j)) + s * kx[i][j] + (1.0 - c) * kk
        })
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

    /// Points on a curved patch, moved by a small similarity: a few point-to-plane steps with
    /// the true pairs' planes recover it.
    #[test]
    fn point_to_plane_steps_recover_a_small_similarity() {
        let truth = Similarity {
            scale: 1.05,
            translation: [0.05, -0.03, 0.02],
            ..Similarity::yaw(0.08)
        };
        let src: Vec<[f64; 3]> = (0..15)
            .flat_map(|i| (0..15).map(move |j| (i as f64 / 7.0 - 1.0, j as f64 / 7.0 - 1.0)))
            .map(|(x, y)| [x, y, 0.5 * (x * x + 0.7 * y * y) + 0.2 * x * y * y])
            .collect();
        let normals: Vec<[f64; 3]> = src
            .iter()
            .map(|p| {
                let (x, y) = (p[0], p[1]);
                let n = [-(x + 0.2 * y * y), -(0.7 * y + 0.4 * x * y), 1.0];
                let l = dot(n, n).sqrt();
                n.map(|v| v / l)
            })
            .collect();
        let dst: Vec<[f64; 3]> = src.iter().map(|p| truth.apply(*p)).collect();
        let dst_normals: Vec<[f64; 3]> = normals
            .iter()
            .map(|n| truth.apply_vector(*n).map(|v| v / truth.scale))
            .collect();
        let weights = vec![1.0; src.len()];
        let mut got = Similarity::identity();
        for _ in 0..6 {
            let moved: Vec<[f64; 3]> = src.iter().map(|p| got.apply(*p)).collect();
            let step = point_to_plane(&moved, &dst, &dst_normals, &weights).unwrap();
            got = step.compose(&got);
        }
        assert!((got.scale - truth.scale).abs() < 1e-6, "{got:?}");
        for i in 0..3 {
            assert!(
                (got.translation[i] - truth.translation[i]).abs() < 1e-6,
                "{got:?}"
            );
            for j in 0..3 {
                assert!((got.rotation[i][j] - truth.rotation[i][j]).abs() < 1e-6);
            }
        }
        assert!(point_to_plane(&src[..3], &dst[..3], &normals[..3], &[1.0; 3]).is_none());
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
