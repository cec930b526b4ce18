//! The uniform graph Laplacian of a triangle mesh and the surface-quality measures built on it (noise ratio, flipped and tangled triangles).
//!
//! `(L x)_v = x_v - mean_{u in N(v)} x_u`, `N(v)` the vertices sharing an edge with `v`
//! (isolated vertices: `(L x)_v = 0`). On a displacement field `D` the noise of a frame is
//! `r(D) = |L D| / |D|` (Frobenius norms): smooth fields have small `r`, per-vertex noise
//! raises it. The quality metrics of `docs/metrics.md` compare `r` of a generated frame with
//! `r` of the ground truth.

use std::collections::BTreeSet;

/// The uniform graph Laplacian as neighbour lists.
#[derive(Debug, Clone, PartialEq)]
pub struct UniformLaplacian {
    neighbours: Vec<Vec<u32>>,
}

impl UniformLaplacian {
    /// From `faces` over `vertex_count` vertices; face ids out of range are ignored.
    pub fn new(vertex_count: usize, faces: &[[u32; 3]]) -> Self {
        let mut sets = vec![BTreeSet::new(); vertex_count];
        for f in faces {
            for k in 0..3 {
                let (a, b) = (f[k], f[(k + 1) % 3]);
                if a == b || a as usize >= vertex_count || b as usize >= vertex_count {
                    continue;
                }
                sets[a as usize].insert(b);
                sets[b as usize].insert(a);
            }
        }
        Self {
            neighbours: sets.into_iter().map(|s| s.into_iter().collect()).collect(),
        }
    }

    pub fn vertex_count(&self) -> usize {
        self.neighbours.len()
    }

    /// The neighbours of every vertex, ascending.
    pub fn neighbours(&self) -> &[Vec<u32>] {
        &self.neighbours
    }

    /// The largest vertex degree.
    pub fn max_degree(&self) -> usize {
        self.neighbours.iter().map(Vec::len).max().unwrap_or(0)
    }

    /// `L x` for one value per vertex (`x.len()` must be the vertex count; extra values are ignored).
    pub fn apply(&self, x: &[[f32; 3]]) -> Vec<[f32; 3]> {
        self.neighbours
            .iter()
            .zip(x)
            .map(|(nb, xv)| {
                if nb.is_empty() {
                    return [0.0; 3];
                }
                let mut mean = [0f64; 3];
                for &u in nb {
                    let xu = x.get(u as usize).copied().unwrap_or(*xv);
                    for k in 0..3 {
                        mean[k] += f64::from(xu[k]);
                    }
                }
                let n = nb.len() as f64;
                [0, 1, 2].map(|k| (f64::from(xv[k]) - mean[k] / n) as f32)
            })
            .collect()
    }

    /// `r(D) = |L D| / |D|`; `None` for a field that does not move.
    pub fn noise(&self, displacement: &[[f32; 3]]) -> Option<f64> {
        let den = frobenius(displacement);
        if den <= f64::EPSILON {
            return None;
        }
        Some(frobenius(&self.apply(displacement)) / den)
    }
}

fn frobenius(x: &[[f32; 3]]) -> f64 {
    x.iter()
        .flat_map(|p| p.iter())
        .map(|&v| f64::from(v) * f64::from(v))
        .sum::<f64>()
        .sqrt()
}

/// The (unnormalised) normal of triangle `f` of `points`.
fn face_normal(points: &[[f32; 3]], f: &[u32; 3]) -> Option<[f64; 3]> {
    let p = |i: u32| points.get(i as usize).map(|q| q.map(f64::from));
    let (a, b, c) = (p(f[0])?, p(f[1])?, p(f[2])?);
    let (u, v) = (
        [0, 1, 2].map(|k| b[k] - a[k]),
        [0, 1, 2].map(|k| c[k] - a[k]),
    );
    Some([
        u[1] * v[2] - u[2] * v[1],
        u[2] * v[0] - u[0] * v[2],
        u[0] * v[1] - u[1] * v[0],
    ])
}

/// The share (0..1) of `faces` whose normal in `mesh` points against its normal in `neutral`
/// (negative dot product). Degenerate triangles of the neutral are not counted.
pub fn flipped_share(faces: &[[u32; 3]], neutral: &[[f32; 3]], mesh: &[[f32; 3]]) -> f64 {
    let (mut flipped, mut counted) = (0usize, 0usize);
    for f in faces {
        let (Some(n0), Some(n1)) = (face_normal(neutral, f), face_normal(mesh, f)) else {
            continue;
        };
        if n0.iter().all(|&x| x == 0.0) {
            continue;
        }
        counted += 1;
        if n0[0] * n1[0] + n0[1] * n1[1] + n0[2] * n1[2] < 0.0 {
            flipped += 1;
        }
    }
    if counted == 0 {
        0.0
    } else {
        flipped as f64 / counted as f64
    }
}

/// The faces sharing an edge with each face (at most 3 on a manifold mesh), ascending.
pub fn edge_neighbour_faces(faces: &[[u32; 3]]) -> Vec<Vec<u32>> {
    let mut by_edge: std::collections::HashMap<(u32, u32), Vec<u32>> = Default::default();
    for (i, f) in faces.iter().enumerate() {
        for k in 0..3 {
            let (a, b) = (f[k], f[(k + 1) % 3]);
            by_edge
                .entry((a.min(b), a.max(b)))
                .or_default()
                .push(i as u32);
        }
    }
    let mut out = vec![BTreeSet::new(); faces.len()];
    for sharing in by_edge.values() {
        for &f in sharing {
            out[f as usize].extend(sharing.iter().copied().filter(|&g| g != f));
        }
    }
    out.into_iter().map(|s| s.into_iter().collect()).collect()
}

/// Per face of `points`: whether it is tangled, its normal pointing against the sum of its edge
/// neighbours' unit normals (`neighbours` from [`edge_neighbour_faces`]); `None` when it is
/// degenerate or has no neighbour normal to compare with. Each face's normal is made once.
pub fn tangled_faces(
    faces: &[[u32; 3]],
    neighbours: &[Vec<u32>],
    points: &[[f32; 3]],
) -> Vec<Option<bool>> {
    let unit = |n: [f64; 3]| {
        let len = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
        (len > 0.0).then(|| n.map(|x| x / len))
    };
    let normals: Vec<Option<[f64; 3]>> = faces
        .iter()
        .map(|f| face_normal(points, f).and_then(unit))
        .collect();
    normals
        .iter()
        .zip(neighbours)
        .map(|(own, nb)| {
            let own = (*own)?;
            let mut around = [0f64; 3];
            for n in nb
                .iter()
                .filter_map(|&g| normals.get(g as usize).copied().flatten())
            {
                (0..3).for_each(|k| around[k] += n[k]);
            }
            (around != [0.0; 3])
                .then(|| own[0] * around[0] + own[1] * around[1] + own[2] * around[2] < 0.0)
        })
        .collect()
}

/// The share (0..1) of faces tangled in `mesh` (see [`tangled_faces`]) among those that are
/// not in the neutral (`neutral_tangles`, [`tangled_faces`] of the neutral): a local fold.
/// Unlike [`flipped_share`], a region that turns past 90 degrees as a whole (a crease rolling
/// in) is not counted. Faces degenerate or tangled in the neutral are not counted.
pub fn tangled_share(
    neutral_tangles: &[Option<bool>],
    faces: &[[u32; 3]],
    neighbours: &[Vec<u32>],
    mesh: &[[f32; 3]],
) -> f64 {
    let now = tangled_faces(faces, neighbours, mesh);
    let (mut tangled, mut counted) = (0usize, 0usize);
    for (before, after) in neutral_tangles.iter().zip(&now) {
        if *before != Some(false) {
            continue;
        }
        counted += 1;
        if *after == Some(true) {
            tangled += 1;
        }
    }
    if counted == 0 {
        0.0
    } else {
        tangled as f64 / counted as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    use crate::mesh::test_grid as grid;

    #[test]
    fn neighbours_of_a_grid() {
        let (v, f) = grid(3);
        let lap = UniformLaplacian::new(v.len(), &f);
        // the centre of a 3x3 grid with this diagonal has 6 edge neighbours
        assert_eq!(lap.neighbours()[4], vec![0, 1, 3, 5, 7, 8]);
        assert_eq!(lap.neighbours()[0], vec![1, 3, 4]);
        assert_eq!(lap.max_degree(), 6);
    }

    #[test]
    fn a_constant_field_has_zero_noise_and_a_spike_has_known_noise() {
        let (v, f) = grid(5);
        let lap = UniformLaplacian::new(v.len(), &f);
        let flat = vec![[0.3f32, -0.2, 1.0]; v.len()];
        let r = lap.noise(&flat).expect("moves");
        assert!(r < 1e-6, "{r}");
        // a unit spike at the centre (degree 6): L at the centre is 1, at each of its 6
        // neighbours -1/deg(u); |L D| = sqrt(1 + sum 1/deg(u)^2), |D| = 1
        let mut spike = vec![[0f32; 3]; v.len()];
        spike[12] = [0.0, 0.0, 1.0];
        let expected: f64 = (1.0
            + lap.neighbours()[12]
                .iter()
                .map(|&u| 1.0 / (lap.neighbours()[u as usize].len() as f64).powi(2))
                .sum::<f64>())
        .sqrt();
        let r = lap.noise(&spike).expect("moves");
        assert!((r - expected).abs() < 1e-6, "{r} vs {expected}");
        assert!(lap.noise(&vec![[0.0; 3]; v.len()]).is_none());
    }

    #[test]
    fn a_linear_field_is_smooth_inside() {
        let (v, f) = grid(6);
        let lap = UniformLaplacian::new(v.len(), &f);
        let d: Vec<[f32; 3]> = v.iter().map(|p| [0.0, 0.0, 0.1 * p[0]]).collect();
        let l = lap.apply(&d);
        // interior vertices have symmetric neighbourhoods: L of a linear field is 0 there
        for j in 1..5 {
            for i in 1..5 {
                assert!(l[j * 6 + i][2].abs() < 1e-6);
            }
        }
    }

    #[test]
    fn a_local_fold_is_tangled_and_a_turn_as_a_whole_is_not() {
        let (v, f) = grid(4);
        let nb = edge_neighbour_faces(&f);
        // the first cell's two triangles share their diagonal; an interior face has 3 neighbours
        assert_eq!(nb[0], vec![1, 3]);
        assert_eq!(nb.iter().map(Vec::len).max(), Some(3));
        let neutral = tangled_faces(&f, &nb, &v);
        assert!(neutral.iter().all(|t| *t == Some(false)));
        assert_eq!(tangled_share(&neutral, &f, &nb, &v), 0.0);
        // a mirror image turns every triangle over, together: flipped, not tangled
        let mirrored: Vec<[f32; 3]> = v.iter().map(|p| [-p[0], p[1], p[2]]).collect();
        assert_eq!(flipped_share(&f, &v, &mirrored), 1.0);
        assert_eq!(tangled_share(&neutral, &f, &nb, &mirrored), 0.0);
        // one corner vertex pushed across the opposite edge of its triangle folds that one
        // triangle against its neighbour
        let mut one = v.clone();
        one[0] = [1.5, 0.0, 0.0];
        assert_eq!(tangled_share(&neutral, &f, &nb, &one), 1.0 / f.len() as f64);
    }

    #[test]
    fn a_flipped_triangle_is_counted() {
        let (v, f) = grid(3);
        assert_eq!(flipped_share(&f, &v, &v), 0.0);
        // pushing the centre vertex far past its neighbours flips the triangles around it
        let mut moved = v.clone();
        moved[4] = [5.0, 5.0, 0.0];
        let share = flipped_share(&f, &v, &moved);
        assert!(share > 0.0 && share < 1.0, "{share}");
        // a mirror image flips every triangle
        let mirrored: Vec<[f32; 3]> = v.iter().map(|p| [-p[0], p[1], p[2]]).collect();
        assert_eq!(flipped_share(&f, &v, &mirrored), 1.0);
        // exactly one of eight triangles: move vertex 0 across the edge 1-4 of triangle [0,1,4]
        let mut one = v.clone();
        one[0] = [1.5, 0.0, 0.0];
        assert_eq!(flipped_share(&f, &v, &one), 1.0 / f.len() as f64);
    }
}
