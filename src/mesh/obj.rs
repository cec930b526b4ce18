//! Wavefront OBJ reading and writing for triangle meshes.
//!
//! Reading keeps `v` and `f` statements only: face corners may be written as
//! `v`, `v/vt`, `v//vn` or `v/vt/vn`, indices may be 1-based or negative
//! (relative to the vertices read so far), and polygons are fan-triangulated.
//! Every other statement (`vt`, `vn`, `g`, `o`, `s`, `usemtl`, `mtllib`, ...),
//! comments and blank lines are ignored. Malformed input is an [`ObjError`]
//! naming the file and the line.
//!
//! Writing emits `v` lines in Rust's shortest round-trip float formatting, so
//! a written mesh reads back bit for bit, and 1-based `f` lines.

use super::Mesh;
use super::writing::{MeshProblem, RoundTrip, WriteError, check_mesh};
use std::io::{BufRead, BufReader, Write};
use std::path::Path;

/// What is wrong with one line of an OBJ file.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ObjErrorKind {
    #[error("bad number `{token}`")]
    BadNumber { token: String },
    #[error("coordinate `{token}` is not finite")]
    NonFiniteCoordinate { token: String },
    #[error("vertex has {count} coordinates, expected at least 3")]
    TooFewCoordinates { count: usize },
    #[error("bad face index `{token}`")]
    BadIndex { token: String },
    #[error("face index 0 (OBJ indices start at 1)")]
    ZeroIndex,
    #[error("face index {index} is out of range ({vertex_count} vertices)")]
    IndexOutOfRange { index: i64, vertex_count: usize },
    #[error("face has {count} vertices, expected at least 3")]
    TooFewFaceVertices { count: usize },
    #[error("more vertices than 32-bit indices can address")]
    TooManyVertices,
    #[error("more than {limit} vertices (the most this reader was asked to accept)")]
    VertexLimit { limit: usize },
    #[error("more than {limit} triangles (the most this reader was asked to accept)")]
    FaceLimit { limit: usize },
}

/// An OBJ reading failure; each names the file (or the caller's name for a string).
#[derive(Debug, thiserror::Error)]
pub enum ObjError {
    #[error("cannot read {file}: {error}")]
    Io { file: String, error: std::io::Error },
    #[error("{file}:{line}: {kind}")]
    Parse {
        file: String,
        line: usize,
        kind: ObjErrorKind,
    },
}

impl ObjError {
    /// The parse error's kind, if it is one (not an I/O failure).
    pub fn kind(&self) -> Option<&ObjErrorKind> {
        match self {
            ObjError::Parse { kind, .. } => Some(kind),
            ObjError::Io { .. } => None,
        }
    }

    /// The 1-based line of a parse error.
    pub fn line(&self) -> Option<usize> {
        match self {
            ObjError::Parse { line, .. } => Some(*line),
            ObjError::Io { .. } => None,
        }
    }
}

/// Read an OBJ file.
pub fn read_obj(path: &Path) -> Result<Mesh, ObjError> {
    let name = path.display().to_string();
    let file = std::fs::File::open(path).map_err(|error| ObjError::Io {
        file: name.clone(),
        error,
    })?;
    read_obj_from(BufReader::new(file), &name)
}

/// Parse OBJ text held in memory; `name` appears in error messages.
pub fn parse_obj(text: &str, name: &str) -> Result<Mesh, ObjError> {
    read_obj_from(text.as_bytes(), name)
}

/// The vertices of OBJ text held in memory, at most `max_vertices` of them (more is an error at
/// the first vertex past the limit). Face lines are checked as [`parse_obj`] checks them but are
/// neither kept nor triangulated, so memory stays within `max_vertices` whatever the text holds
/// (a request's neutral: `docs/api.md`).
pub fn parse_obj_vertices(
    text: &str,
    name: &str,
    max_vertices: usize,
) -> Result<Vec<[f32; 3]>, ObjError> {
    let mut parser = Parser::new(name);
    parser.max_vertices = max_vertices;
    parser.keep_faces = false;
    parse_lines(text.as_bytes(), parser).map(|mesh| mesh.vertices)
}

/// [`parse_obj`] with at most `max_vertices` vertices and `max_faces` triangles (after
/// triangulation): more is an error at the first line past a limit (a user's mesh).
pub fn parse_obj_limited(
    text: &str,
    name: &str,
    max_vertices: usize,
    max_faces: usize,
) -> Result<Mesh, ObjError> {
    let mut parser = Parser::new(name);
    parser.max_vertices = max_vertices;
    parser.max_faces = max_faces;
    parse_lines(text.as_bytes(), parser)
}

/// Read OBJ from any buffered reader; `name` appears in error messages.
///
/// Bytes that are not UTF-8 are tolerated in ignored statements and comments.
pub fn read_obj_from<R: BufRead>(reader: R, name: &str) -> Result<Mesh, ObjError> {
    parse_lines(reader, Parser::new(name))
}

fn parse_lines<R: BufRead>(mut reader: R, mut parser: Parser<'_>) -> Result<Mesh, ObjError> {
    let name = parser.name;
    let mut buf = Vec::new();
    loop {
        buf.clear();
        let n = reader
            .read_until(b'\n', &mut buf)
            .map_err(|error| ObjError::Io {
                file: name.to_string(),
                error,
            })?;
        if n == 0 {
            break;
        }
        let line = String::from_utf8_lossy(&buf);
        parser
            .line(&line)
            .map_err(|kind| parser.error(parser.line_no, kind))?;
    }
    parser.finish()
}

/// Accumulates vertices and triangles, line by line.
struct Parser<'n> {
    name: &'n str,
    mesh: Mesh,
    /// The largest positive index seen so far and its line: checked at the end,
    /// since positive indices may refer to vertices defined further down.
    max_forward: Option<(u32, usize)>,
    line_no: usize,
    corners: Vec<u32>,
    /// Vertices past this many are an error.
    max_vertices: usize,
    /// Triangles past this many are an error.
    max_faces: usize,
    /// Whether faces are triangulated and kept, or only checked.
    keep_faces: bool,
}

impl<'n> Parser<'n> {
    fn new(name: &'n str) -> Self {
        Self {
            name,
            mesh: Mesh::default(),
            max_forward: None,
            line_no: 0,
            corners: Vec::new(),
            max_vertices: u32::MAX as usize,
            max_faces: usize::MAX,
            keep_faces: true,
        }
    }

    fn error(&self, line: usize, kind: ObjErrorKind) -> ObjError {
        ObjError::Parse {
            file: self.name.to_string(),
            line,
            kind,
        }
    }

    fn line(&mut self, line: &str) -> Result<(), ObjErrorKind> {
        self.line_no += 1;
        let content = line.split('#').next().unwrap_or("");
        let mut tokens = content.split_whitespace();
        match tokens.next() {
            Some("v") => self.vertex(tokens),
            Some("f") => self.face(tokens),
            _ => Ok(()),
        }
    }

    fn vertex<'a>(&mut self, tokens: impl Iterator<Item = &'a str>) -> Result<(), ObjErrorKind> {
        let mut xyz = [0f32; 3];
        let mut count = 0usize;
        for token in tokens {
            if count < 3 {
                xyz[count] = parse_coordinate(token)?;
            }
            count += 1;
        }
        if count < 3 {
            return Err(ObjErrorKind::TooFewCoordinates { count });
        }
        if self.mesh.vertices.len() >= u32::MAX as usize {
            return Err(ObjErrorKind::TooManyVertices);
        }
        if self.mesh.vertices.len() >= self.max_vertices {
            return Err(ObjErrorKind::VertexLimit {
                limit: self.max_vertices,
            });
        }
        self.mesh.vertices.push(xyz);
        Ok(())
    }

    fn face<'a>(&mut self, tokens: impl Iterator<Item = &'a str>) -> Result<(), ObjErrorKind> {
        self.corners.clear();
        let mut count = 0usize;
        for token in tokens {
            let corner = self.resolve_index(token)?;
            if self.keep_faces {
                self.corners.push(corner);
            }
            count += 1;
        }
        if count < 3 {
            return Err(ObjErrorKind::TooFewFaceVertices { count });
        }
        if self.keep_faces {
            if self.mesh.faces.len() + count - 2 > self.max_faces {
                return Err(ObjErrorKind::FaceLimit {
                    limit: self.max_faces,
                });
            }
            fan_triangulate(&self.corners, &mut self.mesh.faces);
        }
        Ok(())
    }

    /// A face corner token to a 0-based vertex id.
    fn resolve_index(&mut self, token: &str) -> Result<u32, ObjErrorKind> {
        let vertex_part = token.split('/').next().unwrap_or("");
        let index: i64 = vertex_part.parse().map_err(|_| ObjErrorKind::BadIndex {
            token: token.to_string(),
        })?;
        let count = self.mesh.vertices.len();
        let out_of_range = || ObjErrorKind::IndexOutOfRange {
            index,
            vertex_count: count,
        };
        match index {
            0 => Err(ObjErrorKind::ZeroIndex),
            i if i > 0 => {
                let id = u32::try_from(i - 1).map_err(|_| out_of_range())?;
                if self.max_forward.is_none_or(|(m, _)| id > m) {
                    self.max_forward = Some((id, self.line_no));
                }
                Ok(id)
            }
            i => {
                let back = usize::try_from(i.unsigned_abs()).map_err(|_| out_of_range())?;
                let id = count.checked_sub(back).ok_or_else(out_of_range)?;
                u32::try_from(id).map_err(|_| out_of_range())
            }
        }
    }

    fn finish(self) -> Result<Mesh, ObjError> {
        if let Some((id, line)) = self.max_forward {
            let count = self.mesh.vertices.len();
            if id as usize >= count {
                return Err(self.error(
                    line,
                    ObjErrorKind::IndexOutOfRange {
                        index: i64::from(id) + 1,
                        vertex_count: count,
                    },
                ));
            }
        }
        Ok(self.mesh)
    }
}

fn parse_coordinate(token: &str) -> Result<f32, ObjErrorKind> {
    let value: f32 = token.parse().map_err(|_| ObjErrorKind::BadNumber {
        token: token.to_string(),
    })?;
    if !value.is_finite() {
        return Err(ObjErrorKind::NonFiniteCoordinate {
            token: token.to_string(),
        });
    }
    Ok(value)
}

/// Split a polygon (v0, v1, ..., vk) into triangles (v0, vi, vi+1).
pub(crate) fn fan_triangulate(corners: &[u32], faces: &mut Vec<[u32; 3]>) {
    if let Some((&first, rest)) = corners.split_first() {
        for pair in rest.windows(2) {
            if let [b, c] = pair {
                faces.push([first, *b, *c]);
            }
        }
    }
}

/// Write a mesh as an OBJ file.
pub fn write_obj(path: &Path, mesh: &Mesh) -> Result<(), WriteError> {
    let name = path.display().to_string();
    let text = obj_string(mesh).map_err(|problem| WriteError::InvalidMesh {
        file: name.clone(),
        problem,
    })?;
    std::fs::write(path, text).map_err(|error| WriteError::Io { file: name, error })
}

/// Write a mesh as OBJ text to any writer; `name` appears in error messages.
pub fn write_obj_to<W: Write>(mut writer: W, mesh: &Mesh, name: &str) -> Result<(), WriteError> {
    let text = obj_string(mesh).map_err(|problem| WriteError::InvalidMesh {
        file: name.to_string(),
        problem,
    })?;
    writer
        .write_all(text.as_bytes())
        .map_err(|error| WriteError::Io {
            file: name.to_string(),
            error,
        })
}

/// The OBJ text of a mesh.
pub fn obj_string(mesh: &Mesh) -> Result<String, MeshProblem> {
    use std::fmt::Write as _;
    check_mesh(mesh)?;
    let mut out = String::with_capacity(mesh.vertices.len() * 32 + mesh.faces.len() * 24);
    // Formatting into a String cannot fail, so the results are ignored.
    let _ = writeln!(
        out,
        "# fc4dfs mesh: {} vertices, {} triangles",
        mesh.vertices.len(),
        mesh.faces.len()
    );
    for v in &mesh.vertices {
        let _ = writeln!(
            out,
            "v {} {} {}",
            RoundTrip(v[0]),
            RoundTrip(v[1]),
            RoundTrip(v[2])
        );
    }
    for f in &mesh.faces {
        let [a, b, c] = f.map(|i| u64::from(i) + 1);
        let _ = writeln!(out, "f {a} {b} {c}");
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(text: &str) -> Result<Mesh, ObjError> {
        parse_obj(text, "test.obj")
    }

    fn parse_err(text: &str) -> (usize, ObjErrorKind) {
        match parse(text) {
            Err(ObjError::Parse { line, kind, .. }) => (line, kind),
            other => panic!("expected a parse error, got {other:?}"),
        }
    }

    const SQUARE: &str = "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\n";

    #[test]
    fn reads_vertices_and_faces_of_every_corner_form() {
        let text = format!(
            "{SQUARE}vt 0 0\nvn 0 0 1\nf 1 2 3\nf 1/1 3/1 4/1\nf 2//1 3//1 4//1\nf 4/1/1 1/1/1 2/1/1\n"
        );
        let mesh = parse(&text).unwrap();
        assert_eq!(mesh.vertices.len(), 4);
        assert_eq!(mesh.vertices[2], [1.0, 1.0, 0.0]);
        assert_eq!(mesh.faces, vec![[0, 1, 2], [0, 2, 3], [1, 2, 3], [3, 0, 1]]);
    }

    #[test]
    fn ignores_comments_blank_lines_and_other_statements() {
        let text = "# header\n\nmtllib a.mtl\no obj\ng group\ns 1\nusemtl skin\n\
                    v 1 2 3 # trailing comment\r\nv 4 5 6\r\nv 7 8 9 1.0\nvt 0.5 0.5\nvn 0 1 0\n\
                    l 1 2\n   \t\nf 1 2 3 # tri\n";
        let mesh = parse(text).unwrap();
        assert_eq!(
            mesh.vertices,
            vec![[1., 2., 3.], [4., 5., 6.], [7., 8., 9.]]
        );
        assert_eq!(mesh.faces, vec![[0, 1, 2]]);
    }

    #[test]
    fn negative_indices_are_relative_to_vertices_so_far() {
        let text = "v 0 0 0\nv 1 0 0\nv 0 1 0\nf -3 -2 -1\nv 5 5 5\nf -4/1 -1 -2//3\n";
        let mesh = parse(text).unwrap();
        assert_eq!(mesh.faces, vec![[0, 1, 2], [0, 3, 2]]);
    }

    #[test]
    fn polygons_are_fan_triangulated() {
        let text = "v 0 0 0\nv 1 0 0\nv 2 1 0\nv 1 2 0\nv 0 1 0\nf 1 2 3 4 5\n";
        let mesh = parse(text).unwrap();
        assert_eq!(mesh.faces, vec![[0, 1, 2], [0, 2, 3], [0, 3, 4]]);
    }

    #[test]
    fn forward_references_resolve_against_the_final_vertex_count() {
        let mesh = parse("f 1 2 3\nv 0 0 0\nv 1 0 0\nv 0 1 0\n").unwrap();
        assert_eq!(mesh.faces, vec![[0, 1, 2]]);
    }

    #[test]
    fn bad_coordinate_is_reported_with_its_line() {
        let (line, kind) = parse_err("v 0 0 0\nv 1 x 0\n");
        assert_eq!(line, 2);
        assert_eq!(
            kind,
            ObjErrorKind::BadNumber {
                token: "x".to_string()
            }
        );
    }

    #[test]
    fn non_finite_coordinate_is_an_error() {
        let (line, kind) = parse_err("v 0 0 0\n\nv 1 nan 0\n");
        assert_eq!(line, 3);
        assert!(matches!(kind, ObjErrorKind::NonFiniteCoordinate { .. }));
        let (_, kind) = parse_err("v inf 0 0\n");
        assert!(matches!(kind, ObjErrorKind::NonFiniteCoordinate { .. }));
    }

    #[test]
    fn too_few_coordinates_is_an_error() {
        assert_eq!(
            parse_err("v 1 2\n"),
            (1, ObjErrorKind::TooFewCoordinates { count: 2 })
        );
    }

    #[test]
    fn bad_face_index_is_an_error() {
        let (line, kind) = parse_err(&format!("{SQUARE}f 1 2 a\n"));
        assert_eq!(line, 5);
        assert_eq!(
            kind,
            ObjErrorKind::BadIndex {
                token: "a".to_string()
            }
        );
        let (_, kind) = parse_err(&format!("{SQUARE}f 1 /2 3\n"));
        assert!(matches!(kind, ObjErrorKind::BadIndex { .. }));
        let (_, kind) = parse_err(&format!("{SQUARE}f 1 2.5 3\n"));
        assert!(matches!(kind, ObjErrorKind::BadIndex { .. }));
    }

    #[test]
    fn zero_index_is_an_error() {
        assert_eq!(
            parse_err(&format!("{SQUARE}f 0 1 2\n")),
            (5, ObjErrorKind::ZeroIndex)
        );
    }

    #[test]
    fn positive_index_out_of_range_names_the_face_line() {
        let text = format!("{SQUARE}f 1 2 3\nf 1 2 9\nf 1 2 4\n");
        assert_eq!(
            parse_err(&text),
            (
                6,
                ObjErrorKind::IndexOutOfRange {
                    index: 9,
                    vertex_count: 4
                }
            )
        );
        let (_, kind) = parse_err(&format!("{SQUARE}f 1 2 99999999999999\n"));
        assert!(matches!(kind, ObjErrorKind::IndexOutOfRange { .. }));
    }

    #[test]
    fn negative_index_out_of_range_is_an_error() {
        assert_eq!(
            parse_err("v 0 0 0\nv 1 0 0\nf -1 -2 -3\n"),
            (
                3,
                ObjErrorKind::IndexOutOfRange {
                    index: -3,
                    vertex_count: 2
                }
            )
        );
        let (_, kind) = parse_err("v 0 0 0\nf 1 1 -9223372036854775808\n");
        assert!(matches!(kind, ObjErrorKind::IndexOutOfRange { .. }));
    }

    #[test]
    fn too_few_face_vertices_is_an_error() {
        assert_eq!(
            parse_err(&format!("{SQUARE}f 1 2\n")),
            (5, ObjErrorKind::TooFewFaceVertices { count: 2 })
        );
        assert_eq!(
            parse_err(&format!("{SQUARE}f\n")).1,
            ObjErrorKind::TooFewFaceVertices { count: 0 }
        );
    }

    #[test]
    fn error_message_names_file_and_line() {
        let err = parse_obj("v 0 0 0\nv a 0 0\n", "faces/x.obj").unwrap_err();
        assert_eq!(err.to_string(), "faces/x.obj:2: bad number `a`");
    }

    #[test]
    fn non_utf8_bytes_in_ignored_lines_are_tolerated() {
        let mut bytes = b"# caf\xe9\nv 0 0 0\nv 1 0 0\nv 0 1 0\ng \xff\xfe\nf 1 2 3\n".to_vec();
        let mesh = read_obj_from(bytes.as_slice(), "latin1.obj").unwrap();
        assert_eq!(mesh.faces, vec![[0, 1, 2]]);
        bytes.extend_from_slice(b"v \xff 0 0\n");
        let err = read_obj_from(bytes.as_slice(), "latin1.obj").unwrap_err();
        assert_eq!(err.line(), Some(7));
    }

    fn awkward_mesh() -> Mesh {
        let values = [
            0.1f32,
            -0.0,
            1.0 / 3.0,
            f32::MIN_POSITIVE,
            f32::MAX,
            -f32::MAX,
            1e-30,
            123456.79,
            -2.5e-5,
            f32::EPSILON,
            7.0,
            9.876543e12,
        ];
        let vertices = values
            .chunks(3)
            .map(|c| [c[0], c[1], c[2]])
            .collect::<Vec<_>>();
        Mesh::new(vertices, vec![[0, 1, 2], [3, 2, 1]])
    }

    #[test]
    fn write_then_read_round_trips_bit_for_bit() {
        let mesh = awkward_mesh();
        let text = obj_string(&mesh).unwrap();
        let back = parse(&text).unwrap();
        assert_eq!(back.faces, mesh.faces);
        for (a, b) in mesh.vertices.iter().zip(&back.vertices) {
            for k in 0..3 {
                assert_eq!(a[k].to_bits(), b[k].to_bits(), "{a:?} vs {b:?}");
            }
        }
    }

    #[test]
    fn writes_one_based_faces() {
        let mesh = Mesh::new(vec![[0.0; 3]; 3], vec![[0, 1, 2]]);
        let text = obj_string(&mesh).unwrap();
        assert!(text.contains("\nf 1 2 3\n"), "{text}");
        assert!(text.contains("\nv 0 0 0\n"), "{text}");
    }

    #[test]
    fn file_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("m.obj");
        let mesh = awkward_mesh();
        write_obj(&path, &mesh).unwrap();
        assert_eq!(read_obj(&path).unwrap(), mesh);
    }

    #[test]
    fn writer_rejects_invalid_meshes() {
        let bad_face = Mesh::new(vec![[0.0; 3]; 3], vec![[0, 1, 3]]);
        assert_eq!(
            obj_string(&bad_face).unwrap_err(),
            MeshProblem::FaceIndexOutOfRange {
                face: 0,
                index: 3,
                vertex_count: 3
            }
        );
        let nan = Mesh::new(vec![[0.0; 3], [f32::NAN, 0.0, 0.0]], vec![]);
        let err = write_obj_to(Vec::new(), &nan, "n.obj").unwrap_err();
        assert!(matches!(
            err,
            WriteError::InvalidMesh {
                problem: MeshProblem::NonFiniteVertex { vertex: 1 },
                ..
            }
        ));
    }

    #[test]
    fn truncated_or_corrupted_files_never_panic() {
        let file = include_bytes!("../../tests/fixtures/mesh/pyramid.obj");
        for cut in 0..file.len() {
            let _ = read_obj_from(&file[..cut], "cut.obj");
        }
        for at in 0..file.len() {
            for byte in [b'-', b'0', b'/', b' ', b'\n', 0xff] {
                let mut bad = file.to_vec();
                bad[at] = byte;
                let _ = read_obj_from(bad.as_slice(), "bad.obj");
            }
        }
        assert!(read_obj_from(&file[..], "ok.obj").is_ok());
    }

    #[test]
    fn missing_file_is_an_io_error_naming_it() {
        let err = read_obj(Path::new("/nonexistent/dir/m.obj")).unwrap_err();
        assert!(matches!(err, ObjError::Io { .. }));
        assert!(err.to_string().contains("/nonexistent/dir/m.obj"));
    }
}
