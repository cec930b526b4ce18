//! What the OBJ and PLY writers share: the mesh check that keeps a written file readable, its
//! errors, and the shortest round-tripping form of a coordinate.

use super::Mesh;

/// Why a mesh cannot be written.
#[derive(Debug, thiserror::Error)]
pub enum WriteError {
    #[error("cannot write {file}: {error}")]
    Io { file: String, error: std::io::Error },
    #[error("cannot write {file}: {problem}")]
    InvalidMesh { file: String, problem: MeshProblem },
}

/// A mesh defect that would make a written file unreadable.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MeshProblem {
    #[error("vertex {vertex} has a non-finite coordinate")]
    NonFiniteVertex { vertex: usize },
    #[error("face {face} uses vertex {index}, but the mesh has {vertex_count} vertices")]
    FaceIndexOutOfRange {
        face: usize,
        index: u32,
        vertex_count: usize,
    },
}

/// Check that every coordinate is finite and every face index is in range.
pub fn check_mesh(mesh: &Mesh) -> Result<(), MeshProblem> {
    if let Some(vertex) = mesh
        .vertices
        .iter()
        .position(|v| v.iter().any(|c| !c.is_finite()))
    {
        return Err(MeshProblem::NonFiniteVertex { vertex });
    }
    let vertex_count = mesh.vertices.len();
    for (face, tri) in mesh.faces.iter().enumerate() {
        if let Some(&index) = tri.iter().find(|&&i| i as usize >= vertex_count) {
            return Err(MeshProblem::FaceIndexOutOfRange {
                face,
                index,
                vertex_count,
            });
        }
    }
    Ok(())
}

/// An f32 in the shortest form that parses back to the same bits: plain
/// decimals for ordinary magnitudes, exponent form for very large or small.
pub(crate) struct RoundTrip(pub f32);

impl std::fmt::Display for RoundTrip {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let a = self.0.abs();
        if a == 0.0 || (1e-4..1e7).contains(&a) {
            write!(f, "{}", self.0)
        } else {
            write!(f, "{:e}", self.0)
        }
    }
}
