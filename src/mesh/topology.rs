//! Vertex adjacency and counter-clockwise one-rings derived from face orientation.
//!
//! A triangle `[a, b, c]` is counter-clockwise seen from its front side. Around
//! vertex `a` it contributes the *wedge* `b -> c`; chaining wedges (`c` starts the
//! next one) walks the one-ring counter-clockwise. An interior vertex's wedges
//! close into a cycle; a boundary vertex's wedges form an open fan that starts at
//! the neighbour across the boundary edge where no wedge ends.

use std::collections::BTreeMap;

/// The one-ring of one vertex, in counter-clockwise order.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct OneRing {
    /// Neighbour ids, counter-clockwise. For a closed ring the start is the
    /// smallest neighbour id; for an open fan it is the fan's first vertex.
    pub ring: Vec<u32>,
    /// Whether the ring closes (an interior, manifold vertex).
    pub closed: bool,
    /// Whether the neighbourhood was a single manifold fan or cycle.
    pub manifold: bool,
}

/// Sorted, de-duplicated neighbour ids of every vertex.
pub fn vertex_neighbors(vertex_count: usize, faces: &[[u32; 3]]) -> Vec<Vec<u32>> {
    let mut nbrs: Vec<Vec<u32>> = vec![Vec::new(); vertex_count];
    for f in faces {
        for k in 0..3 {
            let (a, b) = (f[k], f[(k + 1) % 3]);
            if a == b || a as usize >= vertex_count || b as usize >= vertex_count {
                continue;
            }
            nbrs[a as usize].push(b);
            nbrs[b as usize].push(a);
        }
    }
    for n in &mut nbrs {
        n.sort_unstable();
        n.dedup();
    }
    nbrs
}

/// Ids of faces incident to every vertex, ascending.
pub fn vertex_faces(vertex_count: usize, faces: &[[u32; 3]]) -> Vec<Vec<u32>> {
    let mut vf: Vec<Vec<u32>> = vec![Vec::new(); vertex_count];
    for (fi, f) in faces.iter().enumerate() {
        for &v in f {
            if let Some(list) = vf.get_mut(v as usize)
                && list.last() != Some(&(fi as u32))
            {
                list.push(fi as u32);
            }
        }
    }
    vf
}

/// Counter-clockwise one-rings of all vertices.
pub fn one_rings(vertex_count: usize, faces: &[[u32; 3]]) -> Vec<OneRing> {
    let vf = vertex_faces(vertex_count, faces);
    (0..vertex_count)
        .map(|v| one_ring_of(v as u32, vf[v].iter().map(|&f| faces[f as usize])))
        .collect()
}

/// Counter-clockwise one-ring of `v` from the faces incident to it.
pub fn one_ring_of(v: u32, incident: impl IntoIterator<Item = [u32; 3]>) -> OneRing {
    let wedges = wedges_around(v, incident);
    chain_wedges(&wedges)
}

/// The wedges `(from, to)` of every non-degenerate triangle at `v`, sorted.
fn wedges_around(v: u32, incident: impl IntoIterator<Item = [u32; 3]>) -> Vec<(u32, u32)> {
    let mut wedges = Vec::new();
    for f in incident {
        if f[0] == f[1] || f[1] == f[2] || f[0] == f[2] {
            continue;
        }
        if let Some(k) = f.iter().position(|&x| x == v) {
            wedges.push((f[(k + 1) % 3], f[(k + 2) % 3]));
        }
    }
    wedges.sort_unstable();
    wedges.dedup();
    wedges
}

/// Chains wedges into fans/cycles; several fans (a non-manifold vertex) are
/// concatenated in order of their first vertex.
fn chain_wedges(wedges: &[(u32, u32)]) -> OneRing {
    if wedges.is_empty() {
        return OneRing {
            ring: Vec::new(),
            closed: false,
            manifold: true,
        };
    }
    // from -> indices of wedges starting there; in-degree per vertex.
    let mut out: BTreeMap<u32, Vec<usize>> = BTreeMap::new();
    let mut indeg: BTreeMap<u32, usize> = BTreeMap::new();
    for (i, &(a, b)) in wedges.iter().enumerate() {
        out.entry(a).or_default().push(i);
        *indeg.entry(b).or_default() += 1;
        indeg.entry(a).or_default();
    }
    let branching = out.values().any(|o| o.len() > 1) || indeg.values().any(|&d| d > 1);
    let mut used = vec![false; wedges.len()];
    let mut pieces: Vec<(Vec<u32>, bool)> = Vec::new();
    // Open fans first: they start where no wedge ends.
    let starts: Vec<u32> = out
        .keys()
        .copied()
        .filter(|a| indeg.get(a).copied().unwrap_or(0) == 0)
        .collect();
    for s in starts {
        while let Some(piece) = walk(s, wedges, &out, &mut used, false) {
            pieces.push(piece);
        }
    }
    // Remaining wedges form cycles; start each at its smallest unused vertex.
    while let Some(i) = (0..wedges.len())
        .filter(|&i| !used[i])
        .min_by_key(|&i| wedges[i].0)
    {
        let s = wedges[i].0;
        match walk(s, wedges, &out, &mut used, true) {
            Some(piece) => pieces.push(piece),
            None => break,
        }
    }
    let manifold = !branching && pieces.len() == 1;
    let closed = manifold && pieces[0].1;
    pieces.sort_by_key(|(p, _)| p.first().copied());
    let mut ring: Vec<u32> = Vec::new();
    for (p, _) in pieces {
        for x in p {
            if !ring.contains(&x) {
                ring.push(x);
            }
        }
    }
    OneRing {
        ring,
        closed,
        manifold,
    }
}

/// Walks unused wedges from `start`; returns the visited vertices and whether
/// the walk returned to `start` (a cycle, whose last vertex is not repeated).
fn walk(
    start: u32,
    wedges: &[(u32, u32)],
    out: &BTreeMap<u32, Vec<usize>>,
    used: &mut [bool],
    cycle: bool,
) -> Option<(Vec<u32>, bool)> {
    let first = next_unused(start, out, used)?;
    let mut seq = vec![start];
    let mut cur = first;
    loop {
        used[cur] = true;
        let to = wedges[cur].1;
        if to == start && cycle {
            return Some((seq, true));
        }
        seq.push(to);
        match next_unused(to, out, used) {
            Some(n) => cur = n,
            None => return Some((seq, false)),
        }
    }
}

fn next_unused(from: u32, out: &BTreeMap<u32, Vec<usize>>, used: &[bool]) -> Option<usize> {
    out.get(&from)?.iter().copied().find(|&i| !used[i])
}

/// Undirected edges `(a, b)`, `a < b`, with the number of faces using each, sorted.
pub fn edge_face_counts(faces: &[[u32; 3]]) -> Vec<((u32, u32), usize)> {
    let mut edges: Vec<(u32, u32)> = faces
        .iter()
        .flat_map(|f| (0..3).map(move |k| (f[k].min(f[(k + 1) % 3]), f[k].max(f[(k + 1) % 3]))))
        .filter(|(a, b)| a != b)
        .collect();
    edges.sort_unstable();
    let mut counted: Vec<((u32, u32), usize)> = Vec::new();
    for e in edges {
        match counted.last_mut() {
            Some((last, n)) if *last == e => *n += 1,
            _ => counted.push((e, 1)),
        }
    }
    counted
}

/// Per vertex: whether it lies on a boundary edge (an edge used by one face).
pub fn boundary_vertices(vertex_count: usize, faces: &[[u32; 3]]) -> Vec<bool> {
    let mut on = vec![false; vertex_count];
    for ((a, b), n) in edge_face_counts(faces) {
        if n == 1 {
            for x in [a, b] {
                if let Some(slot) = on.get_mut(x as usize) {
                    *slot = true;
                }
            }
        }
    }
    on
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Hexagon fan: centre 0, rim 1..=6 counter-clockwise.
    fn hexagon() -> Vec<[u32; 3]> {
        (1..=6u32).map(|i| [0, i, i % 6 + 1]).collect()
    }

    /// `n x n` vertex grid in the xy-plane, faces counter-clockwise seen from +z.
    pub(crate) fn grid(n: u32) -> (Vec<[f32; 3]>, Vec<[u32; 3]>) {
        crate::mesh::test_grid(n as usize)
    }

    /// Signed angle-sum check: consecutive ring neighbours turn counter-clockwise
    /// (positive z cross product) around the centre.
    fn turns_ccw(vs: &[[f32; 3]], c: u32, ring: &[u32], closed: bool) -> bool {
        let p = |i: u32| vs[i as usize];
        let n = ring.len();
        let pairs = if closed { n } else { n - 1 };
        (0..pairs).all(|k| {
            let (a, b) = (p(ring[k]), p(ring[(k + 1) % n]));
            let o = p(c);
            let (ax, ay, bx, by) = (a[0] - o[0], a[1] - o[1], b[0] - o[0], b[1] - o[1]);
            ax * by - ay * bx > 0.0
        })
    }

    #[test]
    fn hexagon_centre_ring_is_ccw_cycle() {
        let rings = one_rings(7, &hexagon());
        assert_eq!(rings[0].ring, vec![1, 2, 3, 4, 5, 6]);
        assert!(rings[0].closed && rings[0].manifold);
        // Rim vertex 3: faces [0,2,3] and [0,3,4] give wedges 0->2 and 4->0; the
        // open fan starts at 4, across the boundary edge 3-4.
        assert_eq!(rings[3].ring, vec![4, 0, 2]);
        assert!(!rings[3].closed && rings[3].manifold);
    }

    #[test]
    fn reversed_faces_reverse_the_ring() {
        let rev: Vec<[u32; 3]> = hexagon().iter().map(|f| [f[0], f[2], f[1]]).collect();
        let rings = one_rings(7, &rev);
        assert_eq!(rings[0].ring, vec![1, 6, 5, 4, 3, 2]);
        assert_eq!(rings[3].ring, vec![2, 0, 4]);
    }

    #[test]
    fn grid_rings_follow_face_orientation() {
        let (v, f) = grid(4);
        let rings = one_rings(v.len(), &f);
        let boundary = boundary_vertices(v.len(), &f);
        // Interior vertex 5 (x=1,y=1): six neighbours, cycle from the smallest id.
        assert_eq!(rings[5].ring, vec![0, 1, 6, 10, 9, 4]);
        for (i, r) in rings.iter().enumerate() {
            assert!(r.manifold, "vertex {i}");
            assert_eq!(r.closed, !boundary[i], "vertex {i}");
            assert!(
                turns_ccw(&v, i as u32, &r.ring, r.closed),
                "vertex {i}: {:?}",
                r.ring
            );
        }
        // Corner 0 (faces [0,1,5],[0,5,4]): open fan 1 -> 5 -> 4.
        assert_eq!(rings[0].ring, vec![1, 5, 4]);
        // Bottom edge vertex 1: fan starts across the boundary edge 1-2.
        assert_eq!(rings[1].ring, vec![2, 6, 5, 0]);
    }

    #[test]
    fn neighbors_and_boundary_of_grid() {
        let (v, f) = grid(3);
        let n = vertex_neighbors(v.len(), &f);
        assert_eq!(n[4], vec![0, 1, 3, 5, 7, 8]);
        let b = boundary_vertices(v.len(), &f);
        assert_eq!(b.iter().filter(|&&x| x).count(), 8);
        assert!(!b[4]);
    }

    #[test]
    fn bowtie_vertex_is_not_manifold() {
        // Two triangles sharing only vertex 0.
        let f = vec![[0, 1, 2], [0, 3, 4]];
        let r = one_rings(5, &f);
        assert!(!r[0].manifold);
        assert_eq!(r[0].ring, vec![1, 2, 3, 4]);
    }
}
