//! Least-squares deformation transfer (Sumner and Popovic 2004) of expression
//! shapes from the generic face to an identity.
//!
//! Per triangle j, the source deformation gradient `S_j = V~_j V_j^-1` maps the
//! generic neutral triangle (two edges and the scaled normal
//! `v4 = v1 + n / sqrt(|n|)`) onto the same triangle of the generic face wearing
//! the shape. For an identity with neutral vertices `w`, the transferred
//! offsets `u` minimise
//!
//! `sum_j sum_{edges (p,q) of j} |(u_q - u_p) - (S_j - I)(w_q - w_p)|^2 + eps |u - d|^2`
//!
//! (`d` the generic offsets): the identity's expressive triangle edges
//! `w_q + u_q - w_p - u_p` best match `S_j` applied to its neutral edges. The
//! normal matrix `D^T D + eps I` (`D` the edge-difference operator) depends
//! only on the topology; it is factored once (sparse Cholesky) and reused for
//! every identity and shape. The edge term is blind to translation, so each
//! connected component's translation is fixed afterwards: vertices that the
//! generic shape leaves still ("anchors") stay still on the identity too; a
//! component without anchors keeps the generic offsets' mean (what the tiny
//! `eps` regulariser gives).
//!
//! The target is evaluated as `(d_q - d_p) + (S_j - I) delta` with `delta` the
//! identity's change of the edge (`(S_j - I) e_generic = d_q - d_p` exactly), so
//! the generic face reproduces the basis to rounding. On triangles that a shape
//! stretches extremely (the sub-millimetre triangles of the lip corners under
//! jawOpen are stretched 30x and more), `S_j` amplifies any change of the
//! triangle into spikes (the identity basis resizes those triangles by 2-5x);
//! there `delta` is replaced, blended in by the stretch, by the change that the
//! identity's overall scale (its area ratio to the generic face) gives. Scaled
//! or translated faces are therefore still transferred exactly.

use crate::mesh::Mesh;
use faer::dyn_stack::{MemBuffer, MemStack};
use faer::linalg::cholesky::llt::factor::LltRegularization;
use faer::sparse::linalg::cholesky::{
    CholeskySymbolicParams, LltRef, SymbolicCholesky, SymmetricOrdering,
    factorize_symbolic_cholesky,
};
use faer::sparse::{SparseColMat, Triplet};
use faer::{Conj, MatMut, Par, Side};

/// Weight of the regulariser pulling the offsets toward the generic ones; it
/// only makes the system definite (the graph Laplacian's smallest non-zero
/// eigenvalue on these meshes is orders of magnitude larger).
const REGULARISER: f64 = 1e-7;

/// A vertex whose generic offset is at most this long (cm) is an anchor.
const ANCHOR_TOLERANCE: f32 = 1e-6;

/// Stretch (RMS singular value of `S_j`) from which the non-similar part of the
/// identity's triangle change is damped, and at which it is dropped entirely.
const STRETCH_DAMP: [f64; 2] = [1.5, 3.0];

/// Deformation-transfer failures.
#[derive(Debug, thiserror::Error)]
pub enum TransferError {
    #[error("deformation transfer: {count} vertices given for a {expected}-vertex face")]
    VertexCount { count: usize, expected: usize },
    #[error("deformation transfer: shape {shape} has {count} offsets for a {expected}-vertex face")]
    ShapeSize {
        shape: usize,
        count: usize,
        expected: usize,
    },
    #[error("deformation transfer: shape index {shape} out of range ({count} shapes)")]
    NoSuchShape { shape: usize, count: usize },
    #[error("deformation transfer: {what} holds NaN or infinite values")]
    NotFinite { what: String },
    #[error("deformation transfer: triangle {face} references vertex {vertex} of {count}")]
    BadFace {
        face: usize,
        vertex: u32,
        count: usize,
    },
    #[error("deformation transfer: the face's triangles are not this transfer's")]
    Topology,
    #[error("deformation transfer: sparse factorisation failed: {message}")]
    Factorisation { message: String },
}

/// The factored transfer system for one topology and one set of generic shapes.
pub struct DeformationTransfer {
    vertex_count: usize,
    faces: Vec<[u32; 3]>,
    /// Per shape: every triangle the shape deforms.
    gradients: Vec<Vec<TriangleGradient>>,
    /// Per triangle: the inverse generic neutral frame (`None`: degenerate).
    /// Per triangle: the generic neutral's edges (0->1), (1->2), (2->0).
    generic_edges: Vec<[[f64; 3]; 3]>,
    /// Per shape: the generic offsets.
    generic: Vec<Vec<[f32; 3]>>,
    /// Vertex ids of each connected component.
    components: Vec<Vec<u32>>,
    /// Per shape, per component: the anchor vertices (may be empty).
    anchors: Vec<Vec<Vec<u32>>>,
    solver: std::sync::Arc<EdgeSolver>,
    degenerate_faces: usize,
}

impl std::fmt::Debug for DeformationTransfer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("DeformationTransfer")
            .field("vertex_count", &self.vertex_count)
            .field("faces", &self.faces.len())
            .field("shapes", &self.generic.len())
            .field("components", &self.components.len())
            .field("degenerate_faces", &self.degenerate_faces)
            .finish()
    }
}

impl DeformationTransfer {
    /// Build the transfer for the generic `neutral` mesh and its shapes (offsets from it).
    pub fn new(neutral: &Mesh, shapes: &[Vec<[f32; 3]>]) -> Result<Self, TransferError> {
        check_faces(&neutral.faces, neutral.vertices.len())?;
        let solver = EdgeSolver::new(neutral.vertices.len(), &neutral.faces)?;
        Self::with_solver(neutral, shapes, std::sync::Arc::new(solver))
    }

    /// The transfer of `shapes` (offsets from `neutral`, a face of this transfer's topology,
    /// e.g. an identity whose expressions are to be carried back onto the generic face) that
    /// reuses this transfer's factorisation: the system depends on the topology alone.
    pub fn rebased(&self, neutral: &Mesh, shapes: &[Vec<[f32; 3]>]) -> Result<Self, TransferError> {
        if neutral.vertices.len() != self.vertex_count {
            return Err(TransferError::VertexCount {
                count: neutral.vertices.len(),
                expected: self.vertex_count,
            });
        }
        if neutral.faces != self.faces {
            return Err(TransferError::Topology);
        }
        Self::with_solver(neutral, shapes, std::sync::Arc::clone(&self.solver))
    }

    fn with_solver(
        neutral: &Mesh,
        shapes: &[Vec<[f32; 3]>],
        solver: std::sync::Arc<EdgeSolver>,
    ) -> Result<Self, TransferError> {
        let n = neutral.vertices.len();
        check_finite(&neutral.vertices, "the generic neutral")?;
        for (s, shape) in shapes.iter().enumerate() {
            if shape.len() != n {
                return Err(TransferError::ShapeSize {
                    shape: s,
                    count: shape.len(),
                    expected: n,
                });
            }
            check_finite(shape, &format!("shape {s}"))?;
        }
        let (frames_inv, degenerate_faces) = neutral_frame_inverses(neutral);
        if degenerate_faces > 0 {
            tracing::warn!(
                degenerate_faces,
                "degenerate triangles keep the generic edges"
            );
        }
        let gradients = shapes
            .iter()
            .map(|shape| shape_gradients(neutral, shape, &frames_inv))
            .collect();
        let generic_edges = face_edges(&neutral.faces, &neutral.vertices);
        let components = connected_components(n, &neutral.faces);
        let anchors = shapes
            .iter()
            .map(|shape| shape_anchors(shape, &components))
            .collect();
        Ok(Self {
            vertex_count: n,
            faces: neutral.faces.clone(),
            gradients,
            generic_edges,
            generic: shapes.to_vec(),
            components,
            anchors,
            solver,
            degenerate_faces,
        })
    }

    /// Build the transfer for a face model's neutral and expression basis.
    pub fn from_model(model: &super::FaceModel) -> Result<Self, TransferError> {
        Self::new(&model.neutral, &model.expression_basis)
    }

    pub fn vertex_count(&self) -> usize {
        self.vertex_count
    }

    pub fn shape_count(&self) -> usize {
        self.generic.len()
    }

    /// Triangles skipped because the generic neutral has them degenerate.
    pub fn degenerate_faces(&self) -> usize {
        self.degenerate_faces
    }

    /// Per shape: (deformed triangles, partly damped, fully damped).
    #[cfg(test)]
    pub(crate) fn damping_counts(&self) -> Vec<(usize, usize, usize)> {
        self.gradients
            .iter()
            .map(|g| {
                let part = g.iter().filter(|t| t.damping > 0.0).count();
                let full = g.iter().filter(|t| t.damping >= 1.0).count();
                (g.len(), part, full)
            })
            .collect()
    }

    /// The generic offsets of `shape`.
    pub fn generic_offsets(&self, shape: usize) -> Option<&[[f32; 3]]> {
        self.generic.get(shape).map(Vec::as_slice)
    }

    /// Transfer one shape to the identity whose neutral vertices are `identity`.
    pub fn transfer(
        &self,
        identity: &[[f32; 3]],
        shape: usize,
    ) -> Result<Vec<[f32; 3]>, TransferError> {
        if shape >= self.generic.len() {
            return Err(TransferError::NoSuchShape {
                shape,
                count: self.generic.len(),
            });
        }
        let mut out = self.transfer_shapes(identity, &[shape])?;
        Ok(out.pop().unwrap_or_default())
    }

    /// Transfer every shape to the identity (one multi-column solve).
    pub fn transfer_all(&self, identity: &[[f32; 3]]) -> Result<Vec<Vec<[f32; 3]>>, TransferError> {
        let all: Vec<usize> = (0..self.generic.len()).collect();
        self.transfer_shapes(identity, &all)
    }

    /// Transfer the listed shapes, in that order.
    pub fn transfer_shapes(
        &self,
        identity: &[[f32; 3]],
        shapes: &[usize],
    ) -> Result<Vec<Vec<[f32; 3]>>, TransferError> {
        let n = self.vertex_count;
        if identity.len() != n {
            return Err(TransferError::VertexCount {
                count: identity.len(),
                expected: n,
            });
        }
        check_finite(identity, "the identity's neutral")?;
        if let Some(&bad) = shapes.iter().find(|&&s| s >= self.generic.len()) {
            return Err(TransferError::NoSuchShape {
                shape: bad,
                count: self.generic.len(),
            });
        }
        let edges = self.identity_edge_changes(identity);
        let cols = 3 * shapes.len();
        let mut rhs = vec![0.0f64; n * cols];
        for (c, &s) in shapes.iter().enumerate() {
            self.add_shape_rhs(s, &edges, &mut rhs[3 * c * n..3 * (c + 1) * n]);
        }
        self.solver.solve_in_place(&mut rhs, cols);
        Ok(shapes
            .iter()
            .enumerate()
            .map(|(c, &s)| self.finish_shape(s, &rhs[3 * c * n..3 * (c + 1) * n]))
            .collect())
    }

    /// Per triangle and edge: the identity's edge change `delta`, full and as
    /// a uniform scaling by the identity's overall scale (area ratio).
    fn identity_edge_changes(&self, identity: &[[f32; 3]]) -> Vec<EdgeChanges> {
        let edges = face_edges(&self.faces, identity);
        let area = |e: &[[f64; 3]; 3]| 0.5 * norm(cross(e[0], sub([0.0; 3], e[2])));
        let (a_id, a_gen) = edges
            .iter()
            .zip(&self.generic_edges)
            .fold((0.0, 0.0), |(x, y), (i, g)| (x + area(i), y + area(g)));
        let scale = if a_gen > 0.0 {
            (a_id / a_gen).sqrt()
        } else {
            1.0
        };
        edges
            .iter()
            .zip(&self.generic_edges)
            .map(|(id, generic)| EdgeChanges {
                full: std::array::from_fn(|e| sub(id[e], generic[e])),
                scaled: std::array::from_fn(|e| generic[e].map(|x| (scale - 1.0) * x)),
            })
            .collect()
    }

    /// `D^T b + eps d` for one shape into three column-major columns (x, y, z).
    fn add_shape_rhs(&self, shape: usize, changes: &[EdgeChanges], out: &mut [f64]) {
        let n = self.vertex_count;
        let generic = &self.generic[shape];
        for tg in &self.gradients[shape] {
            let f = self.faces[tg.face as usize];
            let ch = &changes[tg.face as usize];
            let ends = [(f[0], f[1]), (f[1], f[2]), (f[2], f[0])];
            for (e, &(p, q)) in ends.iter().enumerate() {
                let delta: [f64; 3] = std::array::from_fn(|k| {
                    (1.0 - tg.damping) * ch.full[e][k] + tg.damping * ch.scaled[e][k]
                });
                let corr = mat_vec(&tg.g, delta);
                let (dp, dq) = (to_f64(generic[p as usize]), to_f64(generic[q as usize]));
                for k in 0..3 {
                    let v = dq[k] - dp[k] + corr[k];
                    out[k * n + q as usize] += v;
                    out[k * n + p as usize] -= v;
                }
            }
        }
        for (i, d) in generic.iter().enumerate() {
            for k in 0..3 {
                out[k * n + i] += REGULARISER * d[k] as f64;
            }
        }
    }

    /// Fix each component's translation by the shape's anchors; convert to f32.
    fn finish_shape(&self, shape: usize, solved: &[f64]) -> Vec<[f32; 3]> {
        let n = self.vertex_count;
        let generic = &self.generic[shape];
        let mut out: Vec<[f64; 3]> = (0..n)
            .map(|i| [solved[i], solved[n + i], solved[2 * n + i]])
            .collect();
        for anchors in &self.anchors[shape] {
            if anchors.is_empty() {
                continue;
            }
            let mut shift = [0.0f64; 3];
            for &a in anchors {
                let (u, d) = (out[a as usize], to_f64(generic[a as usize]));
                for k in 0..3 {
                    shift[k] += d[k] - u[k];
                }
            }
            let inv = 1.0 / anchors.len() as f64;
            shift = shift.map(|s| s * inv);
            // anchors are listed per component; shift that component only
            let comp = self.component_of(anchors[0]);
            for &v in &self.components[comp] {
                for k in 0..3 {
                    out[v as usize][k] += shift[k];
                }
            }
        }
        out.iter().map(|v| v.map(|x| x as f32)).collect()
    }

    fn component_of(&self, vertex: u32) -> usize {
        self.components
            .iter()
            .position(|c| c.binary_search(&vertex).is_ok())
            .unwrap_or(0)
    }
}

/// `S_j - I` of one triangle and how much of the non-similar identity change it ignores.
struct TriangleGradient {
    face: u32,
    g: [f64; 9],
    /// 0: use the identity's full edge change; 1: only its similarity part.
    damping: f64,
}

/// One triangle's identity edge changes: its own, and the overall scaling's.
struct EdgeChanges {
    full: [[f64; 3]; 3],
    scaled: [[f64; 3]; 3],
}

/// The factored `D^T D + eps I` (sparse Cholesky, fill-reducing ordering, sequential
/// so that results are bit-reproducible).
struct EdgeSolver {
    n: usize,
    symbolic: SymbolicCholesky<usize>,
    values: Vec<f64>,
}

impl EdgeSolver {
    fn new(n: usize, faces: &[[u32; 3]]) -> Result<Self, TransferError> {
        let fail = |message: String| TransferError::Factorisation { message };
        let matrix = edge_normal_matrix(n, faces).map_err(|e| fail(format!("{e:?}")))?;
        let symbolic = factorize_symbolic_cholesky(
            matrix.symbolic(),
            Side::Lower,
            SymmetricOrdering::Amd,
            CholeskySymbolicParams::default(),
        )
        .map_err(|e| fail(format!("{e:?}")))?;
        let mut values = vec![0.0f64; symbolic.len_val()];
        let mut buf = MemBuffer::try_new(
            symbolic.factorize_numeric_llt_scratch::<f64>(Par::Seq, Default::default()),
        )
        .map_err(|e| fail(format!("{e:?}")))?;
        symbolic
            .factorize_numeric_llt(
                &mut values,
                matrix.as_ref(),
                Side::Lower,
                LltRegularization::default(),
                Par::Seq,
                MemStack::new(&mut buf),
                Default::default(),
            )
            .map_err(|e| fail(format!("{e:?}")))?;
        Ok(Self {
            n,
            symbolic,
            values,
        })
    }

    /// Solve in place for `cols` column-major right-hand sides of length `n`.
    fn solve_in_place(&self, rhs: &mut [f64], cols: usize) {
        if cols == 0 || self.n == 0 {
            return;
        }
        let llt = LltRef::new(&self.symbolic, &self.values);
        let mut buf = MemBuffer::new(self.symbolic.solve_in_place_scratch::<f64>(cols, Par::Seq));
        let mat = MatMut::from_column_major_slice_mut(rhs, self.n, cols);
        llt.solve_in_place_with_conj(Conj::No, mat, Par::Seq, MemStack::new(&mut buf));
    }
}

/// `D^T D + eps I`: per triangle edge (p, q), +1 on (p,p), (q,q) and -1 on (p,q), (q,p).
fn edge_normal_matrix(
    n: usize,
    faces: &[[u32; 3]],
) -> Result<SparseColMat<usize, f64>, faer::sparse::CreationError> {
    let mut entries: Vec<(usize, usize, f64)> = Vec::with_capacity(faces.len() * 12 + n);
    for f in faces {
        for (p, q) in [(f[0], f[1]), (f[1], f[2]), (f[2], f[0])] {
            let (p, q) = (p as usize, q as usize);
            entries.push((p, p, 1.0));
            entries.push((q, q, 1.0));
            entries.push((p, q, -1.0));
            entries.push((q, p, -1.0));
        }
    }
    entries.extend((0..n).map(|i| (i, i, REGULARISER)));
    entries.sort_by_key(|&(r, c, _)| (c, r));
    let mut triplets: Vec<Triplet<usize, usize, f64>> = Vec::with_capacity(entries.len() / 2);
    for (r, c, v) in entries {
        match triplets.last_mut() {
            Some(t) if t.row == r && t.col == c => t.val += v,
            _ => triplets.push(Triplet::new(r, c, v)),
        }
    }
    SparseColMat::try_new_from_triplets(n, n, &triplets)
}

/// Per triangle, the inverse of the generic neutral frame `[e1, e2, n/sqrt|n|]`
/// (`None` for a degenerate triangle), and the number of degenerate ones.
fn neutral_frame_inverses(neutral: &Mesh) -> (Vec<Option<[f64; 9]>>, usize) {
    let inv: Vec<Option<[f64; 9]>> = neutral
        .faces
        .iter()
        .map(|f| {
            let p = f.map(|i| to_f64(neutral.vertices[i as usize]));
            invert3(&triangle_frame(p)?)
        })
        .collect();
    let degenerate = inv.iter().filter(|x| x.is_none()).count();
    (inv, degenerate)
}

/// The frame `[v2 - v1, v3 - v1, n / sqrt(|n|)]` as a row-major 3x3 with those
/// vectors as columns; `None` when the triangle has no area.
fn triangle_frame(p: [[f64; 3]; 3]) -> Option<[f64; 9]> {
    let e1 = sub(p[1], p[0]);
    let e2 = sub(p[2], p[0]);
    let n = cross(e1, e2);
    let len = norm(n);
    if len.is_nan() || len <= 1e-14 {
        return None;
    }
    let s = 1.0 / len.sqrt();
    let e3 = n.map(|x| x * s);
    Some([
        e1[0], e2[0], e3[0], e1[1], e2[1], e3[1], e1[2], e2[2], e3[2],
    ])
}

/// A mesh's three edge vectors per triangle: (0->1), (1->2), (2->0).
fn face_edges(faces: &[[u32; 3]], vertices: &[[f32; 3]]) -> Vec<[[f64; 3]; 3]> {
    faces
        .iter()
        .map(|f| {
            let p = f.map(|i| to_f64(vertices[i as usize]));
            [sub(p[1], p[0]), sub(p[2], p[1]), sub(p[0], p[2])]
        })
        .collect()
}

/// 0 below `STRETCH_DAMP[0]` RMS singular value of `S`, 1 above `STRETCH_DAMP[1]`.
fn stretch_damping(s: &[f64; 9]) -> f64 {
    let rms = (s.iter().map(|x| x * x).sum::<f64>() / 3.0).sqrt();
    ((rms - STRETCH_DAMP[0]) / (STRETCH_DAMP[1] - STRETCH_DAMP[0])).clamp(0.0, 1.0)
}

/// `S_j - I` for every triangle that the shape deforms.
fn shape_gradients(
    neutral: &Mesh,
    shape: &[[f32; 3]],
    frames_inv: &[Option<[f64; 9]>],
) -> Vec<TriangleGradient> {
    let mut out = Vec::new();
    for (j, (f, inv)) in neutral.faces.iter().zip(frames_inv).enumerate() {
        let idx = f.map(|i| i as usize);
        if idx.iter().all(|&i| shape[i] == [0.0; 3]) {
            continue;
        }
        // a degenerate generic triangle has no gradient: it keeps the generic edges
        let Some(inv) = inv else {
            out.push(TriangleGradient {
                face: j as u32,
                g: [0.0; 9],
                damping: 0.0,
            });
            continue;
        };
        let p = idx.map(|i| add(to_f64(neutral.vertices[i]), to_f64(shape[i])));
        // a deformed triangle that collapses keeps a zero normal: S maps n to 0
        let deformed = triangle_frame(p).unwrap_or_else(|| {
            let e1 = sub(p[1], p[0]);
            let e2 = sub(p[2], p[0]);
            [e1[0], e2[0], 0.0, e1[1], e2[1], 0.0, e1[2], e2[2], 0.0]
        });
        let s = mat_mul(&deformed, inv);
        let damping = stretch_damping(&s);
        let mut g = s;
        g[0] -= 1.0;
        g[4] -= 1.0;
        g[8] -= 1.0;
        out.push(TriangleGradient {
            face: j as u32,
            g,
            damping,
        });
    }
    out
}

/// Per component, the vertices the generic shape leaves (almost) still.
fn shape_anchors(shape: &[[f32; 3]], components: &[Vec<u32>]) -> Vec<Vec<u32>> {
    components
        .iter()
        .map(|comp| {
            comp.iter()
                .copied()
                .filter(|&v| {
                    let d = shape[v as usize];
                    (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt() <= ANCHOR_TOLERANCE
                })
                .collect()
        })
        .collect()
}

/// Connected components of the mesh graph (sorted vertex ids each); isolated
/// vertices form their own components.
fn connected_components(n: usize, faces: &[[u32; 3]]) -> Vec<Vec<u32>> {
    let mut parent: Vec<usize> = (0..n).collect();
    fn find(parent: &mut [usize], mut x: usize) -> usize {
        while parent[x] != x {
            parent[x] = parent[parent[x]];
            x = parent[x];
        }
        x
    }
    for f in faces {
        for (a, b) in [(f[0], f[1]), (f[1], f[2])] {
            let (ra, rb) = (find(&mut parent, a as usize), find(&mut parent, b as usize));
            if ra != rb {
                parent[ra.max(rb)] = ra.min(rb);
            }
        }
    }
    let mut by_root: std::collections::BTreeMap<usize, Vec<u32>> =
        std::collections::BTreeMap::new();
    for v in 0..n {
        let r = find(&mut parent, v);
        by_root.entry(r).or_default().push(v as u32);
    }
    by_root.into_values().collect()
}

fn check_faces(faces: &[[u32; 3]], n: usize) -> Result<(), TransferError> {
    for (j, f) in faces.iter().enumerate() {
        if let Some(&bad) = f.iter().find(|&&i| i as usize >= n) {
            return Err(TransferError::BadFace {
                face: j,
                vertex: bad,
                count: n,
            });
        }
    }
    Ok(())
}

fn check_finite(vs: &[[f32; 3]], what: &str) -> Result<(), TransferError> {
    if vs.iter().flatten().all(|x| x.is_finite()) {
        Ok(())
    } else {
        Err(TransferError::NotFinite {
            what: what.to_string(),
        })
    }
}

fn to_f64(v: [f32; 3]) -> [f64; 3] {
    [v[0] as f64, v[1] as f64, v[2] as f64]
}

fn add(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}

fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

fn norm(a: [f64; 3]) -> f64 {
    (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt()
}

fn mat_vec(m: &[f64; 9], v: [f64; 3]) -> [f64; 3] {
    [
        m[0] * v[0] + m[1] * v[1] + m[2] * v[2],
        m[3] * v[0] + m[4] * v[1] + m[5] * v[2],
        m[6] * v[0] + m[7] * v[1] + m[8] * v[2],
    ]
}

fn mat_mul(a: &[f64; 9], b: &[f64; 9]) -> [f64; 9] {
    let mut out = [0.0; 9];
    for r in 0..3 {
        for c in 0..3 {
            out[r * 3 + c] = (0..3).map(|k| a[r * 3 + k] * b[k * 3 + c]).sum();
        }
    }
    out
}

/// Inverse of a row-major 3x3 (`None` when singular).
fn invert3(m: &[f64; 9]) -> Option<[f64; 9]> {
    let c00 = m[4] * m[8] - m[5] * m[7];
    let c01 = m[5] * m[6] - m[3] * m[8];
    let c02 = m[3] * m[7] - m[4] * m[6];
    let det = m[0] * c00 + m[1] * c01 + m[2] * c02;
    if !det.is_finite() || det.abs() <= 1e-300 {
        return None;
    }
    let d = 1.0 / det;
    Some([
        c00 * d,
        (m[2] * m[7] - m[1] * m[8]) * d,
        (m[1] * m[5] - m[2] * m[4]) * d,
        c01 * d,
        (m[0] * m[8] - m[2] * m[6]) * d,
        (m[2] * m[3] - m[0] * m[5]) * d,
        c02 * d,
        (m[1] * m[6] - m[0] * m[7]) * d,
        (m[0] * m[4] - m[1] * m[3]) * d,
    ])
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A small curved grid with a bump shape, for tests that need no face model.
    fn grid(nx: usize, ny: usize) -> Mesh {
        let mut vertices = Vec::new();
        for y in 0..ny {
            for x in 0..nx {
                let (fx, fy) = (x as f32, y as f32);
                vertices.push([fx, fy, 0.05 * (fx * fx + fy * fy).sqrt()]);
            }
        }
        let mut faces = Vec::new();
        for y in 0..ny - 1 {
            for x in 0..nx - 1 {
                let i = (y * nx + x) as u32;
                let nxu = nx as u32;
                faces.push([i, i + 1, i + nxu + 1]);
                faces.push([i, i + nxu + 1, i + nxu]);
            }
        }
        Mesh::new(vertices, faces)
    }

    fn bump(mesh: &Mesh) -> Vec<[f32; 3]> {
        mesh.vertices
            .iter()
            .map(|v| {
                let r2 = (v[0] - 4.0).powi(2) + (v[1] - 4.0).powi(2);
                if r2 < 6.0 {
                    [0.1 * (6.0 - r2), 0.0, 0.3 * (6.0 - r2)]
                } else {
                    [0.0; 3]
                }
            })
            .collect()
    }

    #[test]
    fn invert3_inverts() {
        let m = [2.0, 1.0, 0.0, 0.0, 3.0, 1.0, 1.0, 0.0, 4.0];
        let inv = invert3(&m).unwrap();
        let id = mat_mul(&m, &inv);
        for r in 0..3 {
            for c in 0..3 {
                let want = if r == c { 1.0 } else { 0.0 };
                assert!((id[r * 3 + c] - want).abs() < 1e-12);
            }
        }
        assert!(invert3(&[1.0, 2.0, 3.0, 2.0, 4.0, 6.0, 0.0, 0.0, 1.0]).is_none());
    }

    #[test]
    fn grid_generic_identity_reproduces_shape() {
        let mesh = grid(9, 9);
        let shape = bump(&mesh);
        let dt = DeformationTransfer::new(&mesh, std::slice::from_ref(&shape)).unwrap();
        let out = dt.transfer(&mesh.vertices, 0).unwrap();
        for (a, b) in out.iter().zip(&shape) {
            for k in 0..3 {
                assert!((a[k] - b[k]).abs() < 1e-5, "{a:?} vs {b:?}");
            }
        }
    }

    #[test]
    fn a_rebased_transfer_matches_a_fresh_one_and_carries_shapes_back() {
        let mesh = grid(9, 9);
        let shape = bump(&mesh);
        let dt = DeformationTransfer::new(&mesh, std::slice::from_ref(&shape)).unwrap();
        // an identity: the grid sheared and stretched
        let identity = Mesh::new(
            mesh.vertices
                .iter()
                .map(|v| {
                    [
                        1.3 * v[0] + 0.2 * v[1],
                        0.9 * v[1],
                        v[2] + 0.03 * v[0] * v[1],
                    ]
                })
                .collect(),
            mesh.faces.clone(),
        );
        let forward = dt.transfer(&identity.vertices, 0).unwrap();
        // the identity's expression as a shape of its own, reusing the factorisation
        let back = dt
            .rebased(&identity, std::slice::from_ref(&forward))
            .unwrap();
        let fresh = DeformationTransfer::new(&identity, std::slice::from_ref(&forward)).unwrap();
        let (a, b) = (
            back.transfer(&mesh.vertices, 0).unwrap(),
            fresh.transfer(&mesh.vertices, 0).unwrap(),
        );
        assert_eq!(a, b);
        // carried back onto the generic face, the shape is close to the original bump
        let (mut err, mut size) = (0f32, 0f32);
        for (p, q) in a.iter().zip(&shape) {
            err += (0..3).map(|k| (p[k] - q[k]).powi(2)).sum::<f32>();
            size += q.iter().map(|x| x * x).sum::<f32>();
        }
        assert!(err < 0.05 * size, "round trip error {err} of {size}");
        // another topology is refused
        let mut other = identity.clone();
        other.faces.swap(0, 1);
        assert!(matches!(
            dt.rebased(&other, &[]),
            Err(TransferError::Topology)
        ));
        assert!(matches!(
            dt.rebased(&Mesh::new(vec![[0.0; 3]; 3], vec![[0, 1, 2]]), &[]),
            Err(TransferError::VertexCount { .. })
        ));
    }

    #[test]
    fn grid_translated_identity_gives_same_offsets() {
        let mesh = grid(9, 9);
        let shape = bump(&mesh);
        let dt = DeformationTransfer::new(&mesh, std::slice::from_ref(&shape)).unwrap();
        let moved: Vec<[f32; 3]> = mesh
            .vertices
            .iter()
            .map(|v| [v[0] + 3.0, v[1] - 2.0, v[2] + 1.0])
            .collect();
        let out = dt.transfer(&moved, 0).unwrap();
        for (a, b) in out.iter().zip(&shape) {
            for k in 0..3 {
                assert!((a[k] - b[k]).abs() < 1e-4, "{a:?} vs {b:?}");
            }
        }
    }

    #[test]
    fn grid_scaled_identity_scales_offsets() {
        let mesh = grid(9, 9);
        let shape = bump(&mesh);
        let dt = DeformationTransfer::new(&mesh, std::slice::from_ref(&shape)).unwrap();
        let scaled: Vec<[f32; 3]> = mesh
            .vertices
            .iter()
            .map(|v| v.map(|x| 1.3 * x - 0.7))
            .collect();
        let out = dt.transfer(&scaled, 0).unwrap();
        for (a, b) in out.iter().zip(&shape) {
            for k in 0..3 {
                assert!((a[k] - 1.3 * b[k]).abs() < 1e-4, "{a:?} vs 1.3 * {b:?}");
            }
        }
        // a non-similar identity changes the offsets
        let other: Vec<[f32; 3]> = mesh
            .vertices
            .iter()
            .map(|v| [1.5 * v[0], v[1], v[2]])
            .collect();
        let moved = dt.transfer(&other, 0).unwrap();
        let diff = moved
            .iter()
            .zip(&shape)
            .map(|(a, b)| (0..3).map(|k| (a[k] - b[k]).abs()).fold(0.0f32, f32::max))
            .fold(0.0f32, f32::max);
        assert!(diff > 1e-2, "transfer ignored the identity (diff {diff})");
    }

    #[test]
    fn degenerate_triangles_keep_generic_edges() {
        let mut mesh = grid(9, 9);
        let copy = mesh.vertices.len() as u32;
        mesh.vertices.push(mesh.vertices[39]);
        mesh.faces.push([39, 40, copy]);
        let shape = bump(&mesh);
        assert_ne!(shape[39], [0.0; 3]);
        let dt = DeformationTransfer::new(&mesh, std::slice::from_ref(&shape)).unwrap();
        assert_eq!(dt.degenerate_faces(), 1);
        let out = dt.transfer(&mesh.vertices, 0).unwrap();
        for (a, b) in out.iter().zip(&shape) {
            for k in 0..3 {
                assert!((a[k] - b[k]).abs() < 1e-5, "{a:?} vs {b:?}");
            }
        }
    }

    #[test]
    fn bad_inputs_are_errors() {
        let mesh = grid(4, 4);
        let shape = bump(&mesh);
        let dt = DeformationTransfer::new(&mesh, std::slice::from_ref(&shape)).unwrap();
        assert!(matches!(
            dt.transfer(&mesh.vertices[..3], 0),
            Err(TransferError::VertexCount { .. })
        ));
        assert!(matches!(
            dt.transfer(&mesh.vertices, 5),
            Err(TransferError::NoSuchShape { .. })
        ));
        let mut nan = mesh.vertices.clone();
        nan[2][1] = f32::NAN;
        assert!(matches!(
            dt.transfer(&nan, 0),
            Err(TransferError::NotFinite { .. })
        ));
        let short = vec![[0.0f32; 3]; 3];
        assert!(matches!(
            DeformationTransfer::new(&mesh, &[short]),
            Err(TransferError::ShapeSize { .. })
        ));
        let mut bad = mesh.clone();
        bad.faces[0][1] = 99;
        assert!(matches!(
            DeformationTransfer::new(&bad, &[shape]),
            Err(TransferError::BadFace { .. })
        ));
    }
}
