//! Mesh file I/O by extension (`.obj`, `.ply`).

use super::Mesh;
use super::obj::{ObjError, read_obj, write_obj};
use super::ply::{PlyError, PlyWriteOptions, read_ply, write_ply};
pub use super::writing::{MeshProblem, WriteError, check_mesh};
use std::path::{Path, PathBuf};

/// A mesh file format, chosen by extension.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MeshFormat {
    Obj,
    Ply,
}

impl MeshFormat {
    /// The format of a path's extension (case-insensitive), if it is a mesh format.
    pub fn from_path(path: &Path) -> Option<Self> {
        let ext = path.extension()?.to_str()?.to_ascii_lowercase();
        match ext.as_str() {
            "obj" => Some(Self::Obj),
            "ply" => Some(Self::Ply),
            _ => None,
        }
    }
}

/// Any mesh reading or writing failure.
#[derive(Debug, thiserror::Error)]
pub enum MeshIoError {
    #[error("{path}: unknown mesh file extension (expected .obj or .ply)")]
    UnknownExtension { path: PathBuf },
    #[error(transparent)]
    Obj(#[from] ObjError),
    #[error(transparent)]
    Ply(#[from] PlyError),
    #[error(transparent)]
    Write(#[from] WriteError),
    #[error("cannot list directory {path}: {error}")]
    ReadDir {
        path: PathBuf,
        error: std::io::Error,
    },
}

/// Read an OBJ or PLY file, by its extension.
pub fn read_mesh(path: &Path) -> Result<Mesh, MeshIoError> {
    match MeshFormat::from_path(path) {
        Some(MeshFormat::Obj) => Ok(read_obj(path)?),
        Some(MeshFormat::Ply) => Ok(read_ply(path)?),
        None => Err(MeshIoError::UnknownExtension {
            path: path.to_path_buf(),
        }),
    }
}

/// Write an OBJ or (binary little-endian) PLY file, by its extension.
pub fn write_mesh(path: &Path, mesh: &Mesh) -> Result<(), MeshIoError> {
    match MeshFormat::from_path(path) {
        Some(MeshFormat::Obj) => Ok(write_obj(path, mesh)?),
        Some(MeshFormat::Ply) => Ok(write_ply(path, mesh, PlyWriteOptions::default())?),
        None => Err(MeshIoError::UnknownExtension {
            path: path.to_path_buf(),
        }),
    }
}

/// The `.obj` / `.ply` files directly in `dir`, in natural name order
/// (`frame2` before `frame10`).
pub fn list_mesh_files(dir: &Path) -> Result<Vec<PathBuf>, MeshIoError> {
    let read_dir_err = |error| MeshIoError::ReadDir {
        path: dir.to_path_buf(),
        error,
    };
    let mut files = Vec::new();
    for entry in std::fs::read_dir(dir).map_err(read_dir_err)? {
        let path = entry.map_err(read_dir_err)?.path();
        if path.is_file() && MeshFormat::from_path(&path).is_some() {
            files.push(path);
        }
    }
    files.sort_by(|a, b| natural_cmp(&file_name(a), &file_name(b)));
    Ok(files)
}

/// Every mesh file of a directory, read in natural name order.
pub fn read_mesh_dir(dir: &Path) -> Result<Vec<Mesh>, MeshIoError> {
    list_mesh_files(dir)?.iter().map(|p| read_mesh(p)).collect()
}

fn file_name(path: &Path) -> String {
    path.file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default()
}

/// Natural string order: runs of digits compare as numbers, everything
/// else byte by byte; ties (e.g. `01` vs `1`) fall back to plain text order.
pub fn natural_cmp(a: &str, b: &str) -> std::cmp::Ordering {
    use std::cmp::Ordering;
    let (x, y) = (a.as_bytes(), b.as_bytes());
    let (mut i, mut j) = (0usize, 0usize);
    loop {
        match (x.get(i), y.get(j)) {
            (None, None) => return a.cmp(b),
            (None, Some(_)) => return Ordering::Less,
            (Some(_), None) => return Ordering::Greater,
            (Some(p), Some(q)) if p.is_ascii_digit() && q.is_ascii_digit() => {
                let (run_x, run_y) = (digit_run(x, i), digit_run(y, j));
                let order = compare_numbers(run_x, run_y);
                if order.is_ne() {
                    return order;
                }
                i += run_x.len();
                j += run_y.len();
            }
            (Some(p), Some(q)) => {
                if p != q {
                    return p.cmp(q);
                }
                i += 1;
                j += 1;
            }
        }
    }
}

/// The run of ASCII digits starting at `start`.
fn digit_run(s: &[u8], start: usize) -> &[u8] {
    let rest = s.get(start..).unwrap_or(&[]);
    let len = rest.iter().take_while(|c| c.is_ascii_digit()).count();
    rest.get(..len).unwrap_or(rest)
}

/// Compare two digit strings as (arbitrarily large) numbers.
fn compare_numbers(p: &[u8], q: &[u8]) -> std::cmp::Ordering {
    let trim = |s: &[u8]| -> usize { s.iter().take_while(|&&c| c == b'0').count() };
    let (p, q) = (
        p.get(trim(p)..).unwrap_or(&[]),
        q.get(trim(q)..).unwrap_or(&[]),
    );
    p.len().cmp(&q.len()).then_with(|| p.cmp(q))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tetra() -> Mesh {
        Mesh::new(
            vec![
                [0.0, 0.0, 0.0],
                [1.5, 0.0, 0.0],
                [0.0, 2.25, 0.0],
                [0.1, 0.2, 0.3],
            ],
            vec![[0, 1, 2], [0, 1, 3], [1, 2, 3], [0, 2, 3]],
        )
    }

    #[test]
    fn dispatches_on_extension_both_ways() {
        let dir = tempfile::tempdir().unwrap();
        for name in ["a.obj", "b.ply", "C.OBJ", "d.Ply"] {
            let path = dir.path().join(name);
            write_mesh(&path, &tetra()).unwrap();
            assert_eq!(read_mesh(&path).unwrap(), tetra(), "{name}");
        }
        let ply = std::fs::read(dir.path().join("b.ply")).unwrap();
        assert!(ply.starts_with(b"ply\nformat binary_little_endian 1.0\n"));
        let obj = std::fs::read_to_string(dir.path().join("a.obj")).unwrap();
        assert!(obj.contains("\nv 1.5 0 0\n"), "{obj}");
    }

    #[test]
    fn unknown_extension_is_an_error() {
        let dir = tempfile::tempdir().unwrap();
        for name in ["m.stl", "noext"] {
            let path = dir.path().join(name);
            let err = write_mesh(&path, &tetra()).unwrap_err();
            assert!(matches!(err, MeshIoError::UnknownExtension { .. }));
            assert!(!path.exists());
            let err = read_mesh(&path).unwrap_err();
            assert!(err.to_string().contains(name), "{err}");
        }
    }

    #[test]
    fn read_errors_keep_their_format_kind() {
        let dir = tempfile::tempdir().unwrap();
        let obj = dir.path().join("bad.obj");
        std::fs::write(&obj, "v 0 0\n").unwrap();
        assert!(matches!(read_mesh(&obj), Err(MeshIoError::Obj(_))));
        let ply = dir.path().join("bad.ply");
        std::fs::write(&ply, "not a ply\n").unwrap();
        let err = read_mesh(&ply).unwrap_err();
        assert!(matches!(err, MeshIoError::Ply(_)));
        assert!(err.to_string().contains("bad.ply: line 1:"), "{err}");
    }

    fn fixture(name: &str) -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("tests/fixtures/mesh")
            .join(name)
    }

    #[test]
    fn reads_the_obj_fixture() {
        let mesh = read_mesh(&fixture("pyramid.obj")).unwrap();
        assert_eq!(mesh.vertices.len(), 5);
        assert_eq!(mesh.vertices[4], [0.0, 1.5, 0.0]);
        assert_eq!(
            mesh.faces,
            vec![
                [0, 1, 2],
                [0, 2, 3],
                [3, 2, 4],
                [2, 1, 4],
                [1, 0, 4],
                [3, 4, 0]
            ]
        );
    }

    #[test]
    fn ascii_and_big_endian_cube_fixtures_agree() {
        let ascii = read_mesh(&fixture("cube_ascii.ply")).unwrap();
        let binary = read_mesh(&fixture("cube_binary_be.ply")).unwrap();
        assert_eq!(ascii, binary);
        assert_eq!(ascii.vertices.len(), 8);
        assert_eq!(ascii.vertices[6], [1.0, 1.0, 1.0]);
        assert_eq!(ascii.faces.len(), 12);
        assert_eq!(&ascii.faces[..2], &[[0, 3, 2], [0, 2, 1]]);
        assert_eq!(check_mesh(&ascii), Ok(()));
    }

    #[test]
    fn natural_order_compares_digit_runs_as_numbers() {
        let mut names = vec![
            "frame10.obj",
            "frame2.obj",
            "frame1.obj",
            "frame02.obj",
            "a.obj",
            "frame.obj",
            "frame100.ply",
            "frame9.ply",
        ];
        names.sort_by(|a, b| natural_cmp(a, b));
        assert_eq!(
            names,
            vec![
                "a.obj",
                "frame.obj",
                "frame1.obj",
                "frame02.obj",
                "frame2.obj",
                "frame9.ply",
                "frame10.obj",
                "frame100.ply"
            ]
        );
        assert!(natural_cmp("x99999999999999999999999", "x100000000000000000000000").is_lt());
    }

    #[test]
    fn lists_and_reads_mesh_directories_in_natural_order() {
        let dir = tempfile::tempdir().unwrap();
        for (i, name) in ["f10.obj", "f2.ply", "f1.obj"].iter().enumerate() {
            let mut m = tetra();
            m.vertices[0][0] = i as f32;
            write_mesh(&dir.path().join(name), &m).unwrap();
        }
        std::fs::write(dir.path().join("notes.txt"), "x").unwrap();
        std::fs::create_dir(dir.path().join("sub.obj")).unwrap();
        let files = list_mesh_files(dir.path()).unwrap();
        let names: Vec<_> = files.iter().map(|p| file_name(p)).collect();
        assert_eq!(names, vec!["f1.obj", "f2.ply", "f10.obj"]);
        let meshes = read_mesh_dir(dir.path()).unwrap();
        let firsts: Vec<f32> = meshes.iter().map(|m| m.vertices[0][0]).collect();
        assert_eq!(firsts, vec![2.0, 1.0, 0.0]);
        let err = list_mesh_files(&dir.path().join("missing")).unwrap_err();
        assert!(matches!(err, MeshIoError::ReadDir { .. }));
    }

    #[test]
    fn check_mesh_accepts_valid_and_names_bad_faces() {
        assert_eq!(check_mesh(&tetra()), Ok(()));
        let mut m = tetra();
        m.faces[2] = [1, 2, 4];
        assert_eq!(
            check_mesh(&m),
            Err(MeshProblem::FaceIndexOutOfRange {
                face: 2,
                index: 4,
                vertex_count: 4
            })
        );
        let err = write_mesh(&std::env::temp_dir().join("fc4dfs-never.ply"), &m).unwrap_err();
        assert!(err.to_string().contains("face 2 uses vertex 4"), "{err}");
    }
}
