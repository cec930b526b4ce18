//! Neural3DMM spiral sequences, with a reference vertex and dilation.
//!
//! A vertex's spiral starts at the vertex, continues at the one-ring neighbour
//! on a shortest path (Dijkstra over edge lengths) to the reference vertex (the
//! reference itself, and vertices that cannot reach it, start at their first
//! one-ring neighbour), runs around the one-ring counter-clockwise, and then
//! ring by ring outwards: ring `k+1` visits, for each vertex of ring `k` in
//! order, its not yet seen neighbours counter-clockwise, so it starts next to
//! where ring `k` began and closed, like Neural3DMM's `get_spirals`. With
//! dilation `d` a spiral of length `L * d` is built and elements `0, d, 2d, ...`
//! are kept. Missing elements are the dummy id `V` (a zero row).

use super::Mesh;
use super::topology::{OneRing, one_rings};
use std::cmp::Reverse;
use std::collections::BinaryHeap;

/// Spiral failures.
#[derive(Debug, thiserror::Error)]
pub enum SpiralError {
    #[error("reference vertex {reference} is out of range for {vertex_count} vertices")]
    ReferenceOutOfRange { reference: u32, vertex_count: usize },
    #[error(
        "spiral length and dilation must be at least 1 (got length {length}, dilation {dilation})"
    )]
    BadLength { length: usize, dilation: usize },
    #[error("face {face} references vertex {vertex} outside the mesh")]
    FaceOutOfRange { face: usize, vertex: u32 },
}

/// Spirals of every vertex, row-major `[V, length]`; padding is `V`.
pub fn spirals(
    mesh: &Mesh,
    reference: u32,
    length: usize,
    dilation: usize,
) -> Result<Vec<u32>, SpiralError> {
    let n = mesh.vertices.len();
    if reference as usize >= n {
        return Err(SpiralError::ReferenceOutOfRange {
            reference,
            vertex_count: n,
        });
    }
    if length == 0 || dilation == 0 {
        return Err(SpiralError::BadLength { length, dilation });
    }
    for (face, f) in mesh.faces.iter().enumerate() {
        if let Some(&vertex) = f.iter().find(|&&x| x as usize >= n) {
            return Err(SpiralError::FaceOutOfRange { face, vertex });
        }
    }
    let rings = one_rings(n, &mesh.faces);
    let toward = shortest_path_parents(&mesh.vertices, &rings, reference);
    let raw_len = length * dilation;
    let mut out = Vec::with_capacity(n * length);
    let mut seen = vec![false; n];
    for v in 0..n as u32 {
        let start = match toward[v as usize] {
            Some(p) if v != reference => Some(p),
            _ => rings[v as usize].ring.first().copied(),
        };
        let raw = raw_spiral(v, start, &rings, raw_len, &mut seen);
        out.extend((0..length).map(|k| raw.get(k * dilation).copied().unwrap_or(n as u32)));
    }
    Ok(out)
}

/// The undilated spiral of `v` (at most `max_len` ids); `seen` is scratch, all false on entry and exit.
fn raw_spiral(
    v: u32,
    start: Option<u32>,
    rings: &[OneRing],
    max_len: usize,
    seen: &mut [bool],
) -> Vec<u32> {
    let mut spiral = vec![v];
    seen[v as usize] = true;
    let first_ring = match start {
        Some(s) => rotate_to(&rings[v as usize].ring, s),
        None => Vec::new(),
    };
    for &x in &first_ring {
        seen[x as usize] = true;
    }
    spiral.extend_from_slice(&first_ring);
    let mut ring = first_ring;
    while spiral.len() < max_len && !ring.is_empty() {
        ring = next_ring(&ring, rings, seen);
        spiral.extend_from_slice(&ring);
    }
    for &x in &spiral {
        seen[x as usize] = false;
    }
    spiral.truncate(max_len);
    spiral
}

/// `ring` rotated cyclically so that it starts at `s` (unchanged if `s` is absent).
fn rotate_to(ring: &[u32], s: u32) -> Vec<u32> {
    match ring.iter().position(|&x| x == s) {
        Some(p) => ring[p..].iter().chain(&ring[..p]).copied().collect(),
        None => ring.to_vec(),
    }
}

/// The next ring: for each vertex of `ring` in order, its unseen neighbours in
/// counter-clockwise order, starting just after a seen neighbour.
fn next_ring(ring: &[u32], rings: &[OneRing], seen: &mut [bool]) -> Vec<u32> {
    let mut next = Vec::new();
    for &r in ring {
        let nb = &rings[r as usize].ring;
        let m = nb.len();
        let start = (0..m)
            .find(|&p| !seen[nb[p] as usize] && seen[nb[(p + m - 1) % m] as usize])
            .unwrap_or(0);
        for k in 0..m {
            let x = nb[(start + k) % m];
            if !seen[x as usize] {
                seen[x as usize] = true;
                next.push(x);
            }
        }
    }
    next
}

/// For each vertex, its predecessor on a shortest path from `reference`
/// (Dijkstra over Euclidean edge lengths; ties by vertex id). `None` for the
/// reference itself and unreachable vertices.
pub fn shortest_path_parents(
    vertices: &[[f32; 3]],
    rings: &[OneRing],
    reference: u32,
) -> Vec<Option<u32>> {
    let n = vertices.len();
    let mut dist = vec![f64::INFINITY; n];
    let mut parent: Vec<Option<u32>> = vec![None; n];
    let mut done = vec![false; n];
    let mut heap = BinaryHeap::new();
    dist[reference as usize] = 0.0;
    heap.push(Reverse((OrdF64(0.0), reference)));
    while let Some(Reverse((OrdF64(d), v))) = heap.pop() {
        if done[v as usize] {
            continue;
        }
        done[v as usize] = true;
        let pv = vertices[v as usize];
        let mut nbrs = rings[v as usize].ring.clone();
        nbrs.sort_unstable();
        for w in nbrs {
            let pw = vertices[w as usize];
            let len = (0..3)
                .map(|k| f64::from(pv[k] - pw[k]).powi(2))
                .sum::<f64>()
                .sqrt();
            let nd = d + len;
            if nd < dist[w as usize] {
                dist[w as usize] = nd;
                parent[w as usize] = Some(v);
                heap.push(Reverse((OrdF64(nd), w)));
            }
        }
    }
    parent
}

/// An `f64` with a total order, for the Dijkstra heap.
#[derive(Debug, Clone, Copy, PartialEq)]
struct OrdF64(f64);
impl Eq for OrdF64 {}
impl PartialOrd for OrdF64 {
    fn partial_cmp(&self, o: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(o))
    }
}
impl Ord for OrdF64 {
    fn cmp(&self, o: &Self) -> std::cmp::Ordering {
        self.0.total_cmp(&o.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `n x n` grid in the xy-plane, faces counter-clockwise from +z.
    fn grid(n: u32) -> Mesh {
        crate::mesh::test_surface(n as usize, |x, y| [x as f32, y as f32, 0.0])
    }

    #[test]
    fn centre_spiral_of_grid_runs_ring_by_ring_ccw() {
        // 7x7 grid, centre 24 (x=3,y=3), reference 0 (corner): the path toward 0
        // leaves 24 through its diagonal neighbour 16.
        let m = grid(7);
        let s = spirals(&m, 0, 19, 1).unwrap();
        let row = &s[24 * 19..25 * 19];
        assert_eq!(row[0], 24);
        // One-ring of 24 (neighbours (x-1,y-1), (x,y-1), (x+1,y), (x+1,y+1),
        // (x,y+1), (x-1,y)) counter-clockwise from 16.
        assert_eq!(&row[1..7], &[16, 17, 25, 32, 31, 23]);
        // Second ring: starts at 15, outside the edge 23-16 where ring one
        // closed, then counter-clockwise around the centre.
        assert_eq!(&row[7..19], &[15, 8, 9, 10, 18, 26, 33, 40, 39, 38, 30, 22]);
    }

    #[test]
    fn dilation_keeps_every_dth_element() {
        let m = grid(7);
        let full = spirals(&m, 0, 19, 1).unwrap();
        let dil = spirals(&m, 0, 9, 2).unwrap();
        let (f, d) = (&full[24 * 19..25 * 19], &dil[24 * 9..25 * 9]);
        for k in 0..9 {
            assert_eq!(d[k], f[2 * k]);
        }
    }

    #[test]
    fn reference_starts_at_first_ring_neighbour_and_short_spirals_pad() {
        let m = grid(3);
        let s = spirals(&m, 4, 12, 1).unwrap();
        let row = &s[4 * 12..5 * 12];
        assert_eq!(row[0], 4);
        assert_eq!(row[1], 0); // 4's ring in id order starts at 0
        assert_eq!(&row[9..], &[9, 9, 9]); // 9 vertices, padded with the dummy id 9
        // Corner 8: shortest path to 4 is the diagonal edge.
        assert_eq!(s[8 * 12 + 1], 4);
        for (v, row) in s.chunks(12).enumerate() {
            assert_eq!(row[0] as usize, v);
            let real: Vec<u32> = row.iter().copied().filter(|&x| x < 9).collect();
            let mut u = real.clone();
            u.sort_unstable();
            u.dedup();
            assert_eq!(u.len(), real.len(), "duplicates in {row:?}");
            assert_eq!(real.len(), 9, "all vertices reached from {v}");
        }
    }

    #[test]
    fn bad_arguments_are_refused() {
        let m = grid(3);
        assert!(matches!(
            spirals(&m, 9, 5, 1),
            Err(SpiralError::ReferenceOutOfRange { .. })
        ));
        assert!(matches!(
            spirals(&m, 0, 0, 1),
            Err(SpiralError::BadLength { .. })
        ));
    }
}
