//! Triangle meshes: the in-memory type shared by I/O, topology, sampling and spirals.
//!
//! Files: `io` reads and writes by extension through `obj` and `ply`, which share `writing`
//! (mesh checks, number formatting); `decimate` (with its `refine` pass) and `sampling` share
//! the vector maths of `vec3`. The one pair of files that import each other is `decimate` and
//! its own child `decimate/refine` (the refinement pass works on the decimation's state).

pub mod bvh;
pub mod decimate;
pub mod io;
pub mod laplacian;
pub mod obj;
pub mod ply;
pub mod sampling;
pub mod spiral;
pub mod topology;
pub mod vec3;
pub mod writing;

pub use io::{MeshIoError, read_mesh, write_mesh};

/// An `n x n` grid of unit spacing in the z = 0 plane, two counter-clockwise triangles per
/// cell (split along the diagonal from `(i, j)` to `(i + 1, j + 1)`): the shared test mesh.
#[cfg(test)]
pub(crate) fn test_grid(n: usize) -> (Vec<[f32; 3]>, Vec<[u32; 3]>) {
    let v = (0..n * n)
        .map(|k| [(k % n) as f32, (k / n) as f32, 0.0])
        .collect();
    let id = |i: usize, j: usize| (j * n + i) as u32;
    let mut f = Vec::new();
    for j in 0..n.saturating_sub(1) {
        for i in 0..n - 1 {
            f.push([id(i, j), id(i + 1, j), id(i + 1, j + 1)]);
            f.push([id(i, j), id(i + 1, j + 1), id(i, j + 1)]);
        }
    }
    (v, f)
}

/// The `n x n` grid of [`test_grid`]'s faces with vertex `(x, y)` at `point(x, y)` (a bump, a
/// wave): the shared test surface.
#[cfg(test)]
pub(crate) fn test_surface(n: usize, point: impl Fn(usize, usize) -> [f32; 3]) -> Mesh {
    let (_, faces) = test_grid(n);
    let vertices = (0..n * n).map(|k| point(k % n, k / n)).collect();
    Mesh::new(vertices, faces)
}

/// A flat `x, y, z, x, y, z, ...` slice as triples (a trailing partial triple is dropped).
pub fn rows3<T: Copy>(flat: &[T]) -> Vec<[T; 3]> {
    flat.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect()
}

/// The points of `points` at `ids` (landmark positions of a mesh, say); ids must be in range.
pub fn gather_points(points: &[[f32; 3]], ids: &[u32]) -> Vec<[f32; 3]> {
    ids.iter().map(|&i| points[i as usize]).collect()
}

/// A triangle mesh: vertex positions and 0-based triangle vertex ids.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Mesh {
    pub vertices: Vec<[f32; 3]>,
    pub faces: Vec<[u32; 3]>,
}

impl Mesh {
    pub fn new(vertices: Vec<[f32; 3]>, faces: Vec<[u32; 3]>) -> Self {
        Self { vertices, faces }
    }

    pub fn vertex_count(&self) -> usize {
        self.vertices.len()
    }

    /// Length of the diagonal of the axis-aligned bounding box (0 for an empty mesh).
    pub fn bbox_diagonal(&self) -> f32 {
        if self.vertices.is_empty() {
            return 0.0;
        }
        let mut lo = [f32::INFINITY; 3];
        let mut hi = [f32::NEG_INFINITY; 3];
        for v in &self.vertices {
            for k in 0..3 {
                lo[k] = lo[k].min(v[k]);
                hi[k] = hi[k].max(v[k]);
            }
        }
        ((hi[0] - lo[0]).powi(2) + (hi[1] - lo[1]).powi(2) + (hi[2] - lo[2]).powi(2)).sqrt()
    }
}
