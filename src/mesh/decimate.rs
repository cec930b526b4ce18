//! Quadric-error (Garland-Heckbert) decimation by half-edge collapses, CoMA style.
//!
//! Every collapse `v -> u` removes `v` and leaves `u` where it is, so the
//! coarse mesh's vertices are a subset of the fine mesh's (the down-sampling is
//! a plain selection). The cost of `v -> u` is `u`'s position measured by the
//! summed quadric `Q_u + Q_v`; both directions of every edge are candidates in
//! one priority queue (cost, then ids: deterministic). A collapse is refused
//! when it breaks the link condition, pinches or moves the boundary, flips a
//! neighbouring triangle or makes one degenerate. Boundary edges add
//! perpendicular constraint planes to their end points' quadrics. After each
//! level a few passes of vertex swaps and edge flips (`refine`) move the
//! coarse surface closer to the finer level's vertices.

use super::Mesh;
use super::topology::edge_face_counts;
use super::vec3::{cross, dot, norm, scale, sub};
use std::cmp::Ordering;
use std::collections::BinaryHeap;

mod refine;

/// Decimation failures.
#[derive(Debug, thiserror::Error)]
pub enum DecimateError {
    #[error("face {face} references vertex {vertex}, but the mesh has {vertex_count} vertices")]
    FaceOutOfRange {
        face: usize,
        vertex: u32,
        vertex_count: usize,
    },
    #[error("vertex {vertex} has a non-finite coordinate")]
    NonFinite { vertex: usize },
    #[error("decimation stalled at {reached} vertices (target {target}): no valid collapse left")]
    Stalled { reached: usize, target: usize },
    #[error("target vertex count {target} must be in 1..={vertex_count}")]
    BadTarget { target: usize, vertex_count: usize },
}

/// Below this shape quality a triangle counts as degenerate and is never created.
pub const DEGENERATE_QUALITY: f64 = 1e-3;

/// Tunables of the collapse test.
#[derive(Debug, Clone, Copy)]
pub struct DecimateOptions {
    /// Weight of a boundary constraint plane, times the boundary edge's squared length.
    pub boundary_weight: f64,
    /// A collapse is refused if a moved triangle's unit normal turns so that
    /// its dot product with the old one falls below this (0 refuses flips only).
    pub min_normal_dot: f64,
    /// A collapse is refused if a moved triangle's unit normal makes a dot
    /// product below this with the normal of the input face it descends from.
    pub min_reference_dot: f64,
    /// A collapse is refused if a moved triangle's shape quality
    /// (4 sqrt(3) area / sum of squared edges; 1 = equilateral) falls below this.
    pub min_quality: f64,
    /// Passes of vertex swaps and edge flips after each level (0: none); they
    /// lower the distance of the finer level's vertices to the coarse surface.
    pub refine_passes: usize,
}

impl Default for DecimateOptions {
    fn default() -> Self {
        Self {
            boundary_weight: 100.0,
            min_normal_dot: 0.2,
            min_reference_dot: 0.1,
            min_quality: 0.05,
            refine_passes: 8,
        }
    }
}

/// Result of one decimation step: the coarse mesh and its vertices' ids in the finer mesh.
#[derive(Debug, Clone, PartialEq)]
pub struct Decimation {
    /// Ids (in the next finer mesh) of the kept vertices, ascending; coarse
    /// vertex `j` is finer vertex `kept[j]`.
    pub kept: Vec<u32>,
    /// The coarse mesh: `kept` positions, faces re-indexed into `kept` order.
    pub mesh: Mesh,
    /// For every coarse face, the index of the input mesh's face whose slot it
    /// holds (collapses and swaps move a face's corners, flips turn its edge);
    /// its normal stays within `min_reference_dot` of that face's normal.
    pub face_origin: Vec<u32>,
}

/// The vertex count of one 4x reduction step: `ceil(v / 4)`.
pub fn quarter(v: usize) -> usize {
    v.div_ceil(4)
}

/// Decimate `mesh` to exactly `target` vertices.
pub fn decimate(
    mesh: &Mesh,
    target: usize,
    opts: &DecimateOptions,
) -> Result<Decimation, DecimateError> {
    let mut levels = decimate_levels(mesh, &[target], opts)?;
    levels.pop().ok_or(DecimateError::BadTarget {
        target,
        vertex_count: mesh.vertices.len(),
    })
}

/// Decimate `mesh` in one continuous run, taking a snapshot at each of the
/// (strictly decreasing) `targets`. Quadrics accumulate over the whole run, so
/// every level's collapse costs are measured against the input surface, and
/// every face's normal is checked against its input face's normal. Snapshot
/// `k`'s `kept` ids index snapshot `k - 1`'s vertices (the input mesh's for `k = 0`).
pub fn decimate_levels(
    mesh: &Mesh,
    targets: &[usize],
    opts: &DecimateOptions,
) -> Result<Vec<Decimation>, DecimateError> {
    validate(mesh)?;
    let n = mesh.vertices.len();
    let mut previous = n;
    for &target in targets {
        if target == 0 || target > previous {
            return Err(DecimateError::BadTarget {
                target,
                vertex_count: previous,
            });
        }
        previous = target;
    }
    let mut state = State::new(mesh, opts);
    state.seed_queue();
    let mut out = Vec::with_capacity(targets.len());
    let mut finer = refine::FinerLevel {
        ids: (0..n as u32).collect(),
        faces: state.faces.clone(),
    };
    for &target in targets {
        state.run(target)?;
        state.refine(&finer);
        let (snapshot, ids) = state.snapshot(&finer.ids);
        out.push(snapshot);
        finer = refine::FinerLevel {
            ids,
            faces: state.live_faces(),
        };
    }
    Ok(out)
}

fn validate(mesh: &Mesh) -> Result<(), DecimateError> {
    let n = mesh.vertices.len();
    for (face, f) in mesh.faces.iter().enumerate() {
        if let Some(&vertex) = f.iter().find(|&&x| x as usize >= n) {
            return Err(DecimateError::FaceOutOfRange {
                face,
                vertex,
                vertex_count: n,
            });
        }
    }
    if let Some(vertex) = mesh
        .vertices
        .iter()
        .position(|p| !p.iter().all(|x| x.is_finite()))
    {
        return Err(DecimateError::NonFinite { vertex });
    }
    Ok(())
}

/// A symmetric 4x4 quadric `[A b; b^T c]`, stored as its upper triangle.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Quadric([f64; 10]);

impl Quadric {
    /// `w * (n.x + d)^2` for the plane `n.x + d = 0` (`n` unit).
    pub fn plane(n: [f64; 3], d: f64, w: f64) -> Self {
        let [a, b, c] = n;
        Quadric([
            w * a * a,
            w * a * b,
            w * a * c,
            w * a * d,
            w * b * b,
            w * b * c,
            w * b * d,
            w * c * c,
            w * c * d,
            w * d * d,
        ])
    }

    pub fn add(&mut self, o: &Quadric) {
        for (a, b) in self.0.iter_mut().zip(o.0.iter()) {
            *a += b;
        }
    }

    pub fn sum(&self, o: &Quadric) -> Quadric {
        let mut q = *self;
        q.add(o);
        q
    }

    /// The quadric error of position `p`.
    pub fn eval(&self, p: [f64; 3]) -> f64 {
        let q = &self.0;
        let [x, y, z] = p;
        q[0] * x * x
            + 2.0 * q[1] * x * y
            + 2.0 * q[2] * x * z
            + 2.0 * q[3] * x
            + q[4] * y * y
            + 2.0 * q[5] * y * z
            + 2.0 * q[6] * y
            + q[7] * z * z
            + 2.0 * q[8] * z
            + q[9]
    }
}

/// One candidate collapse `remove -> keep` in the queue.
#[derive(Debug, Clone, Copy)]
struct Candidate {
    cost: f64,
    remove: u32,
    keep: u32,
    ver_remove: u32,
    ver_keep: u32,
}

impl PartialEq for Candidate {
    fn eq(&self, o: &Self) -> bool {
        self.cmp(o) == Ordering::Equal
    }
}
impl Eq for Candidate {}
impl PartialOrd for Candidate {
    fn partial_cmp(&self, o: &Self) -> Option<Ordering> {
        Some(self.cmp(o))
    }
}
impl Ord for Candidate {
    /// Reversed: the max-heap pops the cheapest collapse, ties by the smaller ids.
    fn cmp(&self, o: &Self) -> Ordering {
        o.cost
            .total_cmp(&self.cost)
            .then(o.remove.cmp(&self.remove))
            .then(o.keep.cmp(&self.keep))
            .then(o.ver_remove.cmp(&self.ver_remove))
            .then(o.ver_keep.cmp(&self.ver_keep))
    }
}

struct State {
    pos: Vec<[f64; 3]>,
    quad: Vec<Quadric>,
    faces: Vec<[u32; 3]>,
    face_alive: Vec<bool>,
    vfaces: Vec<Vec<u32>>,
    alive: Vec<bool>,
    version: Vec<u32>,
    alive_count: usize,
    heap: BinaryHeap<Candidate>,
    opts: DecimateOptions,
    /// Unit normal of every input face, for the orientation check.
    reference_normal: Vec<[f64; 3]>,
    /// Index of every face in the input mesh (degenerate input faces are skipped).
    input_face: Vec<u32>,
}

impl State {
    fn new(mesh: &Mesh, opts: &DecimateOptions) -> Self {
        let n = mesh.vertices.len();
        let pos: Vec<[f64; 3]> = mesh.vertices.iter().map(|p| p.map(f64::from)).collect();
        let mut faces = Vec::with_capacity(mesh.faces.len());
        let mut input_face = Vec::with_capacity(mesh.faces.len());
        let mut vfaces: Vec<Vec<u32>> = vec![Vec::new(); n];
        for (fi, f) in mesh.faces.iter().enumerate() {
            if f[0] == f[1] || f[1] == f[2] || f[0] == f[2] {
                continue;
            }
            let id = faces.len() as u32;
            faces.push(*f);
            input_face.push(fi as u32);
            for &v in f {
                vfaces[v as usize].push(id);
            }
        }
        let reference_normal = faces
            .iter()
            .map(|f| {
                let nrm = tri_normal(f.map(|i| pos[i as usize]));
                let l = norm(nrm);
                if l > 0.0 { scale(nrm, 1.0 / l) } else { nrm }
            })
            .collect();
        let mut s = State {
            reference_normal,
            input_face,
            quad: vec![Quadric::default(); n],
            face_alive: vec![true; faces.len()],
            faces,
            vfaces,
            alive: vec![true; n],
            version: vec![0; n],
            alive_count: n,
            heap: BinaryHeap::new(),
            opts: *opts,
            pos,
        };
        s.init_quadrics();
        s
    }

    fn init_quadrics(&mut self) {
        for f in &self.faces {
            let [a, b, c] = f.map(|i| self.pos[i as usize]);
            let n = cross(sub(b, a), sub(c, a));
            let len = norm(n);
            if len <= 0.0 {
                continue;
            }
            let unit = scale(n, 1.0 / len);
            let q = Quadric::plane(unit, -dot(unit, a), 0.5 * len);
            for &v in f {
                self.quad[v as usize].add(&q);
            }
        }
        for ((a, b), count) in edge_face_counts(&self.faces) {
            if count != 1 {
                continue;
            }
            self.add_boundary_constraint(a, b);
        }
    }

    /// The constraint plane through boundary edge `a-b`, perpendicular to its face.
    fn add_boundary_constraint(&mut self, a: u32, b: u32) {
        let Some(&fi) = self.vfaces[a as usize]
            .iter()
            .find(|&&f| self.faces[f as usize].contains(&b))
        else {
            return;
        };
        let [p, q, r] = self.faces[fi as usize].map(|i| self.pos[i as usize]);
        let fnormal = cross(sub(q, p), sub(r, p));
        let pa = self.pos[a as usize];
        let e = sub(self.pos[b as usize], pa);
        let m = cross(e, fnormal);
        let len = norm(m);
        if len <= 0.0 {
            return;
        }
        let unit = scale(m, 1.0 / len);
        let w = self.opts.boundary_weight * dot(e, e);
        let c = Quadric::plane(unit, -dot(unit, pa), w);
        self.quad[a as usize].add(&c);
        self.quad[b as usize].add(&c);
    }

    fn push_edge_candidates(&mut self, a: u32, b: u32) {
        let q = self.quad[a as usize].sum(&self.quad[b as usize]);
        for (remove, keep) in [(a, b), (b, a)] {
            self.heap.push(Candidate {
                cost: q.eval(self.pos[keep as usize]),
                remove,
                keep,
                ver_remove: self.version[remove as usize],
                ver_keep: self.version[keep as usize],
            });
        }
    }

    fn seed_queue(&mut self) {
        for ((a, b), _) in edge_face_counts(&self.faces) {
            self.push_edge_candidates(a, b);
        }
    }

    fn run(&mut self, target: usize) -> Result<(), DecimateError> {
        while self.alive_count > target {
            let Some(c) = self.heap.pop() else {
                return Err(DecimateError::Stalled {
                    reached: self.alive_count,
                    target,
                });
            };
            if !self.is_current(&c) || !self.can_collapse(c.remove, c.keep) {
                continue;
            }
            self.collapse(c.remove, c.keep);
        }
        Ok(())
    }

    fn is_current(&self, c: &Candidate) -> bool {
        let (r, k) = (c.remove as usize, c.keep as usize);
        self.alive[r]
            && self.alive[k]
            && self.version[r] == c.ver_remove
            && self.version[k] == c.ver_keep
    }

    /// Sorted ids of the live neighbours of `v`.
    fn neighbors(&self, v: u32) -> Vec<u32> {
        let mut n: Vec<u32> = self.vfaces[v as usize]
            .iter()
            .flat_map(|&f| self.faces[f as usize])
            .filter(|&x| x != v)
            .collect();
        n.sort_unstable();
        n.dedup();
        n
    }

    /// Whether `v` has an edge used by only one live face.
    fn is_boundary(&self, v: u32) -> bool {
        let mut others: Vec<u32> = self.vfaces[v as usize]
            .iter()
            .flat_map(|&f| self.faces[f as usize])
            .filter(|&x| x != v)
            .collect();
        others.sort_unstable();
        // Each neighbour appears once per face it shares with v; once means a boundary edge.
        let mut i = 0;
        while i < others.len() {
            let mut j = i;
            while j < others.len() && others[j] == others[i] {
                j += 1;
            }
            if j - i == 1 {
                return true;
            }
            i = j;
        }
        false
    }

    fn can_collapse(&self, v: u32, u: u32) -> bool {
        let shared: Vec<u32> = self.vfaces[v as usize]
            .iter()
            .copied()
            .filter(|&f| self.faces[f as usize].contains(&u))
            .collect();
        if shared.is_empty() || shared.len() > 2 {
            return false;
        }
        let (bv, bu) = (self.is_boundary(v), self.is_boundary(u));
        if bv && !bu {
            return false; // a boundary vertex may only slide along the boundary
        }
        if shared.len() == 2 && bv && bu {
            return false; // an interior edge between two boundary vertices: pinch
        }
        if !self.link_condition(v, u, &shared) || !self.keeps_every_vertex_in_a_face(v, u, &shared)
        {
            return false;
        }
        self.moved_faces_ok(v, u)
    }

    /// The common neighbours of `u` and `v` must be exactly the opposite
    /// vertices of the triangles on edge `uv`.
    fn link_condition(&self, v: u32, u: u32, shared: &[u32]) -> bool {
        let mut opposite: Vec<u32> = shared
            .iter()
            .flat_map(|&f| self.faces[f as usize])
            .filter(|&x| x != u && x != v)
            .collect();
        opposite.sort_unstable();
        opposite.dedup();
        let nu = self.neighbors(u);
        let common: Vec<u32> = self
            .neighbors(v)
            .into_iter()
            .filter(|x| nu.binary_search(x).is_ok())
            .collect();
        common == opposite && opposite.len() == shared.len()
    }

    /// `u` and the opposite vertices must keep at least one triangle each
    /// (refuses collapsing an isolated triangle into a dangling edge).
    fn keeps_every_vertex_in_a_face(&self, v: u32, u: u32, shared: &[u32]) -> bool {
        let faces_u =
            self.vfaces[u as usize].len() + self.vfaces[v as usize].len() - 2 * shared.len();
        if faces_u == 0 {
            return false;
        }
        shared.iter().all(|&f| {
            self.faces[f as usize]
                .iter()
                .filter(|&&o| o != u && o != v)
                .all(|&o| {
                    let lost = shared
                        .iter()
                        .filter(|&&g| self.faces[g as usize].contains(&o))
                        .count();
                    self.vfaces[o as usize].len() > lost
                })
        })
    }

    /// Triangles of `v` that survive must keep their orientation and shape.
    fn moved_faces_ok(&self, v: u32, u: u32) -> bool {
        let pu = self.pos[u as usize];
        self.vfaces[v as usize].iter().all(|&fi| {
            let f = self.faces[fi as usize];
            if f.contains(&u) {
                return true;
            }
            let old = f.map(|i| self.pos[i as usize]);
            let new = f.map(|i| if i == v { pu } else { self.pos[i as usize] });
            self.face_change_ok(fi, old, new)
        })
    }

    /// Whether face `fi` may change from triangle `old` to `new`: not
    /// degenerate, not turned too far from `old` or from its input face, and
    /// not badly shaped (unless it already was).
    fn face_change_ok(&self, fi: u32, old: [[f64; 3]; 3], new: [[f64; 3]; 3]) -> bool {
        let n0 = tri_normal(old);
        let n1 = tri_normal(new);
        let (l0, l1) = (norm(n0), norm(n1));
        let q_new = quality(new);
        if l1 == 0.0 || q_new < DEGENERATE_QUALITY {
            return false;
        }
        if l0 > 0.0 && dot(n0, n1) < self.opts.min_normal_dot * l0 * l1 {
            return false;
        }
        if dot(self.reference_normal[fi as usize], n1) < self.opts.min_reference_dot * l1 {
            return false;
        }
        !(q_new < self.opts.min_quality && q_new < quality(old))
    }

    /// Re-queue the collapses around `vs` after their neighbourhood changed.
    fn refresh_around(&mut self, vs: &[u32]) {
        let mut affected: Vec<u32> = vs.to_vec();
        for &v in vs {
            affected.extend(self.neighbors(v));
        }
        affected.sort_unstable();
        affected.dedup();
        for &w in &affected {
            self.version[w as usize] += 1;
        }
        for &w in &affected {
            for x in self.neighbors(w) {
                self.push_edge_candidates(w, x);
            }
        }
    }

    fn collapse(&mut self, v: u32, u: u32) {
        let vf = std::mem::take(&mut self.vfaces[v as usize]);
        for fi in vf {
            let f = self.faces[fi as usize];
            if f.contains(&u) {
                self.face_alive[fi as usize] = false;
                for x in f.into_iter().filter(|&x| x != v) {
                    self.vfaces[x as usize].retain(|&g| g != fi);
                }
            } else {
                self.faces[fi as usize] = f.map(|x| if x == v { u } else { x });
                let list = &mut self.vfaces[u as usize];
                if let Err(at) = list.binary_search(&fi) {
                    list.insert(at, fi);
                }
            }
        }
        let qv = self.quad[v as usize];
        self.quad[u as usize].add(&qv);
        self.alive[v as usize] = false;
        self.alive_count -= 1;
        self.refresh_around(&[u]);
    }

    /// The live faces, in input vertex ids.
    fn live_faces(&self) -> Vec<[u32; 3]> {
        (0..self.faces.len())
            .filter(|&f| self.face_alive[f])
            .map(|f| self.faces[f])
            .collect()
    }

    /// The current mesh; `previous_ids` are the (input) ids of the previous
    /// snapshot's vertices. Returns the snapshot and its vertices' input ids.
    fn snapshot(&self, previous_ids: &[u32]) -> (Decimation, Vec<u32>) {
        let ids: Vec<u32> = (0..self.alive.len() as u32)
            .filter(|&i| self.alive[i as usize])
            .collect();
        let kept: Vec<u32> = ids
            .iter()
            .map(|i| previous_ids.binary_search(i).map_or(u32::MAX, |k| k as u32))
            .collect();
        let mut remap = vec![u32::MAX; self.alive.len()];
        for (j, &i) in ids.iter().enumerate() {
            remap[i as usize] = j as u32;
        }
        let live: Vec<usize> = (0..self.faces.len())
            .filter(|&f| self.face_alive[f])
            .collect();
        let faces = live
            .iter()
            .map(|&f| self.faces[f].map(|i| remap[i as usize]))
            .collect();
        let face_origin = live.iter().map(|&f| self.input_face[f]).collect();
        let vertices = ids
            .iter()
            .map(|&i| self.pos[i as usize].map(|x| x as f32))
            .collect();
        let d = Decimation {
            kept,
            mesh: Mesh::new(vertices, faces),
            face_origin,
        };
        (d, ids)
    }
}

/// Shape quality of a triangle: `4 sqrt(3) area / (sum of squared edge lengths)`, 1 for equilateral.
pub fn quality(t: [[f64; 3]; 3]) -> f64 {
    let area2 = norm(tri_normal(t));
    let s = dot(sub(t[1], t[0]), sub(t[1], t[0]))
        + dot(sub(t[2], t[1]), sub(t[2], t[1]))
        + dot(sub(t[0], t[2]), sub(t[0], t[2]));
    if s <= 0.0 {
        0.0
    } else {
        2.0 * 3f64.sqrt() * area2 / s
    }
}

/// Un-normalised normal (twice the area) of a triangle.
pub fn tri_normal(t: [[f64; 3]; 3]) -> [f64; 3] {
    cross(sub(t[1], t[0]), sub(t[2], t[0]))
}

#[cfg(test)]
mod tests;
