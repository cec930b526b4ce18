//! Down- and up-sampling between hierarchy levels (CoMA's D and U).
//!
//! D is a selection: coarse vertex `j` is fine vertex `kept[j]`. U maps every
//! fine vertex to the closest point of the coarse surface, written as three
//! coarse vertex ids and barycentric weights; kept vertices map to themselves
//! with weight 1. The nearest triangle comes from a uniform grid over the
//! coarse triangles, searched in growing shells around the query point.

use super::Mesh;
use super::vec3::{bounds, dot, sub};

/// Sampling failures.
#[derive(Debug, thiserror::Error)]
pub enum SamplingError {
    #[error("the coarse mesh has no triangles")]
    NoTriangles,
    #[error("kept vertex id {id} is out of range for {vertex_count} fine vertices")]
    KeptOutOfRange { id: u32, vertex_count: usize },
    #[error("kept ids must be strictly ascending (at position {position})")]
    KeptNotAscending { position: usize },
    #[error("the coarse mesh has {coarse} vertices but {kept} kept ids")]
    CountMismatch { coarse: usize, kept: usize },
    #[error("coarse face {face} references vertex {vertex} outside the coarse mesh")]
    FaceOutOfRange { face: usize, vertex: u32 },
}

/// The up-sampling: per fine vertex, 3 coarse ids and barycentric weights (sum 1).
#[derive(Debug, Clone, PartialEq)]
pub struct UpSampling {
    pub ids: Vec<[u32; 3]>,
    pub weights: Vec<[f32; 3]>,
}

impl UpSampling {
    /// Interpolate coarse per-vertex values onto the fine vertices.
    pub fn apply(&self, coarse: &[[f32; 3]]) -> Vec<[f32; 3]> {
        self.ids
            .iter()
            .zip(&self.weights)
            .map(|(ids, w)| {
                let mut out = [0.0f32; 3];
                for k in 0..3 {
                    let p = coarse[ids[k] as usize];
                    for c in 0..3 {
                        out[c] += w[k] * p[c];
                    }
                }
                out
            })
            .collect()
    }
}

/// Select the kept vertices' values (the down-sampling D). An id out of
/// range (never in a validated topology) gives `T::default()`.
pub fn down_sample<T: Copy + Default>(fine: &[T], kept: &[u32]) -> Vec<T> {
    kept.iter()
        .map(|&i| fine.get(i as usize).copied().unwrap_or_default())
        .collect()
}

/// Build U: each fine vertex projected onto its nearest coarse triangle.
pub fn up_sampling(
    fine: &[[f32; 3]],
    kept: &[u32],
    coarse: &Mesh,
) -> Result<UpSampling, SamplingError> {
    check_inputs(fine.len(), kept, coarse)?;
    let mut coarse_of = vec![u32::MAX; fine.len()];
    for (j, &i) in kept.iter().enumerate() {
        coarse_of[i as usize] = j as u32;
    }
    let grid = TriangleGrid::new(coarse)?;
    let mut ids = Vec::with_capacity(fine.len());
    let mut weights = Vec::with_capacity(fine.len());
    for (i, p) in fine.iter().enumerate() {
        let j = coarse_of[i];
        if j != u32::MAX {
            ids.push([j, j, j]);
            weights.push([1.0, 0.0, 0.0]);
            continue;
        }
        let (tri, bary) = grid.nearest(p.map(f64::from));
        ids.push(coarse.faces[tri]);
        weights.push(normalised(bary));
    }
    Ok(UpSampling { ids, weights })
}

fn check_inputs(fine_count: usize, kept: &[u32], coarse: &Mesh) -> Result<(), SamplingError> {
    if coarse.faces.is_empty() {
        return Err(SamplingError::NoTriangles);
    }
    if coarse.vertices.len() != kept.len() {
        return Err(SamplingError::CountMismatch {
            coarse: coarse.vertices.len(),
            kept: kept.len(),
        });
    }
    for (position, &id) in kept.iter().enumerate() {
        if id as usize >= fine_count {
            return Err(SamplingError::KeptOutOfRange {
                id,
                vertex_count: fine_count,
            });
        }
        if position > 0 && kept[position - 1] >= id {
            return Err(SamplingError::KeptNotAscending { position });
        }
    }
    for (face, f) in coarse.faces.iter().enumerate() {
        if let Some(&vertex) = f.iter().find(|&&x| x as usize >= kept.len()) {
            return Err(SamplingError::FaceOutOfRange { face, vertex });
        }
    }
    Ok(())
}

/// Barycentric weights as f32 that sum to 1.
fn normalised(b: [f64; 3]) -> [f32; 3] {
    let s = b[0] + b[1] + b[2];
    let w = if s > 0.0 {
        b.map(|x| x / s)
    } else {
        [1.0, 0.0, 0.0]
    };
    let (w0, w1) = (w[0] as f32, w[1] as f32);
    [w0, w1, 1.0 - w0 - w1]
}

/// A uniform grid of cells, each listing the triangles whose bounding box touches it.
pub struct TriangleGrid {
    tris: Vec<[[f64; 3]; 3]>,
    origin: [f64; 3],
    cell: f64,
    dims: [usize; 3],
    cells: Vec<Vec<u32>>,
}

/// Most cells per triangle the grid may use.
const MAX_CELLS_PER_TRIANGLE: usize = 32;

impl TriangleGrid {
    pub fn new(mesh: &Mesh) -> Result<Self, SamplingError> {
        Self::with_min_cell(mesh, 0.0)
    }

    /// A grid whose cells are at least `min_cell` wide (a coarser grid answers queries far from
    /// the surface in fewer cells, at the price of more triangles per cell).
    pub fn with_min_cell(mesh: &Mesh, min_cell: f64) -> Result<Self, SamplingError> {
        if mesh.faces.is_empty() {
            return Err(SamplingError::NoTriangles);
        }
        let tris: Vec<[[f64; 3]; 3]> = mesh
            .faces
            .iter()
            .map(|f| f.map(|i| mesh.vertices[i as usize].map(f64::from)))
            .collect();
        let (lo, hi) = bounds(tris.iter().flatten().copied());
        let mean_extent = tris
            .iter()
            .map(|t| {
                let (a, b) = bounds(t.iter().copied());
                (0..3).map(|k| b[k] - a[k]).fold(0.0, f64::max)
            })
            .sum::<f64>()
            / tris.len() as f64;
        let span = (0..3).map(|k| hi[k] - lo[k]).fold(0.0, f64::max);
        let mut cell = mean_extent.max(span * 1e-6).max(min_cell).max(1e-9);
        let dims_for = |cell: f64| -> [usize; 3] {
            std::array::from_fn(|k| (((hi[k] - lo[k]) / cell) as usize + 1).max(1))
        };
        let mut dims = dims_for(cell);
        while dims.iter().product::<usize>() > MAX_CELLS_PER_TRIANGLE * tris.len() {
            cell *= 1.5;
            dims = dims_for(cell);
        }
        let mut grid = TriangleGrid {
            cells: vec![Vec::new(); dims.iter().product()],
            tris,
            origin: lo,
            cell,
            dims,
        };
        grid.fill();
        Ok(grid)
    }

    fn fill(&mut self) {
        for (ti, t) in self.tris.iter().enumerate() {
            let (a, b) = bounds(t.iter().copied());
            let (ca, cb) = (self.cell_of(a), self.cell_of(b));
            for z in ca[2]..=cb[2] {
                for y in ca[1]..=cb[1] {
                    for x in ca[0]..=cb[0] {
                        let idx = self.index([x, y, z]);
                        self.cells[idx].push(ti as u32);
                    }
                }
            }
        }
    }

    fn cell_of(&self, p: [f64; 3]) -> [usize; 3] {
        std::array::from_fn(|k| {
            let c = ((p[k] - self.origin[k]) / self.cell).floor();
            if c <= 0.0 {
                0
            } else {
                (c as usize).min(self.dims[k] - 1)
            }
        })
    }

    fn index(&self, c: [usize; 3]) -> usize {
        (c[2] * self.dims[1] + c[1]) * self.dims[0] + c[0]
    }

    /// The nearest triangle to `p` and the barycentric weights of the closest point
    /// (ties: the smaller triangle id).
    pub fn nearest(&self, p: [f64; 3]) -> (usize, [f64; 3]) {
        let max_r = *self.dims.iter().max().unwrap_or(&1);
        match self.search(p, max_r) {
            Some((_, t, b)) => (t, b),
            None => self.brute_force(p),
        }
    }

    /// The nearest triangle within `radius` of `p` and its barycentric weights, or `None` when
    /// no triangle is that close (a search that stops early: far points cost little).
    pub fn nearest_within(&self, p: [f64; 3], radius: f64) -> Option<(usize, [f64; 3])> {
        let max_r = *self.dims.iter().max().unwrap_or(&1);
        let reach = ((radius / self.cell).ceil() as usize)
            .saturating_add(1)
            .min(max_r);
        let (d2, t, b) = self.search(p, reach)?;
        (d2 <= radius * radius).then_some((t, b))
    }

    /// Shells of cells around `p` up to Chebyshev radius `max_r`, stopping once the best
    /// triangle is closer than the shells not yet visited.
    fn search(&self, p: [f64; 3], max_r: usize) -> Option<(f64, usize, [f64; 3])> {
        let c = self.cell_of(p);
        let mut best: Option<(f64, usize, [f64; 3])> = None;
        for r in 0..=max_r {
            self.visit_shell(c, r, |ti| {
                let (d2, bary) = closest_point_on_triangle(p, self.tris[ti]);
                let better = match best {
                    None => true,
                    Some((bd, bt, _)) => d2 < bd || (d2 == bd && ti < bt),
                };
                if better {
                    best = Some((d2, ti, bary));
                }
            });
            if let Some((bd, _, _)) = best {
                let reach = r as f64 * self.cell;
                if bd <= reach * reach {
                    break;
                }
            }
        }
        best
    }

    fn brute_force(&self, p: [f64; 3]) -> (usize, [f64; 3]) {
        let mut best = (f64::INFINITY, 0, [1.0, 0.0, 0.0]);
        for (ti, t) in self.tris.iter().enumerate() {
            let (d2, b) = closest_point_on_triangle(p, *t);
            if d2 < best.0 {
                best = (d2, ti, b);
            }
        }
        (best.1, best.2)
    }

    /// Calls `f` for every triangle id in the cells at Chebyshev distance exactly `r` from `c`.
    fn visit_shell(&self, c: [usize; 3], r: usize, mut f: impl FnMut(usize)) {
        let range = |k: usize| (c[k].saturating_sub(r), (c[k] + r).min(self.dims[k] - 1));
        let ((x0, x1), (y0, y1), (z0, z1)) = (range(0), range(1), range(2));
        for z in z0..=z1 {
            for y in y0..=y1 {
                // Inside the shell's y-z rim only the two x ends lie on the shell: visiting just
                // those keeps a search of radius R at O(R^3) cells, not O(R^4).
                let rim = z.abs_diff(c[2]) == r || y.abs_diff(c[1]) == r;
                let mut visit = |x: usize| {
                    for &ti in &self.cells[self.index([x, y, z])] {
                        f(ti as usize);
                    }
                };
                if rim {
                    (x0..=x1).for_each(&mut visit);
                } else {
                    if c[0] >= r {
                        visit(c[0] - r);
                    }
                    if r > 0 && c[0] + r < self.dims[0] {
                        visit(c[0] + r);
                    }
                }
            }
        }
    }
}

/// Squared distance from `p` to triangle `t` and the closest point's barycentric
/// weights (Ericson, Real-Time Collision Detection, 5.1.5).
pub fn closest_point_on_triangle(p: [f64; 3], t: [[f64; 3]; 3]) -> (f64, [f64; 3]) {
    let [a, b, c] = t;
    let (ab, ac, ap) = (sub(b, a), sub(c, a), sub(p, a));
    let (d1, d2) = (dot(ab, ap), dot(ac, ap));
    let bary = if d1 <= 0.0 && d2 <= 0.0 {
        [1.0, 0.0, 0.0]
    } else {
        let bp = sub(p, b);
        let (d3, d4) = (dot(ab, bp), dot(ac, bp));
        let cp = sub(p, c);
        let (d5, d6) = (dot(ab, cp), dot(ac, cp));
        let vc = d1 * d4 - d3 * d2;
        let vb = d5 * d2 - d1 * d6;
        let va = d3 * d6 - d5 * d4;
        if d3 >= 0.0 && d4 <= d3 {
            [0.0, 1.0, 0.0]
        } else if vc <= 0.0 && d1 >= 0.0 && d3 <= 0.0 {
            let v = d1 / (d1 - d3);
            [1.0 - v, v, 0.0]
        } else if d6 >= 0.0 && d5 <= d6 {
            [0.0, 0.0, 1.0]
        } else if vb <= 0.0 && d2 >= 0.0 && d6 <= 0.0 {
            let w = d2 / (d2 - d6);
            [1.0 - w, 0.0, w]
        } else if va <= 0.0 && (d4 - d3) >= 0.0 && (d5 - d6) >= 0.0 {
            let w = (d4 - d3) / ((d4 - d3) + (d5 - d6));
            [0.0, 1.0 - w, w]
        } else {
            let denom = va + vb + vc;
            if denom.abs() <= f64::MIN_POSITIVE {
                [1.0, 0.0, 0.0]
            } else {
                let (v, w) = (vb / denom, vc / denom);
                [1.0 - v - w, v, w]
            }
        }
    };
    let q: [f64; 3] = std::array::from_fn(|k| bary[0] * a[k] + bary[1] * b[k] + bary[2] * c[k]);
    let d = sub(p, q);
    (dot(d, d), bary)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn closest_point_regions() {
        let t = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]];
        let (d, b) = closest_point_on_triangle([0.25, 0.25, 2.0], t);
        assert!((d - 4.0).abs() < 1e-12);
        assert!(
            (b[0] - 0.5).abs() < 1e-12
                && (b[1] - 0.25).abs() < 1e-12
                && (b[2] - 0.25).abs() < 1e-12
        );
        let (d, b) = closest_point_on_triangle([-1.0, -1.0, 0.0], t);
        assert!((d - 2.0).abs() < 1e-12);
        assert_eq!(b, [1.0, 0.0, 0.0]);
        let (d, b) = closest_point_on_triangle([0.5, -3.0, 0.0], t);
        assert!((d - 9.0).abs() < 1e-12);
        assert!((b[1] - 0.5).abs() < 1e-12 && b[2] == 0.0);
        let (d, b) = closest_point_on_triangle([1.0, 1.0, 0.0], t);
        assert!((d - 0.5).abs() < 1e-12);
        assert!((b[1] - 0.5).abs() < 1e-12 && (b[2] - 0.5).abs() < 1e-12);
    }

    /// A wavy grid: the grid search must agree with brute force everywhere.
    #[test]
    fn grid_search_matches_brute_force() {
        let mesh = crate::mesh::test_surface(12, |x, y| {
            let (fx, fy) = (x as f32 * 0.7, y as f32 * 0.5);
            [fx, fy, (fx * 0.9).sin() * (fy * 1.3).cos()]
        });
        let grid = TriangleGrid::new(&mesh).unwrap();
        for k in 0..400 {
            let s = k as f64;
            let p = [
                (s * 0.37).sin() * 6.0 + 3.0,
                (s * 0.61).cos() * 5.0 + 2.5,
                (s * 0.13).sin() * 3.0,
            ];
            let (t, b) = grid.nearest(p);
            let (bt, _) = grid.brute_force(p);
            let d_grid = closest_point_on_triangle(p, grid.tris[t]).0;
            let d_brute = closest_point_on_triangle(p, grid.tris[bt]).0;
            assert!(
                (d_grid - d_brute).abs() < 1e-12,
                "query {k}: {d_grid} vs {d_brute}"
            );
            assert!(b.iter().all(|&w| (-1e-12..=1.0 + 1e-12).contains(&w)));
        }
    }

    #[test]
    fn kept_vertices_map_to_themselves_and_planar_points_are_exact() {
        // Square split into two triangles; fine mesh adds the centre and edge midpoints.
        let coarse = Mesh::new(
            vec![
                [0.0, 0.0, 0.0],
                [2.0, 0.0, 0.0],
                [2.0, 2.0, 0.0],
                [0.0, 2.0, 0.0],
            ],
            vec![[0, 1, 2], [0, 2, 3]],
        );
        let fine = vec![
            [0.0, 0.0, 0.0],
            [1.0, 0.0, 0.0],
            [2.0, 0.0, 0.0],
            [1.0, 1.0, 0.0],
            [2.0, 2.0, 0.0],
            [0.0, 2.0, 0.0],
            [0.5, 1.5, 0.3],
        ];
        let kept = vec![0, 2, 4, 5];
        let up = up_sampling(&fine, &kept, &coarse).unwrap();
        assert_eq!(up.ids[2], [1, 1, 1]);
        assert_eq!(up.weights[2], [1.0, 0.0, 0.0]);
        let back = up.apply(&coarse.vertices);
        for (i, (a, b)) in fine.iter().zip(&back).enumerate() {
            let expect_z = if i == 6 { 0.0 } else { a[2] };
            assert!(
                (a[0] - b[0]).abs() < 1e-6 && (a[1] - b[1]).abs() < 1e-6,
                "{i}: {a:?} {b:?}"
            );
            assert!((b[2] - expect_z).abs() < 1e-6);
        }
        for w in &up.weights {
            assert!((w.iter().sum::<f32>() - 1.0).abs() < 1e-6);
        }
    }

    #[test]
    fn bad_inputs_are_refused() {
        let coarse = Mesh::new(
            vec![[0.0; 3], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]],
            vec![[0, 1, 2]],
        );
        let fine = vec![[0.0; 3]; 3];
        assert!(matches!(
            up_sampling(&fine, &[0, 1, 5], &coarse),
            Err(SamplingError::KeptOutOfRange { id: 5, .. })
        ));
        assert!(matches!(
            up_sampling(&fine, &[1, 0, 2], &coarse),
            Err(SamplingError::KeptNotAscending { position: 1 })
        ));
        assert!(matches!(
            up_sampling(&fine, &[0, 1], &coarse),
            Err(SamplingError::CountMismatch { .. })
        ));
    }
}
