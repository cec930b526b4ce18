//! A bounding-volume hierarchy over a mesh's triangles for exact closest-point queries.
//!
//! Boxes are split at the median centroid along their longest axis down to a few triangles per
//! leaf; a query descends the nearer child first and skips every box farther than the best
//! triangle found so far. Unlike a uniform grid, its cost hardly grows with the distance of the
//! query to the surface or with the mesh's density, which is what the fit's far, early queries
//! on dense meshes need.

use super::Mesh;
use super::sampling::{SamplingError, closest_point_on_triangle};
use super::vec3::bounds;

/// Most triangles in a leaf.
const LEAF_SIZE: usize = 4;

/// A node: its box and either two children (`count == 0`: the first child follows the node,
/// the second is at `second`) or `count` triangles from `first` in leaf order.
#[derive(Debug, Clone, Copy)]
struct Node {
    lo: [f64; 3],
    hi: [f64; 3],
    first: u32,
    count: u32,
    second: u32,
}

/// The hierarchy; triangle ids are the mesh's.
#[derive(Debug, Clone)]
pub struct TriangleBvh {
    nodes: Vec<Node>,
    /// Triangles in leaf order, with their ids in the mesh.
    tris: Vec<[[f64; 3]; 3]>,
    ids: Vec<u32>,
}

impl TriangleBvh {
    pub fn new(mesh: &Mesh) -> Result<Self, SamplingError> {
        if mesh.faces.is_empty() {
            return Err(SamplingError::NoTriangles);
        }
        let tris: Vec<[[f64; 3]; 3]> = mesh
            .faces
            .iter()
            .map(|f| f.map(|i| mesh.vertices[i as usize].map(f64::from)))
            .collect();
        let centroids: Vec<[f64; 3]> = tris
            .iter()
            .map(|t| std::array::from_fn(|k| (t[0][k] + t[1][k] + t[2][k]) / 3.0))
            .collect();
        let mut order: Vec<u32> = (0..tris.len() as u32).collect();
        let mut nodes = Vec::with_capacity(2 * tris.len() / LEAF_SIZE + 1);
        build(&tris, &centroids, &mut order, 0, &mut nodes);
        Ok(Self {
            nodes,
            tris: order.iter().map(|&i| tris[i as usize]).collect(),
            ids: order,
        })
    }

    /// The nearest triangle to `p` and the barycentric weights of the closest point.
    pub fn nearest(&self, p: [f64; 3]) -> (usize, [f64; 3]) {
        match self.search(p, f64::INFINITY) {
            Some((_, t, b)) => (t, b),
            // Only non-finite queries find nothing.
            None => (self.ids[0] as usize, [1.0, 0.0, 0.0]),
        }
    }

    /// The nearest triangle within `radius` of `p` and its barycentric weights, or `None` when
    /// no triangle is that close.
    pub fn nearest_within(&self, p: [f64; 3], radius: f64) -> Option<(usize, [f64; 3])> {
        if radius < 0.0 {
            return None;
        }
        self.search(p, radius * radius).map(|(_, t, b)| (t, b))
    }

    /// Squared distance, mesh triangle id and barycentric weights of the closest point within
    /// `sqrt(max_d2)` (ties: the smaller triangle id).
    fn search(&self, p: [f64; 3], max_d2: f64) -> Option<(f64, usize, [f64; 3])> {
        let mut best: Option<(f64, usize, [f64; 3])> = None;
        let mut bound = max_d2;
        let mut stack: Vec<u32> = Vec::with_capacity(64);
        if box_distance2(p, &self.nodes[0]) <= bound {
            stack.push(0);
        }
        while let Some(at) = stack.pop() {
            let node = &self.nodes[at as usize];
            if box_distance2(p, node) > bound {
                continue;
            }
            if node.count > 0 {
                let range = node.first as usize..(node.first + node.count) as usize;
                for (t, &id) in self.tris[range.clone()].iter().zip(&self.ids[range]) {
                    let (d2, bary) = closest_point_on_triangle(p, *t);
                    let better = d2 <= bound
                        && match best {
                            None => true,
                            Some((bd, bt, _)) => d2 < bd || (d2 == bd && (id as usize) < bt),
                        };
                    if better {
                        best = Some((d2, id as usize, bary));
                        bound = d2;
                    }
                }
                continue;
            }
            let (a, b) = (at + 1, node.second);
            let (da, db) = (
                box_distance2(p, &self.nodes[a as usize]),
                box_distance2(p, &self.nodes[b as usize]),
            );
            // The nearer child is popped first.
            let (near, far, dn, df) = if da <= db {
                (a, b, da, db)
            } else {
                (b, a, db, da)
            };
            if df <= bound {
                stack.push(far);
            }
            if dn <= bound {
                stack.push(near);
            }
        }
        best
    }
}

/// Build the subtree of `order[offset..offset + order.len()]` (a slice of the full order) into
/// `nodes`, depth first; returns the subtree root's index.
fn build(
    tris: &[[[f64; 3]; 3]],
    centroids: &[[f64; 3]],
    order: &mut [u32],
    offset: usize,
    nodes: &mut Vec<Node>,
) -> u32 {
    let (lo, hi) = bounds(order.iter().flat_map(|&i| tris[i as usize]));
    let at = nodes.len() as u32;
    nodes.push(Node {
        lo,
        hi,
        first: offset as u32,
        count: order.len() as u32,
        second: 0,
    });
    if order.len() <= LEAF_SIZE {
        return at;
    }
    let (clo, chi) = bounds(order.iter().map(|&i| centroids[i as usize]));
    let axis = (0..3)
        .max_by(|&a, &b| (chi[a] - clo[a]).total_cmp(&(chi[b] - clo[b])))
        .unwrap_or(0);
    let mid = order.len() / 2;
    order.select_nth_unstable_by(mid, |&a, &b| {
        centroids[a as usize][axis].total_cmp(&centroids[b as usize][axis])
    });
    let (left, right) = order.split_at_mut(mid);
    build(tris, centroids, left, offset, nodes);
    let second = build(tris, centroids, right, offset + mid, nodes);
    let node = &mut nodes[at as usize];
    node.count = 0;
    node.second = second;
    at
}

/// Squared distance from `p` to a node's box (0 inside).
fn box_distance2(p: [f64; 3], node: &Node) -> f64 {
    (0..3)
        .map(|k| {
            let d = (node.lo[k] - p[k]).max(p[k] - node.hi[k]).max(0.0);
            d * d
        })
        .sum()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::sampling::TriangleGrid;

    fn brute_force(mesh: &Mesh, p: [f64; 3]) -> f64 {
        mesh.faces
            .iter()
            .map(|f| {
                closest_point_on_triangle(p, f.map(|i| mesh.vertices[i as usize].map(f64::from))).0
            })
            .fold(f64::INFINITY, f64::min)
    }

    /// A wavy grid: the hierarchy must agree with brute force (and the uniform grid) near and
    /// far from the surface.
    #[test]
    fn nearest_matches_brute_force_and_the_grid() {
        let mesh = crate::mesh::test_surface(14, |x, y| {
            let (fx, fy) = (x as f32 * 0.7, y as f32 * 0.5);
            [fx, fy, (fx * 0.9).sin() * (fy * 1.3).cos()]
        });
        let bvh = TriangleBvh::new(&mesh).unwrap();
        let grid = TriangleGrid::new(&mesh).unwrap();
        for k in 0..500 {
            let s = k as f64;
            let p = [
                (s * 0.37).sin() * 8.0 + 4.0,
                (s * 0.61).cos() * 6.0 + 3.0,
                (s * 0.13).sin() * 4.0,
            ];
            let (t, b) = bvh.nearest(p);
            let f = mesh.faces[t].map(|i| mesh.vertices[i as usize].map(f64::from));
            let d2 = closest_point_on_triangle(p, f).0;
            assert!((d2 - brute_force(&mesh, p)).abs() < 1e-12, "query {k}");
            assert!(b.iter().all(|&w| (-1e-12..=1.0 + 1e-12).contains(&w)));
            let (gt, _) = grid.nearest(p);
            let g = mesh.faces[gt].map(|i| mesh.vertices[i as usize].map(f64::from));
            assert!(
                (d2 - closest_point_on_triangle(p, g).0).abs() < 1e-12,
                "query {k}"
            );
            let r = d2.sqrt();
            assert_eq!(
                bvh.nearest_within(p, r * 1.001 + 1e-9).map(|x| x.0),
                Some(t)
            );
            assert!(bvh.nearest_within(p, r * 0.999 - 1e-9).is_none());
        }
    }

    #[test]
    fn a_mesh_without_triangles_is_refused() {
        let mesh = Mesh::new(vec![[0.0; 3]; 3], Vec::new());
        assert!(matches!(
            TriangleBvh::new(&mesh),
            Err(SamplingError::NoTriangles)
        ));
    }
}
