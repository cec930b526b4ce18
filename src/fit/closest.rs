//! Closest points on the user's surface (a bounding-volume hierarchy of the user's triangles) and the
//! pairs a fit step uses: template points matched to the user surface, rejected by distance, by
//! normal angle and when the closest point lies on the user mesh's border.

use super::similarity::Similarity;
use crate::mesh::Mesh;
use crate::mesh::bvh::TriangleBvh;
use crate::mesh::sampling::SamplingError;
use crate::mesh::vec3::{cross, dot, norm, scale, sub};
use rayon::prelude::*;

/// Barycentric weights below this put a closest point on the opposite edge.
const ON_EDGE: f64 = 1e-6;

/// The user mesh in its own frame, indexed for closest-point queries.
pub struct Surface {
    index: TriangleBvh,
    vertices: Vec<[f64; 3]>,
    faces: Vec<[u32; 3]>,
    /// Unit normal per triangle (zero for a degenerate one).
    normals: Vec<[f64; 3]>,
    /// Per triangle, whether the edge opposite corner k is a border edge.
    border_edges: Vec<[bool; 3]>,
}

/// The closest point of the surface to a query point.
#[derive(Debug, Clone, Copy)]
pub struct Closest {
    pub triangle: usize,
    pub barycentric: [f64; 3],
    pub point: [f64; 3],
    pub normal: [f64; 3],
    /// The point lies on an edge of the mesh's border.
    pub on_border: bool,
}

impl Surface {
    pub fn new(mesh: &Mesh) -> Result<Self, SamplingError> {
        let index = TriangleBvh::new(mesh)?;
        let vertices: Vec<[f64; 3]> = mesh.vertices.iter().map(|v| v.map(f64::from)).collect();
        let normals = mesh
            .faces
            .iter()
            .map(|f| {
                let [a, b, c] = f.map(|i| vertices[i as usize]);
                let n = cross(sub(b, a), sub(c, a));
                let l = norm(n);
                if l > 0.0 { scale(n, 1.0 / l) } else { [0.0; 3] }
            })
            .collect();
        Ok(Self {
            index,
            border_edges: border_edges(&mesh.faces),
            vertices,
            faces: mesh.faces.clone(),
            normals,
        })
    }

    /// The closest point within `radius` (user units), if any.
    pub fn closest(&self, p: [f64; 3], radius: f64) -> Option<Closest> {
        let (triangle, b) = self.index.nearest_within(p, radius)?;
        let f = self.faces[triangle].map(|i| self.vertices[i as usize]);
        let point = std::array::from_fn(|k| b[0] * f[0][k] + b[1] * f[1][k] + b[2] * f[2][k]);
        let edges = self.border_edges[triangle];
        let on_border = (0..3).any(|k| b[k] <= ON_EDGE && edges[k]);
        Some(Closest {
            triangle,
            barycentric: b,
            point,
            normal: self.normals[triangle],
            on_border,
        })
    }
}

/// Per face, whether the edge opposite each corner belongs to that face alone.
fn border_edges(faces: &[[u32; 3]]) -> Vec<[bool; 3]> {
    let mut count = std::collections::HashMap::<(u32, u32), u32>::with_capacity(faces.len() * 2);
    let key = |a: u32, b: u32| (a.min(b), a.max(b));
    for f in faces {
        for k in 0..3 {
            *count
                .entry(key(f[(k + 1) % 3], f[(k + 2) % 3]))
                .or_default() += 1;
        }
    }
    faces
        .iter()
        .map(|f| std::array::from_fn(|k| count[&key(f[(k + 1) % 3], f[(k + 2) % 3])] == 1))
        .collect()
}

/// What a pair must meet to be kept.
#[derive(Debug, Clone, Copy)]
pub struct Rejection {
    /// Largest distance, in model units.
    pub max_distance: f64,
    /// Smallest cosine between the template normal and the surface normal.
    pub min_cos: f64,
}

/// A template point's match on the user surface, in the model frame.
#[derive(Debug, Clone, Copy)]
pub struct Pair {
    pub target: [f64; 3],
    /// The user surface's unit normal there, in the model frame, in the template's winding.
    pub normal: [f64; 3],
    /// Distance in model units (kept or not).
    pub distance: f64,
    pub kept: bool,
}

/// Match each template point (model frame, with its unit normal) to the user surface seen
/// through `to_user`. The user mesh's winding may be either way: the orientation that most
/// pairs within reach agree with is taken as the mesh's.
pub fn match_points(
    surface: &Surface,
    to_user: &Similarity,
    points: &[[f64; 3]],
    normals: &[[f64; 3]],
    rejection: Rejection,
) -> Vec<Pair> {
    let found: Vec<(Pair, f64)> = points
        .par_iter()
        .zip(normals.par_iter())
        .map(|(p, n)| {
            let radius = rejection.max_distance * to_user.scale;
            let Some(c) = surface.closest(to_user.apply(*p), radius) else {
                let pair = Pair {
                    target: *p,
                    normal: *n,
                    distance: f64::INFINITY,
                    kept: false,
                };
                return (pair, 0.0);
            };
            let target = to_user.invert(c.point);
            let distance = norm(sub(target, *p));
            let normal = to_user.invert_direction(c.normal);
            let cos = dot(normal, *n);
            let pair = Pair {
                target,
                normal,
                distance,
                kept: !c.on_border && distance <= rejection.max_distance,
            };
            (pair, cos)
        })
        .collect();
    let agree: f64 = found
        .iter()
        .filter(|(p, _)| p.kept)
        .map(|(_, cos)| cos.signum())
        .sum();
    let flip = if agree < 0.0 { -1.0 } else { 1.0 };
    found
        .into_iter()
        .map(|(mut pair, cos)| {
            pair.kept &= flip * cos >= rejection.min_cos;
            pair.normal = scale(pair.normal, flip);
            pair
        })
        .collect()
}

/// Unit vertex normals of a mesh (area-weighted face normals).
pub fn vertex_normals(vertices: &[[f64; 3]], faces: &[[u32; 3]]) -> Vec<[f64; 3]> {
    let mut out = vec![[0.0; 3]; vertices.len()];
    for f in faces {
        let [a, b, c] = f.map(|i| vertices[i as usize]);
        let n = cross(sub(b, a), sub(c, a));
        for &i in f {
            for k in 0..3 {
                out[i as usize][k] += n[k];
            }
        }
    }
    for n in &mut out {
        let l = norm(*n);
        if l > 0.0 {
            *n = scale(*n, 1.0 / l);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pairs_on_the_border_or_too_far_or_facing_away_are_rejected() {
        let grid = crate::mesh::test_surface(5, |x, y| [x as f32, y as f32, 0.0]);
        let surface = Surface::new(&grid).unwrap();
        let up = [0.0, 0.0, 1.0];
        let rejection = Rejection {
            max_distance: 0.5,
            min_cos: 0.5,
        };
        let points = [
            [2.0, 2.0, 0.2],
            [2.0, 2.0, 0.9],
            [-1.0, 2.0, 0.1],
            [1.5, 1.5, 0.1],
        ];
        let normals = [up, up, up, [1.0, 0.0, 0.0]];
        let pairs = match_points(
            &surface,
            &Similarity::identity(),
            &points,
            &normals,
            rejection,
        );
        let kept: Vec<bool> = pairs.iter().map(|p| p.kept).collect();
        assert_eq!(kept, vec![true, false, false, false]);
        assert!((pairs[0].distance - 0.2).abs() < 1e-6);
        assert!((pairs[0].target[2]).abs() < 1e-9);
    }
}
