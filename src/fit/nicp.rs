//! Non-rigid ICP (Amberg, Romdhani, Vetter 2007): one affine transform per template vertex,
//! tied to its neighbours by a stiffness term whose weight falls over a schedule, pulled to the
//! closest points of the user surface (and to landmarks), solved as a sparse normal system with
//! faer's supernodal Cholesky. The system's pattern is the template's, so its symbolic
//! factorisation is made once per template.

use faer::dyn_stack::{MemBuffer, MemStack};
use faer::linalg::cholesky::llt::factor::LltRegularization;
use faer::sparse::linalg::cholesky::{
    CholeskySymbolicParams, LltRef, SymbolicCholesky, SymmetricOrdering,
    factorize_symbolic_cholesky,
};
use faer::sparse::{Argsort, Pair, SparseColMat, SymbolicSparseColMat};
use faer::{Conj, MatMut, Par, Side};

/// Weight of the pull of every transform toward the identity: it only keeps parts of the
/// template without any data or neighbour in place.
const REGULARISER: f64 = 1e-6;

/// Weight of the translation column in the stiffness term (Amberg's gamma), in a frame where
/// the template's bounding-box diagonal is 1.
const GAMMA: f64 = 1.0;

/// A failure of the sparse solve.
#[derive(Debug, Clone, thiserror::Error)]
#[error("non-rigid ICP: sparse factorisation failed: {0}")]
pub struct NicpError(pub String);

/// The template's stiffness graph and the symbolic factorisation of its normal system.
pub struct NicpSystem {
    n: usize,
    edges: Vec<(u32, u32)>,
    symbolic_matrix: SymbolicSparseColMat<usize>,
    argsort: Argsort<usize>,
    symbolic: SymbolicCholesky<usize>,
}

impl std::fmt::Debug for NicpSystem {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("NicpSystem")
            .field("vertices", &self.n)
            .field("edges", &self.edges.len())
            .finish()
    }
}

/// One step's data: per vertex a target and a weight (0: no pull), and the stiffness.
pub struct Step<'a> {
    pub targets: &'a [[f64; 3]],
    pub weights: &'a [f64],
    pub stiffness: f64,
}

impl NicpSystem {
    pub fn new(n: usize, faces: &[[u32; 3]]) -> Result<Self, NicpError> {
        let edges = unique_edges(faces);
        let indices = pattern(n, &edges);
        let fail = |e: &dyn std::fmt::Debug| NicpError(format!("{e:?}"));
        let (symbolic_matrix, argsort) =
            SymbolicSparseColMat::try_new_from_indices(4 * n, 4 * n, &indices)
                .map_err(|e| fail(&e))?;
        let symbolic = factorize_symbolic_cholesky(
            symbolic_matrix.as_ref(),
            Side::Lower,
            SymmetricOrdering::Amd,
            CholeskySymbolicParams::default(),
        )
        .map_err(|e| fail(&e))?;
        Ok(Self {
            n,
            edges,
            symbolic_matrix,
            argsort,
            symbolic,
        })
    }

    /// One solve: the per-vertex affine transforms (rows x, y, z, 1 of a 4 x 3 matrix) that move
    /// `source` toward the step's targets, applied to `source`. Both are in a normalised frame.
    pub fn solve(&self, source: &[[f64; 3]], step: &Step<'_>) -> Result<Vec<[f64; 3]>, NicpError> {
        let fail = |e: &dyn std::fmt::Debug| NicpError(format!("{e:?}"));
        let values = self.values(source, step);
        let matrix =
            SparseColMat::new_from_argsort(self.symbolic_matrix.clone(), &self.argsort, &values)
                .map_err(|e| fail(&e))?;
        let mut factor = vec![0.0f64; self.symbolic.len_val()];
        let mut buf = MemBuffer::try_new(
            self.symbolic
                .factorize_numeric_llt_scratch::<f64>(Par::Seq, Default::default()),
        )
        .map_err(|e| fail(&e))?;
        self.symbolic
            .factorize_numeric_llt(
                &mut factor,
                matrix.as_ref(),
                Side::Lower,
                LltRegularization::default(),
                Par::Seq,
                MemStack::new(&mut buf),
                Default::default(),
            )
            .map_err(|e| fail(&e))?;
        let mut rhs = self.rhs(source, step);
        let llt = LltRef::new(&self.symbolic, &factor);
        let mut buf = MemBuffer::try_new(self.symbolic.solve_in_place_scratch::<f64>(3, Par::Seq))
            .map_err(|e| fail(&e))?;
        let rows = 4 * self.n;
        llt.solve_in_place_with_conj(
            Conj::No,
            MatMut::from_column_major_slice_mut(&mut rhs, rows, 3),
            Par::Seq,
            MemStack::new(&mut buf),
        );
        let moved: Vec<[f64; 3]> = source
            .iter()
            .enumerate()
            .map(|(i, p)| {
                let v = [p[0], p[1], p[2], 1.0];
                std::array::from_fn(|d| (0..4).map(|a| v[a] * rhs[d * rows + 4 * i + a]).sum())
            })
            .collect();
        if moved.iter().flatten().all(|x| x.is_finite()) {
            Ok(moved)
        } else {
            Err(NicpError("the solve gave non-finite positions".into()))
        }
    }

    /// Matrix values in [`pattern`]'s order.
    fn values(&self, source: &[[f64; 3]], step: &Step<'_>) -> Vec<f64> {
        let a2 = step.stiffness * step.stiffness;
        let g2 = [1.0, 1.0, 1.0, GAMMA * GAMMA];
        let mut degree = vec![0.0f64; self.n];
        for &(i, j) in &self.edges {
            degree[i as usize] += 1.0;
            degree[j as usize] += 1.0;
        }
        let mut out = Vec::with_capacity(10 * self.n + 4 * self.edges.len());
        for (i, p) in source.iter().enumerate() {
            let v = [p[0], p[1], p[2], 1.0];
            let w = step.weights[i];
            for a in 0..4 {
                for b in 0..=a {
                    let mut x = w * v[a] * v[b];
                    if a == b {
                        x += a2 * g2[a] * degree[i] + REGULARISER;
                    }
                    out.push(x);
                }
            }
        }
        for _ in &self.edges {
            out.extend(g2.iter().map(|g| -a2 * g));
        }
        out
    }

    /// Right-hand sides, column-major (`4n x 3`): `w v u^T` plus the regulariser's identity.
    fn rhs(&self, source: &[[f64; 3]], step: &Step<'_>) -> Vec<f64> {
        let rows = 4 * self.n;
        let mut out = vec![0.0; rows * 3];
        for (i, p) in source.iter().enumerate() {
            let v = [p[0], p[1], p[2], 1.0];
            let (w, u) = (step.weights[i], step.targets[i]);
            for d in 0..3 {
                for a in 0..4 {
                    let mut x = w * v[a] * u[d];
                    if a == d {
                        x += REGULARISER;
                    }
                    out[d * rows + 4 * i + a] = x;
                }
            }
        }
        out
    }
}

/// The lower triangle of the normal matrix: per vertex its 4 x 4 block's lower half, then per
/// edge `(i > j)` the diagonal of block `(i, j)`.
fn pattern(n: usize, edges: &[(u32, u32)]) -> Vec<Pair<usize, usize>> {
    let mut out = Vec::with_capacity(10 * n + 4 * edges.len());
    for i in 0..n {
        for a in 0..4 {
            for b in 0..=a {
                out.push(Pair::new(4 * i + a, 4 * i + b));
            }
        }
    }
    for &(i, j) in edges {
        for a in 0..4 {
            out.push(Pair::new(4 * i as usize + a, 4 * j as usize + a));
        }
    }
    out
}

/// Every edge once, as `(larger id, smaller id)`, sorted.
fn unique_edges(faces: &[[u32; 3]]) -> Vec<(u32, u32)> {
    let mut edges: Vec<(u32, u32)> = faces
        .iter()
        .flat_map(|f| [(f[0], f[1]), (f[1], f[2]), (f[2], f[0])])
        .filter(|(a, b)| a != b)
        .map(|(a, b)| (a.max(b), a.min(b)))
        .collect();
    edges.sort_unstable();
    edges.dedup();
    edges
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pulls_a_grid_onto_a_shifted_copy_and_stiffness_keeps_undriven_vertices_along() {
        let mesh = crate::mesh::test_surface(6, |x, y| [x as f32 / 5.0, y as f32 / 5.0, 0.0]);
        let source: Vec<[f64; 3]> = mesh.vertices.iter().map(|v| v.map(f64::from)).collect();
        let system = NicpSystem::new(source.len(), &mesh.faces).unwrap();
        let targets: Vec<[f64; 3]> = source.iter().map(|p| [p[0], p[1], 0.1]).collect();
        let mut weights = vec![1.0; source.len()];
        weights[14] = 0.0;
        let moved = system
            .solve(
                &source,
                &Step {
                    targets: &targets,
                    weights: &weights,
                    stiffness: 0.5,
                },
            )
            .unwrap();
        for (m, t) in moved.iter().zip(&targets) {
            for d in 0..3 {
                assert!((m[d] - t[d]).abs() < 1e-3, "{m:?} vs {t:?}");
            }
        }
    }
}
