//! User-like face meshes made from the ICT model, for the fit's tests and benchmark: an
//! identity's face cut to a region (its border trimmed by rings), re-triangulated (each edge
//! split in `k`), its vertices and triangles shuffled, and moved by a similarity transform.
//! Every vertex remembers where it lies on the original mesh.

use super::similarity::Similarity;
use crate::mesh::Mesh;
use crate::mesh::topology::{boundary_vertices, vertex_neighbors};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::collections::HashMap;

/// A made mesh and what it was made from.
#[derive(Debug, Clone)]
pub struct SyntheticFace {
    /// In the user's frame (after the similarity).
    pub mesh: Mesh,
    /// Original frame to user frame.
    pub truth: Similarity,
    /// Per user vertex: three original vertex ids and weights (its point on the original).
    pub origin: Vec<([u32; 3], [f32; 3])>,
}

/// How to make one.
#[derive(Debug, Clone, Copy)]
pub struct Recipe {
    /// Rings of vertices taken off the border (0: none).
    pub trim_rings: usize,
    /// Each edge split into this many (1: the original triangles).
    pub split: usize,
    /// Scale range (log-uniform), largest yaw in degrees, translation (user units, per axis).
    pub scale: (f64, f64),
    pub max_yaw_degrees: f64,
    pub translation: f64,
    pub seed: u64,
}

/// Make a mesh from `original` (an identity's face, in the model's frame).
pub fn make(original: &Mesh, recipe: &Recipe) -> SyntheticFace {
    let trimmed = trim(original, recipe.trim_rings);
    let (vertices, faces, origin) = subdivide(original, &trimmed, recipe.split.max(1));
    let mut rng = ChaCha8Rng::seed_from_u64(recipe.seed);
    let (lo, hi) = (recipe.scale.0.ln(), recipe.scale.1.ln());
    let scale = if hi > lo {
        rng.random_range(lo..hi).exp()
    } else {
        recipe.scale.0
    };
    let yaw = rng.random_range(-1.0..=1.0) * recipe.max_yaw_degrees.to_radians();
    let translation = std::array::from_fn(|_| rng.random_range(-1.0..=1.0) * recipe.translation);
    let truth = Similarity {
        scale,
        translation,
        ..Similarity::yaw(yaw)
    };
    let mut order: Vec<usize> = (0..vertices.len()).collect();
    order.shuffle(&mut rng);
    let mut new_id = vec![0u32; vertices.len()];
    for (new, &old) in order.iter().enumerate() {
        new_id[old] = new as u32;
    }
    let moved: Vec<[f32; 3]> = order
        .iter()
        .map(|&i| truth.apply(vertices[i]).map(|x| x as f32))
        .collect();
    let mut shuffled_faces: Vec<[u32; 3]> = faces
        .iter()
        .map(|f| {
            let r = rng.random_range(0..3);
            std::array::from_fn(|k| new_id[f[(k + r) % 3] as usize])
        })
        .collect();
    shuffled_faces.shuffle(&mut rng);
    SyntheticFace {
        mesh: Mesh::new(moved, shuffled_faces),
        truth,
        origin: order.iter().map(|&i| origin[i]).collect(),
    }
}

/// The faces of `mesh` left once `rings` rings of border vertices are taken off.
fn trim(mesh: &Mesh, rings: usize) -> Vec<[u32; 3]> {
    let n = mesh.vertices.len();
    let mut removed = vec![false; n];
    if rings > 0 {
        let neighbours = vertex_neighbors(n, &mesh.faces);
        let mut front: Vec<u32> = boundary_vertices(n, &mesh.faces)
            .iter()
            .enumerate()
            .filter(|(_, b)| **b)
            .map(|(i, _)| i as u32)
            .collect();
        for &v in &front {
            removed[v as usize] = true;
        }
        for _ in 1..rings {
            let mut next = Vec::new();
            for &v in &front {
                for &w in &neighbours[v as usize] {
                    if !removed[w as usize] {
                        removed[w as usize] = true;
                        next.push(w);
                    }
                }
            }
            front = next;
        }
    }
    mesh.faces
        .iter()
        .filter(|f| f.iter().all(|&v| !removed[v as usize]))
        .copied()
        .collect()
}

type Made = (Vec<[f64; 3]>, Vec<[u32; 3]>, Vec<([u32; 3], [f32; 3])>);

/// Split every edge of `faces` into `k` and each triangle into `k * k`; the points lie on the
/// original triangles (edge points shared between neighbours). Unused vertices are dropped.
fn subdivide(mesh: &Mesh, faces: &[[u32; 3]], k: usize) -> Made {
    let mut ids: HashMap<([u32; 3], [u32; 3]), u32> = HashMap::new();
    let mut vertices = Vec::new();
    let mut origin = Vec::new();
    let mut out = Vec::new();
    let mut point = |corners: [u32; 3], steps: [usize; 3]| -> u32 {
        // Canonical key: corners with a zero step dropped, sorted, so shared points meet.
        let mut pairs: Vec<(u32, u32)> = corners
            .iter()
            .zip(steps)
            .filter(|(_, s)| *s > 0)
            .map(|(&c, s)| (c, s as u32))
            .collect();
        pairs.sort_unstable();
        let mut key = ([u32::MAX; 3], [0u32; 3]);
        for (slot, (c, s)) in pairs.iter().enumerate() {
            key.0[slot] = *c;
            key.1[slot] = *s;
        }
        *ids.entry(key).or_insert_with(|| {
            let w = steps.map(|s| s as f64 / k as f64);
            let p = std::array::from_fn(|d| {
                (0..3)
                    .map(|c| w[c] * f64::from(mesh.vertices[corners[c] as usize][d]))
                    .sum()
            });
            vertices.push(p);
            origin.push((corners, w.map(|x| x as f32)));
            (vertices.len() - 1) as u32
        })
    };
    for f in faces {
        let grid = |i: usize, j: usize| -> [usize; 3] { [k - i - j, i, j] };
        for i in 0..k {
            for j in 0..k - i {
                let a = point(*f, grid(i, j));
                let b = point(*f, grid(i + 1, j));
                let c = point(*f, grid(i, j + 1));
                out.push([a, b, c]);
                if i + j + 1 < k {
                    let d = point(*f, grid(i + 1, j + 1));
                    out.push([b, d, c]);
                }
            }
        }
    }
    (vertices, out, origin)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn subdivision_shares_edge_points_and_keeps_them_on_the_original() {
        let grid = crate::mesh::test_surface(4, |x, y| [x as f32, y as f32, (x * y) as f32]);
        let recipe = Recipe {
            trim_rings: 1,
            split: 3,
            scale: (2.0, 2.0),
            max_yaw_degrees: 0.0,
            translation: 0.0,
            seed: 3,
        };
        let made = make(&grid, &recipe);
        // Trimming one ring of a 4 x 4 grid leaves its inner cell: 2 triangles, split 3 ways.
        assert_eq!(made.mesh.faces.len(), 18);
        assert_eq!(made.mesh.vertices.len(), 16);
        assert_eq!(
            crate::mesh::topology::boundary_vertices(16, &made.mesh.faces)
                .iter()
                .filter(|b| **b)
                .count(),
            12
        );
        for (v, (ids, w)) in made.mesh.vertices.iter().zip(&made.origin) {
            let p: [f32; 3] = std::array::from_fn(|d| {
                (0..3)
                    .map(|c| w[c] * grid.vertices[ids[c] as usize][d])
                    .sum::<f32>()
                    * 2.0
            });
            for d in 0..3 {
                assert!((p[d] - v[d]).abs() < 1e-5, "{p:?} vs {v:?}");
            }
        }
    }
}
