//! A user's mesh and landmarks as they arrive: OBJ text, PLY bytes or the first mesh primitive
//! of a GLB, each checked against vertex and face limits before anything is allocated for it;
//! landmarks as 68 points (iBUG-68 order) or 68 vertex ids into the mesh.

use crate::mesh::Mesh;
use crate::mesh::obj::parse_obj_limited;
use crate::mesh::ply::parse_ply_limited;

/// The largest user mesh accepted.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct InputLimits {
    pub max_vertices: usize,
    pub max_faces: usize,
}

impl Default for InputLimits {
    fn default() -> Self {
        Self {
            max_vertices: 500_000,
            max_faces: 1_000_000,
        }
    }
}

/// The formats a user mesh may come in.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MeshFormat {
    Obj,
    Ply,
    Glb,
}

impl MeshFormat {
    /// By a file name's extension (`.obj`, `.ply`, `.glb`), case-insensitive.
    pub fn from_path(path: &std::path::Path) -> Option<Self> {
        match path.extension()?.to_str()?.to_ascii_lowercase().as_str() {
            "obj" => Some(Self::Obj),
            "ply" => Some(Self::Ply),
            "glb" => Some(Self::Glb),
            _ => None,
        }
    }
}

/// Why a user mesh or its landmarks were refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum InputError {
    #[error("{0}")]
    Mesh(String),
    #[error("{0}")]
    Landmarks(String),
}

/// A parsed user mesh.
pub type UserMesh = Mesh;

/// Parse a user mesh; `name` appears in messages.
pub fn read_user_mesh(
    bytes: &[u8],
    format: MeshFormat,
    name: &str,
    limits: InputLimits,
) -> Result<UserMesh, InputError> {
    let mesh = match format {
        MeshFormat::Obj => {
            let text = std::str::from_utf8(bytes)
                .map_err(|e| InputError::Mesh(format!("{name}: not UTF-8 text: {e}")))?;
            parse_obj_limited(text, name, limits.max_vertices, limits.max_faces)
                .map_err(|e| InputError::Mesh(e.to_string()))?
        }
        MeshFormat::Ply => parse_ply_limited(bytes, name, limits.max_vertices, limits.max_faces)
            .map_err(|e| InputError::Mesh(e.to_string()))?,
        MeshFormat::Glb => read_glb(bytes, name, limits)?,
    };
    if mesh.faces.is_empty() {
        return Err(InputError::Mesh(format!(
            "{name}: the mesh has no triangles"
        )));
    }
    Ok(mesh)
}

/// The first primitive of the first mesh of a GLB (triangles; its embedded buffer only).
fn read_glb(bytes: &[u8], name: &str, limits: InputLimits) -> Result<Mesh, InputError> {
    let fail = |m: String| InputError::Mesh(format!("{name}: {m}"));
    let gltf = gltf::Gltf::from_slice(bytes).map_err(|e| fail(format!("not a GLB: {e}")))?;
    let blob = gltf.blob.as_deref();
    let mesh = gltf
        .meshes()
        .next()
        .ok_or_else(|| fail("it holds no mesh".into()))?;
    let primitive = mesh
        .primitives()
        .next()
        .ok_or_else(|| fail("its first mesh has no primitive".into()))?;
    if primitive.mode() != gltf::mesh::Mode::Triangles {
        return Err(fail(format!(
            "the first primitive is {:?}, not triangles",
            primitive.mode()
        )));
    }
    let positions = primitive
        .get(&gltf::Semantic::Positions)
        .ok_or_else(|| fail("the first primitive has no POSITION".into()))?;
    if positions.count() > limits.max_vertices {
        return Err(fail(format!(
            "{} vertices, more than the {} accepted",
            positions.count(),
            limits.max_vertices
        )));
    }
    let index_count = primitive.indices().map_or(positions.count(), |a| a.count());
    if index_count / 3 > limits.max_faces {
        return Err(fail(format!(
            "{} triangles, more than the {} accepted",
            index_count / 3,
            limits.max_faces
        )));
    }
    let reader = primitive.reader(|buffer| match buffer.source() {
        gltf::buffer::Source::Bin => blob,
        gltf::buffer::Source::Uri(_) => None,
    });
    let vertices: Vec<[f32; 3]> = reader
        .read_positions()
        .ok_or_else(|| fail("POSITION is not in the GLB's own buffer".into()))?
        .collect();
    if vertices.len() != positions.count() {
        return Err(fail("POSITION is shorter than its accessor".into()));
    }
    let indices: Vec<u32> = match reader.read_indices() {
        Some(i) => i.into_u32().collect(),
        None if primitive.indices().is_some() => {
            return Err(fail("the indices are not in the GLB's own buffer".into()));
        }
        None => (0..vertices.len() as u32).collect(),
    };
    let n = vertices.len();
    if let Some(bad) = indices.iter().find(|&&i| i as usize >= n) {
        return Err(fail(format!("index {bad} is past the {n} vertices")));
    }
    if vertices.iter().flatten().any(|x| !x.is_finite()) {
        return Err(fail("a position is NaN or infinite".into()));
    }
    let faces = indices
        .chunks_exact(3)
        .map(|c| [c[0], c[1], c[2]])
        .collect();
    Ok(Mesh::new(vertices, faces))
}

/// Landmarks as given: points in the mesh's frame, or vertex ids into it.
#[derive(Debug, Clone, PartialEq)]
pub enum Landmarks {
    Points(Vec<[f32; 3]>),
    Vertices(Vec<u32>),
}

impl Landmarks {
    /// The landmark points on `mesh`; exactly `count` are required.
    pub fn resolve(&self, mesh: &Mesh, count: usize) -> Result<Vec<[f32; 3]>, InputError> {
        let fail = InputError::Landmarks;
        let n = match self {
            Landmarks::Points(p) => p.len(),
            Landmarks::Vertices(v) => v.len(),
        };
        if n != count {
            return Err(fail(format!(
                "{n} landmarks given, {count} expected (iBUG-68 order)"
            )));
        }
        match self {
            Landmarks::Points(p) => {
                if p.iter().flatten().any(|x| !x.is_finite()) {
                    return Err(fail("a landmark is NaN or infinite".into()));
                }
                Ok(p.clone())
            }
            Landmarks::Vertices(ids) => ids
                .iter()
                .map(|&i| {
                    mesh.vertices.get(i as usize).copied().ok_or_else(|| {
                        fail(format!(
                            "landmark vertex {i} is past the mesh's {} vertices",
                            mesh.vertices.len()
                        ))
                    })
                })
                .collect(),
        }
    }
}

/// Landmarks from JSON: `[[x, y, z], ...]` (points) or `[i, ...]` (vertex ids).
pub fn parse_landmarks(value: &serde_json::Value) -> Result<Landmarks, InputError> {
    let fail = || {
        InputError::Landmarks(
            "landmarks must be an array of [x, y, z] points or of vertex ids".into(),
        )
    };
    let items = value.as_array().ok_or_else(fail)?;
    if items.iter().all(|v| v.is_u64()) {
        let ids = items
            .iter()
            .map(|v| {
                v.as_u64()
                    .and_then(|i| u32::try_from(i).ok())
                    .ok_or_else(fail)
            })
            .collect::<Result<_, _>>()?;
        return Ok(Landmarks::Vertices(ids));
    }
    let points = items
        .iter()
        .map(|v| {
            let row = v.as_array().filter(|r| r.len() == 3).ok_or_else(fail)?;
            let mut p = [0f32; 3];
            for (k, x) in row.iter().enumerate() {
                p[k] = x.as_f64().ok_or_else(fail)? as f32;
            }
            Ok(p)
        })
        .collect::<Result<_, InputError>>()?;
    Ok(Landmarks::Points(points))
}

#[cfg(test)]
mod tests {
    use super::*;

    const QUAD: &str = "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nf 1 2 3 4\n";

    #[test]
    fn obj_and_ply_are_read_within_limits_and_refused_past_them() {
        let limits = InputLimits {
            max_vertices: 4,
            max_faces: 2,
        };
        let mesh = read_user_mesh(QUAD.as_bytes(), MeshFormat::Obj, "q.obj", limits).unwrap();
        assert_eq!(mesh.faces, vec![[0, 1, 2], [0, 2, 3]]);
        let tight = InputLimits {
            max_vertices: 3,
            ..limits
        };
        let err = read_user_mesh(QUAD.as_bytes(), MeshFormat::Obj, "q.obj", tight).unwrap_err();
        assert!(err.to_string().contains("more than 3 vertices"), "{err}");
        let one_face = InputLimits {
            max_faces: 1,
            ..limits
        };
        let err = read_user_mesh(QUAD.as_bytes(), MeshFormat::Obj, "q.obj", one_face).unwrap_err();
        assert!(err.to_string().contains("triangles"), "{err}");
        let ply = crate::mesh::ply::ply_bytes(&mesh, Default::default()).unwrap();
        assert_eq!(
            read_user_mesh(&ply, MeshFormat::Ply, "q.ply", limits).unwrap(),
            mesh
        );
        let err = read_user_mesh(&ply, MeshFormat::Ply, "q.ply", tight).unwrap_err();
        assert!(err.to_string().contains("vertices"), "{err}");
        let err = read_user_mesh(&ply, MeshFormat::Ply, "q.ply", one_face).unwrap_err();
        assert!(
            err.to_string().contains("2 faces, more than the 1"),
            "{err}"
        );
        let points = "v 0 0 0\nv 1 0 0\n";
        assert!(read_user_mesh(points.as_bytes(), MeshFormat::Obj, "p", limits).is_err());
    }

    #[test]
    fn glb_first_primitive_is_read_and_limited() {
        let mesh = read_user_mesh(
            QUAD.as_bytes(),
            MeshFormat::Obj,
            "q",
            InputLimits::default(),
        )
        .unwrap();
        let frames = [crate::core::Frame {
            index: 0,
            time: 0.0,
            values: mesh.vertices.clone(),
            landmarks: None,
        }];
        let glb = crate::export::glb::write_glb(&crate::export::glb::GlbInput {
            name: "quad",
            neutral: &mesh.vertices,
            faces: &mesh.faces,
            frames: &frames,
            output: crate::core::OutputKind::Positions,
            fps: 30.0,
            interpolation: crate::export::glb::Interpolation::Linear,
        })
        .unwrap();
        let back = read_user_mesh(&glb, MeshFormat::Glb, "q.glb", InputLimits::default()).unwrap();
        assert_eq!(back, mesh);
        let tight = InputLimits {
            max_vertices: 3,
            max_faces: 10,
        };
        let err = read_user_mesh(&glb, MeshFormat::Glb, "q.glb", tight).unwrap_err();
        assert!(
            err.to_string().contains("4 vertices, more than the 3"),
            "{err}"
        );
        let err = read_user_mesh(b"glTF junk", MeshFormat::Glb, "q.glb", tight).unwrap_err();
        assert!(err.to_string().contains("not a GLB"), "{err}");
    }

    #[test]
    fn landmarks_parse_as_points_or_vertex_ids() {
        let mesh = read_user_mesh(
            QUAD.as_bytes(),
            MeshFormat::Obj,
            "q",
            InputLimits::default(),
        )
        .unwrap();
        let ids = parse_landmarks(&serde_json::json!([3, 1])).unwrap();
        assert_eq!(ids, Landmarks::Vertices(vec![3, 1]));
        assert_eq!(
            ids.resolve(&mesh, 2).unwrap(),
            vec![[0.0, 1.0, 0.0], [1.0, 0.0, 0.0]]
        );
        assert!(ids.resolve(&mesh, 68).is_err());
        let bad = parse_landmarks(&serde_json::json!([9, 1])).unwrap();
        assert!(
            bad.resolve(&mesh, 2)
                .unwrap_err()
                .to_string()
                .contains("past")
        );
        let pts = parse_landmarks(&serde_json::json!([[1, 2, 3], [0.5, 0, 0]])).unwrap();
        assert_eq!(
            pts,
            Landmarks::Points(vec![[1.0, 2.0, 3.0], [0.5, 0.0, 0.0]])
        );
        assert!(parse_landmarks(&serde_json::json!([[1, 2]])).is_err());
        assert!(parse_landmarks(&serde_json::json!({"a": 1})).is_err());
    }
}
