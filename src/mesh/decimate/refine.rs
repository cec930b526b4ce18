//! Local refinement of a decimated level: vertex swaps and edge flips.
//!
//! Each vertex of the finer level that the level dropped is assigned to its
//! nearest coarse face. A *swap* gives a coarse vertex the identity (and
//! position) of one of its finer-level neighbours; a *flip* turns an interior
//! edge. Either is kept when it lowers the summed distance of the affected
//! finer vertices to the coarse surface and passes the same face checks as a
//! collapse. Connectivity stays valid: a swap keeps it, a flip is refused when
//! the new edge exists already.

use super::{State, tri_normal};
use crate::mesh::Mesh;
use crate::mesh::sampling::{TriangleGrid, closest_point_on_triangle};
use crate::mesh::topology::{boundary_vertices, edge_face_counts, vertex_neighbors};
use crate::mesh::vec3::dot;

/// No face.
const NONE: u32 = u32::MAX;
/// Finer vertices times coarse faces up to which trials are evaluated exactly.
const EXACT_LIMIT: usize = 20_000;
/// Least improvement (in mesh units, summed) a change must bring.
const MIN_GAIN: f64 = 1e-9;

/// The finer level a refinement measures against, in input vertex ids.
pub(super) struct FinerLevel {
    /// Its vertices, ascending.
    pub ids: Vec<u32>,
    pub faces: Vec<[u32; 3]>,
}

/// Nearest coarse face and distance of every dropped finer vertex.
struct Assignment {
    /// Per input vertex: the state face it projects onto, or `NONE`.
    face_of: Vec<u32>,
    /// Per input vertex: its distance to that face (0 if none).
    dist: Vec<f64>,
    /// Per state face: the input vertices assigned to it.
    points: Vec<Vec<u32>>,
    /// Small levels: every trial re-assigns all finer vertices over all faces.
    exact: Option<Vec<u32>>,
}

impl Assignment {
    fn set(&mut self, p: u32, face: u32, d: f64) {
        let old = self.face_of[p as usize];
        if old != NONE {
            self.points[old as usize].retain(|&q| q != p);
        }
        self.face_of[p as usize] = face;
        self.dist[p as usize] = d;
        if face != NONE {
            self.points[face as usize].push(p);
        }
    }
}

/// A change under evaluation: its gain and the new assignment of the affected points.
struct Trial {
    gain: f64,
    moves: Vec<(u32, u32, f64)>,
}

impl State {
    /// Run the configured passes of swaps and flips against `finer`.
    pub(super) fn refine(&mut self, finer: &FinerLevel) {
        if self.opts.refine_passes == 0 {
            return;
        }
        let n = self.pos.len();
        let nbrs = vertex_neighbors(n, &finer.faces);
        let finer_boundary = boundary_vertices(n, &finer.faces);
        let mut asg = self.assign(finer);
        for _ in 0..self.opts.refine_passes {
            let swapped = self.swap_pass(&nbrs, &finer_boundary, &mut asg);
            let flipped = self.flip_pass(&mut asg);
            if !swapped && !flipped {
                break;
            }
        }
    }

    /// Assign every dropped finer vertex to its nearest live face.
    fn assign(&self, finer: &FinerLevel) -> Assignment {
        let n = self.pos.len();
        let live: Vec<u32> = (0..self.faces.len() as u32)
            .filter(|&f| self.face_alive[f as usize])
            .collect();
        let mut asg = Assignment {
            face_of: vec![NONE; n],
            dist: vec![0.0; n],
            points: vec![Vec::new(); self.faces.len()],
            exact: None,
        };
        if finer.ids.len() * live.len() <= EXACT_LIMIT {
            asg.exact = Some(finer.ids.clone());
        }
        let mesh = Mesh::new(
            self.pos.iter().map(|p| p.map(|x| x as f32)).collect(),
            live.iter().map(|&f| self.faces[f as usize]).collect(),
        );
        let Ok(grid) = TriangleGrid::new(&mesh) else {
            return asg;
        };
        for &p in &finer.ids {
            if self.alive[p as usize] {
                continue;
            }
            let (t, _) = grid.nearest(self.pos[p as usize]);
            let face = live[t];
            let d = self.point_face_dist(p, self.tri(face));
            asg.set(p, face, d);
        }
        asg
    }

    fn live_face_ids(&self) -> Vec<u32> {
        (0..self.faces.len() as u32)
            .filter(|&f| self.face_alive[f as usize])
            .collect()
    }

    fn tri(&self, f: u32) -> [[f64; 3]; 3] {
        self.faces[f as usize].map(|i| self.pos[i as usize])
    }

    fn point_face_dist(&self, p: u32, t: [[f64; 3]; 3]) -> f64 {
        closest_point_on_triangle(self.pos[p as usize], t).0.sqrt()
    }

    /// Faces around `vs` and their neighbours: where affected points may land.
    fn faces_near(&self, vs: &[u32]) -> Vec<u32> {
        let mut ring: Vec<u32> = vs.to_vec();
        for &v in vs {
            ring.extend(self.neighbors(v));
        }
        let mut faces: Vec<u32> = ring
            .iter()
            .flat_map(|&w| self.vfaces[w as usize].iter().copied())
            .collect();
        faces.sort_unstable();
        faces.dedup();
        faces
    }

    /// Gain of re-assigning `points` to the nearest of `faces`, where `geom`
    /// gives each face's (possibly changed) triangle; `extra_old` is error
    /// that disappears (a point that becomes a kept vertex).
    fn trial(
        &self,
        points: &[u32],
        faces: &[u32],
        geom: &dyn Fn(u32) -> [[f64; 3]; 3],
        asg: &Assignment,
        extra_old: f64,
    ) -> Trial {
        let tris: Vec<(u32, [[f64; 3]; 3])> = faces.iter().map(|&f| (f, geom(f))).collect();
        let mut old = extra_old;
        let mut new = 0.0;
        let mut moves = Vec::with_capacity(points.len());
        for &p in points {
            old += asg.dist[p as usize];
            let mut best = (f64::INFINITY, NONE);
            for &(f, t) in &tris {
                let d = self.point_face_dist(p, t);
                if d < best.0 {
                    best = (d, f);
                }
            }
            new += best.0;
            moves.push((p, best.1, best.0));
        }
        Trial {
            gain: old - new,
            moves,
        }
    }

    /// One pass over the live vertices, each taking its best swap if it gains.
    fn swap_pass(
        &mut self,
        nbrs: &[Vec<u32>],
        finer_boundary: &[bool],
        asg: &mut Assignment,
    ) -> bool {
        let mut changed = false;
        for j in 0..self.pos.len() as u32 {
            if !self.alive[j as usize] || self.vfaces[j as usize].is_empty() {
                continue;
            }
            let bj = self.is_boundary(j);
            let mut best: Option<(u32, Trial)> = None;
            for &c in &nbrs[j as usize] {
                if self.alive[c as usize] || finer_boundary[c as usize] != bj {
                    continue;
                }
                if let Some(t) = self.eval_swap(j, c, asg)
                    && t.gain > MIN_GAIN
                    && best.as_ref().is_none_or(|(_, b)| t.gain > b.gain)
                {
                    best = Some((c, t));
                }
            }
            if let Some((c, t)) = best {
                self.apply_swap(j, c, t, asg);
                changed = true;
            }
        }
        changed
    }

    /// Coarse vertex `j` becoming finer vertex `c` (same connectivity).
    fn eval_swap(&self, j: u32, c: u32, asg: &Assignment) -> Option<Trial> {
        let pc = self.pos[c as usize];
        let moved =
            |f: u32| self.faces[f as usize].map(|i| if i == j { pc } else { self.pos[i as usize] });
        for &f in &self.vfaces[j as usize] {
            if !self.face_change_ok(f, self.tri(f), moved(f)) {
                return None;
            }
        }
        let (faces, points) = match &asg.exact {
            Some(all) => (
                self.live_face_ids(),
                all.iter()
                    .copied()
                    .filter(|&p| p != c && p != j && !self.alive[p as usize])
                    .chain([j])
                    .collect(),
            ),
            None => {
                let faces = self.faces_near(&[j]);
                let mut points: Vec<u32> = self.vfaces[j as usize]
                    .iter()
                    .flat_map(|&f| asg.points[f as usize].iter().copied())
                    .filter(|&p| p != c)
                    .collect();
                points.push(j);
                points.sort_unstable();
                (faces, points)
            }
        };
        let geom = |f: u32| {
            if self.faces[f as usize].contains(&j) {
                moved(f)
            } else {
                self.tri(f)
            }
        };
        Some(self.trial(&points, &faces, &geom, asg, asg.dist[c as usize]))
    }

    fn apply_swap(&mut self, j: u32, c: u32, t: Trial, asg: &mut Assignment) {
        let fan = std::mem::take(&mut self.vfaces[j as usize]);
        for &f in &fan {
            self.faces[f as usize] = self.faces[f as usize].map(|i| if i == j { c } else { i });
        }
        self.vfaces[c as usize] = fan;
        self.alive[j as usize] = false;
        self.alive[c as usize] = true;
        self.quad[c as usize] = self.quad[j as usize];
        asg.set(c, NONE, 0.0);
        for (p, f, d) in t.moves {
            asg.set(p, f, d);
        }
        self.refresh_around(&[c]);
    }

    /// One pass over the interior edges, flipping each that gains.
    fn flip_pass(&mut self, asg: &mut Assignment) -> bool {
        let mut changed = false;
        for ((a, b), count) in edge_face_counts(&self.live_faces()) {
            if count != 2 {
                continue;
            }
            if let Some((f0, f1, n0, n1)) = self.flip_geometry(a, b)
                && let Some(t) = self.eval_flip(f0, f1, n0, n1, asg)
                && t.gain > MIN_GAIN
            {
                self.apply_flip(f0, f1, n0, n1, t, asg);
                changed = true;
            }
        }
        changed
    }

    /// The two faces on edge `a-b` (the one holding `a -> b` first) and the
    /// faces that replace them after the flip, if the flip is topologically valid.
    fn flip_geometry(&self, a: u32, b: u32) -> Option<(u32, u32, [u32; 3], [u32; 3])> {
        let shared: Vec<u32> = self.vfaces[a as usize]
            .iter()
            .copied()
            .filter(|&f| self.faces[f as usize].contains(&b))
            .collect();
        let [fa, fb] = shared[..] else { return None };
        let directed = |f: u32, x: u32, y: u32| {
            let t = self.faces[f as usize];
            (0..3).any(|k| t[k] == x && t[(k + 1) % 3] == y)
        };
        let (f0, f1) = if directed(fa, a, b) {
            (fa, fb)
        } else {
            (fb, fa)
        };
        if !directed(f0, a, b) || !directed(f1, b, a) {
            return None;
        }
        let third = |f: u32| {
            self.faces[f as usize]
                .into_iter()
                .find(|&x| x != a && x != b)
        };
        let (c0, c1) = (third(f0)?, third(f1)?);
        if c0 == c1 || self.neighbors(c0).binary_search(&c1).is_ok() {
            return None;
        }
        Some((f0, f1, [a, c1, c0], [b, c0, c1]))
    }

    fn eval_flip(
        &self,
        f0: u32,
        f1: u32,
        n0: [u32; 3],
        n1: [u32; 3],
        asg: &Assignment,
    ) -> Option<Trial> {
        let geo = |t: [u32; 3]| t.map(|i| self.pos[i as usize]);
        let (old0, old1) = (self.tri(f0), self.tri(f1));
        let (new0, new1) = (geo(n0), geo(n1));
        // Each new face must pass the checks against both faces it replaces.
        let ok = self.face_change_ok(f0, old0, new0)
            && self.face_change_ok(f1, old1, new1)
            && self.face_change_ok(f1, old1, new0)
            && self.face_change_ok(f0, old0, new1);
        let [na, nb] = [tri_normal(new0), tri_normal(new1)];
        if !ok || dot(na, nb) <= 0.0 {
            return None;
        }
        let (faces, points) = match &asg.exact {
            Some(all) => (
                self.live_face_ids(),
                all.iter()
                    .copied()
                    .filter(|&p| !self.alive[p as usize])
                    .collect(),
            ),
            None => {
                let faces = self.faces_near(&[n0[0], n0[1], n0[2], n1[0]]);
                let mut points: Vec<u32> = [f0, f1]
                    .iter()
                    .flat_map(|&f| asg.points[f as usize].iter().copied())
                    .collect();
                points.sort_unstable();
                (faces, points)
            }
        };
        let geom = |f: u32| {
            if f == f0 {
                new0
            } else if f == f1 {
                new1
            } else {
                self.tri(f)
            }
        };
        Some(self.trial(&points, &faces, &geom, asg, 0.0))
    }

    fn apply_flip(
        &mut self,
        f0: u32,
        f1: u32,
        n0: [u32; 3],
        n1: [u32; 3],
        t: Trial,
        asg: &mut Assignment,
    ) {
        let (a, b, c0, c1) = (n0[0], n1[0], n0[2], n0[1]);
        self.faces[f0 as usize] = n0;
        self.faces[f1 as usize] = n1;
        self.vfaces[a as usize].retain(|&f| f != f1);
        self.vfaces[b as usize].retain(|&f| f != f0);
        for (v, f) in [(c0, f1), (c1, f0)] {
            let list = &mut self.vfaces[v as usize];
            if let Err(at) = list.binary_search(&f) {
                list.insert(at, f);
            }
        }
        for (p, f, d) in t.moves {
            asg.set(p, f, d);
        }
        self.refresh_around(&[a, b, c0, c1]);
    }
}
