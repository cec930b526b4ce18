//! Stanford PLY reading and writing for triangle meshes.
//!
//! Reading accepts `ascii`, `binary_little_endian` and `binary_big_endian`
//! files. The `vertex` element must have scalar `x`, `y`, `z` properties (any
//! scalar type; usually `float` or `double`); its other properties (normals,
//! colours, ...) are skipped. The `face` element's `vertex_indices` (or
//! `vertex_index`) list, with any integer count and item types, gives the
//! polygons, which are fan-triangulated. Other elements are skipped. A file
//! without a `face` element reads as a point set (no triangles).
//!
//! Malformed input is a [`PlyError`] naming the file and the line (header,
//! ASCII body) or the byte offset (binary body).
//!
//! Writing emits binary little-endian by default (what CoMA ships), or ASCII /
//! big-endian, with `float` or `double` coordinates.

use super::Mesh;
use super::obj::fan_triangulate;
use super::writing::{MeshProblem, RoundTrip, WriteError, check_mesh};
use std::io::{Read, Write};
use std::path::Path;

/// Where in a PLY file an error is: a 1-based line (header, ASCII body) or a
/// byte offset from the start of the file (binary body).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Location {
    Line(usize),
    Byte(u64),
}

impl std::fmt::Display for Location {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Location::Line(n) => write!(f, "line {n}"),
            Location::Byte(n) => write!(f, "byte {n}"),
        }
    }
}

/// What is wrong with a PLY file.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PlyErrorKind {
    #[error("not a PLY file (the first line must be `ply`)")]
    NotPly,
    #[error("the header has no `format` line")]
    MissingFormat,
    #[error(
        "unknown format `{format}` (expected ascii, binary_little_endian or binary_big_endian)"
    )]
    UnknownFormat { format: String },
    #[error("unsupported PLY version `{version}` (expected 1.0)")]
    UnsupportedVersion { version: String },
    #[error("malformed header line `{line}`")]
    BadHeaderLine { line: String },
    #[error("unknown property type `{name}`")]
    UnknownType { name: String },
    #[error("bad element count `{token}`")]
    BadElementCount { token: String },
    #[error("`property` before any `element`")]
    PropertyOutsideElement,
    #[error("the header does not end with `end_header`")]
    MissingEndHeader,
    #[error("no `vertex` element")]
    MissingVertexElement,
    #[error("element `{element}` has no property `{property}`")]
    MissingProperty { element: String, property: String },
    #[error("property `{property}` of element `{element}` must be a scalar, not a list")]
    ListNotAllowed { element: String, property: String },
    #[error("property `{property}` of element `face` must be a list")]
    ScalarFaceIndices { property: String },
    #[error(
        "list property `{property}` must have integer count and index types, not `{type_name}`"
    )]
    NonIntegerListType { property: String, type_name: String },
    #[error("{count} vertices is more than 32-bit indices can address")]
    TooManyVertices { count: u64 },
    #[error("bad {expected} value `{token}`")]
    BadNumber {
        token: String,
        expected: &'static str,
    },
    #[error("vertex coordinate {value} is not finite")]
    NonFiniteCoordinate { value: f64 },
    #[error("file ends inside element `{element}` (instance {instance} of {count})")]
    UnexpectedEnd {
        element: String,
        instance: u64,
        count: u64,
    },
    #[error("truncated binary data: {needed} bytes needed, {available} left")]
    Truncated { needed: usize, available: usize },
    #[error("list count {count} is negative")]
    NegativeListCount { count: i64 },
    #[error("face index {index} is out of range ({vertex_count} vertices)")]
    IndexOutOfRange { index: i64, vertex_count: usize },
    #[error("face has {count} vertices, expected at least 3")]
    TooFewFaceVertices { count: usize },
    #[error("{count} {what}, more than the {limit} this reader was asked to accept")]
    Limit {
        what: &'static str,
        count: u64,
        limit: usize,
    },
}

/// A PLY reading failure; each names the file (or the caller's name).
#[derive(Debug, thiserror::Error)]
pub enum PlyError {
    #[error("cannot read {file}: {error}")]
    Io { file: String, error: std::io::Error },
    #[error("{file}: {at}: {kind}")]
    Parse {
        file: String,
        at: Location,
        kind: PlyErrorKind,
    },
}

impl PlyError {
    /// The parse error's kind, if it is one (not an I/O failure).
    pub fn kind(&self) -> Option<&PlyErrorKind> {
        match self {
            PlyError::Parse { kind, .. } => Some(kind),
            PlyError::Io { .. } => None,
        }
    }

    /// Where a parse error is.
    pub fn location(&self) -> Option<Location> {
        match self {
            PlyError::Parse { at, .. } => Some(*at),
            PlyError::Io { .. } => None,
        }
    }
}

type Fail = (Location, PlyErrorKind);

/// Read a PLY file.
pub fn read_ply(path: &Path) -> Result<Mesh, PlyError> {
    let name = path.display().to_string();
    let bytes = std::fs::read(path).map_err(|error| PlyError::Io {
        file: name.clone(),
        error,
    })?;
    parse_ply(&bytes, &name)
}

/// Read PLY from any reader; `name` appears in error messages.
pub fn read_ply_from<R: Read>(mut reader: R, name: &str) -> Result<Mesh, PlyError> {
    let mut bytes = Vec::new();
    reader
        .read_to_end(&mut bytes)
        .map_err(|error| PlyError::Io {
            file: name.to_string(),
            error,
        })?;
    parse_ply(&bytes, name)
}

/// Parse a PLY file held in memory; `name` appears in error messages.
pub fn parse_ply(bytes: &[u8], name: &str) -> Result<Mesh, PlyError> {
    parse_inner(bytes).map_err(|(at, kind)| PlyError::Parse {
        file: name.to_string(),
        at,
        kind,
    })
}

/// [`parse_ply`] with at most `max_vertices` vertices and `max_faces` triangles: the header's
/// counts are checked before anything is read or reserved (a user's mesh: `docs/api.md`).
pub fn parse_ply_limited(
    bytes: &[u8],
    name: &str,
    max_vertices: usize,
    max_faces: usize,
) -> Result<Mesh, PlyError> {
    let fail = |(at, kind)| PlyError::Parse {
        file: name.to_string(),
        at,
        kind,
    };
    let header = parse_header(bytes).map_err(fail)?;
    for (element, what, limit) in [
        ("vertex", "vertices", max_vertices),
        ("face", "faces", max_faces),
    ] {
        if let Some(e) = header.elements.iter().find(|e| e.name == element)
            && e.count > limit as u64
        {
            let at = Location::Line(header.end_line);
            return Err(fail((
                at,
                PlyErrorKind::Limit {
                    what,
                    count: e.count,
                    limit,
                },
            )));
        }
    }
    let mesh = parse_inner(bytes).map_err(fail)?;
    if mesh.faces.len() > max_faces {
        let at = Location::Line(header.end_line);
        return Err(fail((
            at,
            PlyErrorKind::Limit {
                what: "triangles",
                count: mesh.faces.len() as u64,
                limit: max_faces,
            },
        )));
    }
    Ok(mesh)
}

fn parse_inner(bytes: &[u8]) -> Result<Mesh, Fail> {
    let header = parse_header(bytes)?;
    let body = bytes.get(header.body_offset..).unwrap_or(&[]);
    match header.encoding {
        PlyEncoding::Ascii => {
            let text = String::from_utf8_lossy(body);
            let mut src = AsciiSource::new(&text, header.body_first_line);
            read_body(&mut src, &header)
        }
        PlyEncoding::BinaryLittleEndian | PlyEncoding::BinaryBigEndian => {
            let mut src = BinarySource {
                data: body,
                pos: 0,
                base: header.body_offset as u64,
                big_endian: header.encoding == PlyEncoding::BinaryBigEndian,
            };
            read_body(&mut src, &header)
        }
    }
}

/// How a PLY body is encoded.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum PlyEncoding {
    Ascii,
    #[default]
    BinaryLittleEndian,
    BinaryBigEndian,
}

impl PlyEncoding {
    fn parse(s: &str) -> Option<Self> {
        match s {
            "ascii" => Some(Self::Ascii),
            "binary_little_endian" => Some(Self::BinaryLittleEndian),
            "binary_big_endian" => Some(Self::BinaryBigEndian),
            _ => None,
        }
    }

    fn as_str(self) -> &'static str {
        match self {
            Self::Ascii => "ascii",
            Self::BinaryLittleEndian => "binary_little_endian",
            Self::BinaryBigEndian => "binary_big_endian",
        }
    }
}

/// A PLY scalar type.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Scalar {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    F32,
    F64,
}

impl Scalar {
    fn parse(name: &str) -> Option<Self> {
        Some(match name {
            "char" | "int8" => Self::I8,
            "uchar" | "uint8" => Self::U8,
            "short" | "int16" => Self::I16,
            "ushort" | "uint16" => Self::U16,
            "int" | "int32" => Self::I32,
            "uint" | "uint32" => Self::U32,
            "float" | "float32" => Self::F32,
            "double" | "float64" => Self::F64,
            _ => return None,
        })
    }

    fn name(self) -> &'static str {
        match self {
            Self::I8 => "char",
            Self::U8 => "uchar",
            Self::I16 => "short",
            Self::U16 => "ushort",
            Self::I32 => "int",
            Self::U32 => "uint",
            Self::F32 => "float",
            Self::F64 => "double",
        }
    }

    fn is_integer(self) -> bool {
        !matches!(self, Self::F32 | Self::F64)
    }

    /// The inclusive value range of an integer type.
    fn int_range(self) -> (i64, i64) {
        match self {
            Self::I8 => (i8::MIN.into(), i8::MAX.into()),
            Self::U8 => (0, u8::MAX.into()),
            Self::I16 => (i16::MIN.into(), i16::MAX.into()),
            Self::U16 => (0, u16::MAX.into()),
            Self::I32 => (i32::MIN.into(), i32::MAX.into()),
            Self::U32 => (0, u32::MAX.into()),
            Self::F32 | Self::F64 => (i64::MIN, i64::MAX),
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum PropKind {
    Scalar(Scalar),
    List { count: Scalar, item: Scalar },
}

#[derive(Debug, Clone)]
struct Property {
    name: String,
    kind: PropKind,
}

#[derive(Debug, Clone)]
struct Element {
    name: String,
    count: u64,
    properties: Vec<Property>,
    line: usize,
}

#[derive(Debug)]
struct Header {
    encoding: PlyEncoding,
    elements: Vec<Element>,
    end_line: usize,
    body_offset: usize,
    body_first_line: usize,
}

/// Split off header lines (without their `\r\n`), with their 1-based numbers.
fn header_lines(bytes: &[u8]) -> impl Iterator<Item = (usize, &[u8], usize)> {
    let mut pos = 0usize;
    let mut number = 0usize;
    std::iter::from_fn(move || {
        let rest = bytes.get(pos..).filter(|r| !r.is_empty())?;
        let len = rest.iter().position(|&b| b == b'\n');
        let (line, next) = match len {
            Some(n) => (rest.get(..n).unwrap_or(rest), pos + n + 1),
            None => (rest, bytes.len()),
        };
        pos = next;
        number += 1;
        let line = line.strip_suffix(b"\r").unwrap_or(line);
        Some((number, line, next))
    })
}

fn parse_header(bytes: &[u8]) -> Result<Header, Fail> {
    let mut lines = header_lines(bytes);
    match lines.next() {
        Some((_, b"ply", _)) => {}
        _ => return Err((Location::Line(1), PlyErrorKind::NotPly)),
    }
    let mut encoding = None;
    let mut elements: Vec<Element> = Vec::new();
    let mut last_line = 1;
    for (number, raw, next) in lines {
        last_line = number;
        let at = Location::Line(number);
        let line = String::from_utf8_lossy(raw);
        let bad_line = || {
            (
                at,
                PlyErrorKind::BadHeaderLine {
                    line: line.to_string(),
                },
            )
        };
        let tokens: Vec<&str> = line.split_whitespace().collect();
        match tokens.as_slice() {
            [] | ["comment", ..] | ["obj_info", ..] => {}
            ["format", format, version] => {
                if encoding.is_some() {
                    return Err(bad_line());
                }
                let e = PlyEncoding::parse(format).ok_or_else(|| {
                    (
                        at,
                        PlyErrorKind::UnknownFormat {
                            format: format.to_string(),
                        },
                    )
                })?;
                if *version != "1.0" && *version != "1" {
                    return Err((
                        at,
                        PlyErrorKind::UnsupportedVersion {
                            version: version.to_string(),
                        },
                    ));
                }
                encoding = Some(e);
            }
            ["element", name, count] => {
                let count: u64 = count.parse().map_err(|_| {
                    (
                        at,
                        PlyErrorKind::BadElementCount {
                            token: count.to_string(),
                        },
                    )
                })?;
                elements.push(Element {
                    name: name.to_string(),
                    count,
                    properties: Vec::new(),
                    line: number,
                });
            }
            ["property", rest @ ..] => {
                let property = parse_property(rest, at).ok_or_else(bad_line)??;
                let element = elements
                    .last_mut()
                    .ok_or((at, PlyErrorKind::PropertyOutsideElement))?;
                element.properties.push(property);
            }
            ["end_header"] => {
                let encoding = encoding.ok_or((at, PlyErrorKind::MissingFormat))?;
                return Ok(Header {
                    encoding,
                    elements,
                    end_line: number,
                    body_offset: next,
                    body_first_line: number + 1,
                });
            }
            _ => return Err(bad_line()),
        }
    }
    Err((Location::Line(last_line), PlyErrorKind::MissingEndHeader))
}

/// `property <type> <name>` or `property list <count> <item> <name>`;
/// `None` for a wrong token count.
fn parse_property(tokens: &[&str], at: Location) -> Option<Result<Property, Fail>> {
    let scalar = |name: &str| {
        Scalar::parse(name).ok_or_else(|| {
            (
                at,
                PlyErrorKind::UnknownType {
                    name: name.to_string(),
                },
            )
        })
    };
    let build = |kind: Result<PropKind, Fail>, name: &str| {
        kind.map(|kind| Property {
            name: name.to_string(),
            kind,
        })
    };
    match tokens {
        ["list", count, item, name] => {
            let kind = scalar(count)
                .and_then(|count| scalar(item).map(|item| PropKind::List { count, item }));
            Some(build(kind, name))
        }
        ["list", ..] => None,
        [ty, name] => Some(build(scalar(ty).map(PropKind::Scalar), name)),
        _ => None,
    }
}

/// A stream of typed values from a PLY body.
trait ValueSource {
    /// The next value, read as `ty`, and where it starts; `None` at the end of data.
    fn next(&mut self, ty: Scalar) -> Result<Option<(f64, Location)>, Fail>;
    /// Bytes of data left.
    fn bytes_left(&self) -> usize;
    /// The fewest bytes a value of type `ty` takes in this encoding.
    fn min_value_len(&self, ty: Scalar) -> usize;
    /// Where the data ends (for "file ends inside ..." errors).
    fn end_location(&self) -> Location;
}

struct AsciiSource<'a> {
    lines: std::iter::Enumerate<std::str::Lines<'a>>,
    first_line: usize,
    current: Option<(usize, std::str::SplitWhitespace<'a>)>,
    bytes_left: usize,
    last_line: usize,
}

impl<'a> AsciiSource<'a> {
    fn new(text: &'a str, first_line: usize) -> Self {
        Self {
            lines: text.lines().enumerate(),
            first_line,
            current: None,
            bytes_left: text.len(),
            last_line: first_line.saturating_sub(1) + text.lines().count(),
        }
    }

    fn next_token(&mut self) -> Option<(&'a str, usize)> {
        loop {
            if let Some((number, tokens)) = &mut self.current
                && let Some(token) = tokens.next()
            {
                self.bytes_left = self.bytes_left.saturating_sub(token.len() + 1);
                return Some((token, *number));
            }
            let (i, line) = self.lines.next()?;
            self.current = Some((self.first_line + i, line.split_whitespace()));
        }
    }
}

impl ValueSource for AsciiSource<'_> {
    fn next(&mut self, ty: Scalar) -> Result<Option<(f64, Location)>, Fail> {
        let Some((token, line)) = self.next_token() else {
            return Ok(None);
        };
        let at = Location::Line(line);
        let bad = || {
            (
                at,
                PlyErrorKind::BadNumber {
                    token: token.to_string(),
                    expected: ty.name(),
                },
            )
        };
        let value = match ty {
            Scalar::F32 => f64::from(token.parse::<f32>().map_err(|_| bad())?),
            Scalar::F64 => token.parse::<f64>().map_err(|_| bad())?,
            _ => {
                let v: i64 = token.parse().map_err(|_| bad())?;
                let (lo, hi) = ty.int_range();
                if v < lo || v > hi {
                    return Err(bad());
                }
                v as f64
            }
        };
        Ok(Some((value, at)))
    }

    fn bytes_left(&self) -> usize {
        self.bytes_left
    }

    /// One digit and one separator.
    fn min_value_len(&self, _ty: Scalar) -> usize {
        2
    }

    fn end_location(&self) -> Location {
        Location::Line(self.last_line.max(1))
    }
}

struct BinarySource<'a> {
    data: &'a [u8],
    pos: usize,
    base: u64,
    big_endian: bool,
}

impl BinarySource<'_> {
    fn take<const N: usize>(&mut self) -> Result<[u8; N], Fail> {
        let available = self.data.len().saturating_sub(self.pos);
        let at = Location::Byte(self.base + self.pos as u64);
        let chunk = self
            .data
            .get(self.pos..self.pos + N)
            .and_then(|s| <[u8; N]>::try_from(s).ok())
            .ok_or((
                at,
                PlyErrorKind::Truncated {
                    needed: N,
                    available,
                },
            ))?;
        self.pos += N;
        Ok(if self.big_endian {
            let mut le = chunk;
            le.reverse();
            le
        } else {
            chunk
        })
    }
}

impl ValueSource for BinarySource<'_> {
    fn next(&mut self, ty: Scalar) -> Result<Option<(f64, Location)>, Fail> {
        let at = Location::Byte(self.base + self.pos as u64);
        let value = match ty {
            Scalar::I8 => f64::from(i8::from_le_bytes(self.take()?)),
            Scalar::U8 => f64::from(u8::from_le_bytes(self.take()?)),
            Scalar::I16 => f64::from(i16::from_le_bytes(self.take()?)),
            Scalar::U16 => f64::from(u16::from_le_bytes(self.take()?)),
            Scalar::I32 => f64::from(i32::from_le_bytes(self.take()?)),
            Scalar::U32 => f64::from(u32::from_le_bytes(self.take()?)),
            Scalar::F32 => f64::from(f32::from_le_bytes(self.take()?)),
            Scalar::F64 => f64::from_le_bytes(self.take()?),
        };
        Ok(Some((value, at)))
    }

    fn bytes_left(&self) -> usize {
        self.data.len().saturating_sub(self.pos)
    }

    fn min_value_len(&self, ty: Scalar) -> usize {
        match ty {
            Scalar::I8 | Scalar::U8 => 1,
            Scalar::I16 | Scalar::U16 => 2,
            Scalar::I32 | Scalar::U32 | Scalar::F32 => 4,
            Scalar::F64 => 8,
        }
    }

    fn end_location(&self) -> Location {
        Location::Byte(self.base + self.data.len() as u64)
    }
}

/// What the reader does with an element's instances.
#[derive(Debug, Clone, Copy)]
enum Role {
    /// Vertex positions: the property indices of x, y, z.
    Vertex([usize; 3]),
    /// Faces: the property index of the vertex index list.
    Face(usize),
    Skip,
}

fn roles(header: &Header) -> Result<Vec<Role>, Fail> {
    let vertex_pos = header
        .elements
        .iter()
        .position(|e| e.name == "vertex")
        .ok_or((
            Location::Line(header.end_line),
            PlyErrorKind::MissingVertexElement,
        ))?;
    let face_pos = header.elements.iter().position(|e| e.name == "face");
    header
        .elements
        .iter()
        .enumerate()
        .map(|(i, element)| {
            if i == vertex_pos {
                vertex_role(element)
            } else if Some(i) == face_pos {
                face_role(element)
            } else {
                Ok(Role::Skip)
            }
        })
        .collect()
}

fn vertex_role(element: &Element) -> Result<Role, Fail> {
    let at = Location::Line(element.line);
    if element.count > u64::from(u32::MAX) {
        return Err((
            at,
            PlyErrorKind::TooManyVertices {
                count: element.count,
            },
        ));
    }
    let mut xyz = [0usize; 3];
    for (slot, axis) in xyz.iter_mut().zip(["x", "y", "z"]) {
        let (i, p) = element
            .properties
            .iter()
            .enumerate()
            .find(|(_, p)| p.name == axis)
            .ok_or_else(|| {
                (
                    at,
                    PlyErrorKind::MissingProperty {
                        element: element.name.clone(),
                        property: axis.to_string(),
                    },
                )
            })?;
        if !matches!(p.kind, PropKind::Scalar(_)) {
            return Err((
                at,
                PlyErrorKind::ListNotAllowed {
                    element: element.name.clone(),
                    property: axis.to_string(),
                },
            ));
        }
        *slot = i;
    }
    Ok(Role::Vertex(xyz))
}

fn face_role(element: &Element) -> Result<Role, Fail> {
    let at = Location::Line(element.line);
    let (i, p) = element
        .properties
        .iter()
        .enumerate()
        .find(|(_, p)| p.name == "vertex_indices" || p.name == "vertex_index")
        .ok_or_else(|| {
            (
                at,
                PlyErrorKind::MissingProperty {
                    element: element.name.clone(),
                    property: "vertex_indices".to_string(),
                },
            )
        })?;
    match p.kind {
        PropKind::Scalar(_) => Err((
            at,
            PlyErrorKind::ScalarFaceIndices {
                property: p.name.clone(),
            },
        )),
        PropKind::List { count, item } => match [count, item].into_iter().find(|t| !t.is_integer())
        {
            Some(t) => Err((
                at,
                PlyErrorKind::NonIntegerListType {
                    property: p.name.clone(),
                    type_name: t.name().to_string(),
                },
            )),
            None => Ok(Role::Face(i)),
        },
    }
}

/// Collects the mesh while walking the body.
struct Collector {
    mesh: Mesh,
    corners: Vec<u32>,
    /// The largest face index and the face's location, checked once all
    /// vertices are known (the vertex element may follow the faces).
    max_index: Option<(u32, Location)>,
}

fn read_body<S: ValueSource>(src: &mut S, header: &Header) -> Result<Mesh, Fail> {
    let roles = roles(header)?;
    let mut out = Collector {
        mesh: Mesh::default(),
        corners: Vec::new(),
        max_index: None,
    };
    for (element, role) in header.elements.iter().zip(&roles) {
        if element.properties.is_empty() {
            continue;
        }
        let capacity = usize::try_from(element.count)
            .unwrap_or(usize::MAX)
            .min(instances_that_fit(src, element));
        match role {
            Role::Vertex(_) => out.mesh.vertices.reserve(capacity),
            Role::Face(_) => out.mesh.faces.reserve(capacity),
            Role::Skip => {}
        }
        for instance in 0..element.count {
            read_instance(src, element, *role, instance, &mut out)?;
        }
    }
    if let Some((index, at)) = out.max_index
        && index as usize >= out.mesh.vertices.len()
    {
        return Err((
            at,
            PlyErrorKind::IndexOutOfRange {
                index: i64::from(index),
                vertex_count: out.mesh.vertices.len(),
            },
        ));
    }
    Ok(out.mesh)
}

/// The most instances of `element` the bytes left can hold: a header may declare counts the
/// body does not have, so reservations are sized from the bytes present, never from the count.
fn instances_that_fit<S: ValueSource>(src: &S, element: &Element) -> usize {
    let min_len: usize = element
        .properties
        .iter()
        .map(|p| match p.kind {
            PropKind::Scalar(ty) | PropKind::List { count: ty, .. } => src.min_value_len(ty),
        })
        .sum();
    src.bytes_left() / min_len.max(1)
}

/// Read one instance of an element, keeping what its role needs.
fn read_instance<S: ValueSource>(
    src: &mut S,
    element: &Element,
    role: Role,
    instance: u64,
    out: &mut Collector,
) -> Result<(), Fail> {
    let end = src.end_location();
    let ended = || {
        (
            end,
            PlyErrorKind::UnexpectedEnd {
                element: element.name.clone(),
                instance,
                count: element.count,
            },
        )
    };
    let mut xyz = [0f64; 3];
    let mut start: Option<Location> = None;
    out.corners.clear();
    for (pi, property) in element.properties.iter().enumerate() {
        match property.kind {
            PropKind::Scalar(ty) => {
                let (value, at) = src.next(ty)?.ok_or_else(ended)?;
                start.get_or_insert(at);
                if let Role::Vertex(axes) = role
                    && let Some(k) = axes.iter().position(|&a| a == pi)
                {
                    if !value.is_finite() {
                        return Err((at, PlyErrorKind::NonFiniteCoordinate { value }));
                    }
                    xyz[k] = value;
                }
            }
            PropKind::List { count, item } => {
                let (n, at) = src.next(count)?.ok_or_else(ended)?;
                start.get_or_insert(at);
                if n < 0.0 {
                    return Err((at, PlyErrorKind::NegativeListCount { count: n as i64 }));
                }
                let keep = matches!(role, Role::Face(fi) if fi == pi);
                for _ in 0..(n as u64) {
                    let (value, at) = src.next(item)?.ok_or_else(ended)?;
                    if keep {
                        let index = u32::try_from(value as i64).map_err(|_| {
                            (
                                at,
                                PlyErrorKind::IndexOutOfRange {
                                    index: value as i64,
                                    vertex_count: out.mesh.vertices.len(),
                                },
                            )
                        })?;
                        out.corners.push(index);
                    }
                }
            }
        }
    }
    let start = start.unwrap_or(end);
    match role {
        Role::Vertex(_) => out
            .mesh
            .vertices
            .push([xyz[0] as f32, xyz[1] as f32, xyz[2] as f32]),
        Role::Face(_) => {
            if out.corners.len() < 3 {
                return Err((
                    start,
                    PlyErrorKind::TooFewFaceVertices {
                        count: out.corners.len(),
                    },
                ));
            }
            if let Some(&m) = out.corners.iter().max()
                && out.max_index.is_none_or(|(prev, _)| m > prev)
            {
                out.max_index = Some((m, start));
            }
            fan_triangulate(&out.corners, &mut out.mesh.faces);
        }
        Role::Skip => {}
    }
    Ok(())
}

/// How to write a PLY file.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct PlyWriteOptions {
    pub encoding: PlyEncoding,
    /// `double` coordinates instead of `float`.
    pub double: bool,
}

/// Write a mesh as a PLY file.
pub fn write_ply(path: &Path, mesh: &Mesh, options: PlyWriteOptions) -> Result<(), WriteError> {
    let name = path.display().to_string();
    let bytes = ply_bytes(mesh, options).map_err(|problem| WriteError::InvalidMesh {
        file: name.clone(),
        problem,
    })?;
    std::fs::write(path, bytes).map_err(|error| WriteError::Io { file: name, error })
}

/// Write a mesh as PLY to any writer; `name` appears in error messages.
pub fn write_ply_to<W: Write>(
    mut writer: W,
    mesh: &Mesh,
    options: PlyWriteOptions,
    name: &str,
) -> Result<(), WriteError> {
    let bytes = ply_bytes(mesh, options).map_err(|problem| WriteError::InvalidMesh {
        file: name.to_string(),
        problem,
    })?;
    writer.write_all(&bytes).map_err(|error| WriteError::Io {
        file: name.to_string(),
        error,
    })
}

/// The bytes of a PLY file of the mesh.
pub fn ply_bytes(mesh: &Mesh, options: PlyWriteOptions) -> Result<Vec<u8>, MeshProblem> {
    check_mesh(mesh)?;
    let coord = if options.double { "double" } else { "float" };
    // `int` as CoMA writes it, unless ids could exceed its range.
    let index = if mesh.vertices.len() > i32::MAX as usize {
        "uint"
    } else {
        "int"
    };
    let mut out = format!(
        "ply\nformat {} 1.0\ncomment written by fc4dfs\nelement vertex {}\n\
         property {coord} x\nproperty {coord} y\nproperty {coord} z\n\
         element face {}\nproperty list uchar {index} vertex_indices\nend_header\n",
        options.encoding.as_str(),
        mesh.vertices.len(),
        mesh.faces.len(),
    )
    .into_bytes();
    match options.encoding {
        PlyEncoding::Ascii => write_ascii_body(&mut out, mesh, options.double),
        PlyEncoding::BinaryLittleEndian => write_binary_body(&mut out, mesh, options.double, false),
        PlyEncoding::BinaryBigEndian => write_binary_body(&mut out, mesh, options.double, true),
    }
    Ok(out)
}

fn write_ascii_body(out: &mut Vec<u8>, mesh: &Mesh, double: bool) {
    use std::fmt::Write as _;
    let mut text = String::with_capacity(mesh.vertices.len() * 32 + mesh.faces.len() * 20);
    for v in &mesh.vertices {
        // Writing into a String cannot fail.
        let _ = if double {
            writeln!(
                text,
                "{} {} {}",
                f64::from(v[0]),
                f64::from(v[1]),
                f64::from(v[2])
            )
        } else {
            writeln!(
                text,
                "{} {} {}",
                RoundTrip(v[0]),
                RoundTrip(v[1]),
                RoundTrip(v[2])
            )
        };
    }
    for f in &mesh.faces {
        let _ = writeln!(text, "3 {} {} {}", f[0], f[1], f[2]);
    }
    out.extend_from_slice(text.as_bytes());
}

fn write_binary_body(out: &mut Vec<u8>, mesh: &Mesh, double: bool, big_endian: bool) {
    let put = |out: &mut Vec<u8>, le: &[u8]| {
        if big_endian {
            out.extend(le.iter().rev());
        } else {
            out.extend_from_slice(le);
        }
    };
    for v in &mesh.vertices {
        for &c in v {
            if double {
                put(out, &f64::from(c).to_le_bytes());
            } else {
                put(out, &c.to_le_bytes());
            }
        }
    }
    for f in &mesh.faces {
        out.push(3);
        for &i in f {
            put(out, &i.to_le_bytes());
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn err(bytes: &[u8]) -> (Location, PlyErrorKind) {
        match parse_ply(bytes, "t.ply") {
            Err(PlyError::Parse { at, kind, .. }) => (at, kind),
            other => panic!("expected a parse error, got {other:?}"),
        }
    }

    fn err_kind(bytes: &[u8]) -> PlyErrorKind {
        err(bytes).1
    }

    /// An ASCII triangle file with `decl` in place of the element declarations.
    fn ascii(decl: &str, body: &str) -> Vec<u8> {
        format!("ply\nformat ascii 1.0\n{decl}end_header\n{body}").into_bytes()
    }

    const XYZ: &str = "element vertex 3\nproperty float x\nproperty float y\nproperty float z\n";
    const FACE: &str = "element face 1\nproperty list uchar int vertex_indices\n";
    const TRI_BODY: &str = "0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n";

    fn sample_mesh() -> Mesh {
        Mesh::new(
            vec![
                [0.1, -0.0, 1.0 / 3.0],
                [f32::MAX, f32::MIN_POSITIVE, -2.5e-5],
                [123456.79, 7.0, -1e-30],
                [3.0, 4.0, 5.0],
            ],
            vec![[0, 1, 2], [2, 3, 0]],
        )
    }

    fn assert_same_bits(a: &Mesh, b: &Mesh) {
        assert_eq!(a.faces, b.faces);
        assert_eq!(a.vertices.len(), b.vertices.len());
        for (u, v) in a.vertices.iter().zip(&b.vertices) {
            for k in 0..3 {
                assert_eq!(u[k].to_bits(), v[k].to_bits(), "{u:?} vs {v:?}");
            }
        }
    }

    #[test]
    fn round_trips_every_encoding_float_and_double() {
        let mesh = sample_mesh();
        for encoding in [
            PlyEncoding::Ascii,
            PlyEncoding::BinaryLittleEndian,
            PlyEncoding::BinaryBigEndian,
        ] {
            for double in [false, true] {
                let options = PlyWriteOptions { encoding, double };
                let bytes = ply_bytes(&mesh, options).unwrap();
                let text = String::from_utf8_lossy(&bytes);
                assert!(text.contains(encoding.as_str()));
                assert!(text.contains(if double { "double x" } else { "float x" }));
                let back = parse_ply(&bytes, "rt.ply").unwrap();
                assert_same_bits(&mesh, &back);
            }
        }
    }

    #[test]
    fn binary_sizes_match_the_declared_layout() {
        let mesh = sample_mesh();
        let float = ply_bytes(&mesh, PlyWriteOptions::default()).unwrap();
        let double = ply_bytes(
            &mesh,
            PlyWriteOptions {
                double: true,
                ..Default::default()
            },
        )
        .unwrap();
        let body = |b: &[u8]| {
            let end = b"end_header\n";
            let at = b.windows(end.len()).position(|w| w == end).unwrap();
            b.len() - at - end.len()
        };
        assert_eq!(body(&float), 4 * 12 + 2 * 13);
        assert_eq!(body(&double), 4 * 24 + 2 * 13);
    }

    #[test]
    fn file_and_reader_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("m.ply");
        write_ply(&path, &sample_mesh(), PlyWriteOptions::default()).unwrap();
        assert_same_bits(&read_ply(&path).unwrap(), &sample_mesh());
        let mut buf = Vec::new();
        write_ply_to(&mut buf, &sample_mesh(), PlyWriteOptions::default(), "buf").unwrap();
        assert_same_bits(
            &read_ply_from(buf.as_slice(), "buf").unwrap(),
            &sample_mesh(),
        );
    }

    #[test]
    fn ascii_skips_other_properties_and_elements_and_triangulates() {
        let decl = "comment by hand\nobj_info nothing\n\
                    element vertex 5\nproperty float x\nproperty float y\nproperty double z\n\
                    property float nx\nproperty uchar red\nproperty list uchar int tags\n\
                    element edge 1\nproperty int vertex1\nproperty int vertex2\n\
                    element face 2\nproperty uchar flags\nproperty list ushort uint vertex_index\n";
        let body = "0 0 0 0.5 255 0\n1 0 0 0.5 1 2 7 8\n1 1 0.25 0 0 0\n0 1 0 0 0 1 9\r\n\
                    0.5 2 -1 0 3 0\n0 4\n7 4 0 1 2 3\n0 3 2 3 4\n";
        let mesh = parse_ply(&ascii(decl, body), "a.ply").unwrap();
        assert_eq!(mesh.vertices.len(), 5);
        assert_eq!(mesh.vertices[2], [1.0, 1.0, 0.25]);
        assert_eq!(mesh.vertices[4], [0.5, 2.0, -1.0]);
        assert_eq!(mesh.faces, vec![[0, 1, 2], [0, 2, 3], [2, 3, 4]]);
    }

    #[test]
    fn values_may_be_spread_over_lines() {
        let body = "0 0\n0 1 0 0 0\n1\n0 3 0 1\n2\n";
        let mesh = parse_ply(&ascii(&format!("{XYZ}{FACE}"), body), "a.ply").unwrap();
        assert_eq!(
            mesh.vertices,
            vec![[0., 0., 0.], [1., 0., 0.], [0., 1., 0.]]
        );
        assert_eq!(mesh.faces, vec![[0, 1, 2]]);
    }

    /// Binary body writer for hand-made fixtures.
    struct Bin {
        out: Vec<u8>,
        big: bool,
    }

    impl Bin {
        fn put(&mut self, le: &[u8]) -> &mut Self {
            if self.big {
                self.out.extend(le.iter().rev());
            } else {
                self.out.extend_from_slice(le);
            }
            self
        }
    }

    fn mixed_binary(big: bool) -> Vec<u8> {
        let format = if big {
            "binary_big_endian"
        } else {
            "binary_little_endian"
        };
        let header = format!(
            "ply\r\nformat {format} 1.0\r\n\
             element material 2\r\nproperty list uchar double rgb\r\nproperty short id\r\n\
             element vertex 4\r\nproperty char a\r\nproperty float x\r\nproperty double y\r\n\
             property short b\r\nproperty float z\r\nproperty list uchar ushort extra\r\n\
             element face 2\r\nproperty int flags\r\nproperty list int uint vertex_indices\r\n\
             element trailer 1\r\nproperty uint magic\r\nend_header\r\n"
        );
        let mut b = Bin {
            out: header.into_bytes(),
            big,
        };
        b.put(&[2])
            .put(&1.0f64.to_le_bytes())
            .put(&2.0f64.to_le_bytes());
        b.put(&7i16.to_le_bytes());
        b.put(&[0]).put(&(-3i16).to_le_bytes());
        let verts = [
            [0.5f32, 0.0, 1.0],
            [1.0, 0.0, 2.0],
            [1.0, 1.0, 3.0],
            [0.0, 1.0, 4.0],
        ];
        for (i, v) in verts.iter().enumerate() {
            b.put(&[i as u8]).put(&v[0].to_le_bytes());
            b.put(&f64::from(v[1]).to_le_bytes())
                .put(&(-1i16).to_le_bytes());
            b.put(&v[2].to_le_bytes()).put(&[i as u8]);
            for k in 0..i {
                b.put(&(k as u16).to_le_bytes());
            }
        }
        b.put(&9i32.to_le_bytes()).put(&4i32.to_le_bytes());
        for id in [0u32, 1, 2, 3] {
            b.put(&id.to_le_bytes());
        }
        b.put(&0i32.to_le_bytes()).put(&3i32.to_le_bytes());
        for id in [3u32, 2, 1] {
            b.put(&id.to_le_bytes());
        }
        b.put(&0xdead_beefu32.to_le_bytes());
        b.out
    }

    #[test]
    fn binary_skips_mixed_type_properties_in_both_byte_orders() {
        for big in [false, true] {
            let mesh = parse_ply(&mixed_binary(big), "b.ply").unwrap();
            assert_eq!(
                mesh.vertices,
                vec![
                    [0.5, 0.0, 1.0],
                    [1.0, 0.0, 2.0],
                    [1.0, 1.0, 3.0],
                    [0.0, 1.0, 4.0]
                ],
                "big endian: {big}"
            );
            assert_eq!(mesh.faces, vec![[0, 1, 2], [0, 2, 3], [3, 2, 1]]);
        }
    }

    #[test]
    fn truncated_binary_names_the_byte_offset() {
        let full = mixed_binary(false);
        // Cut inside the last face's second index (4 bytes magic + 4 + 2 into ids).
        let cut = full.len() - 4 - 6;
        let (at, kind) = err(&full[..cut]);
        assert_eq!(at, Location::Byte((full.len() - 4 - 8) as u64));
        assert_eq!(
            kind,
            PlyErrorKind::Truncated {
                needed: 4,
                available: 2
            }
        );
        let (at, kind) = err(&full[..full.len() - 4]);
        assert_eq!(at, Location::Byte((full.len() - 4) as u64));
        assert!(matches!(kind, PlyErrorKind::Truncated { available: 0, .. }));
    }

    #[test]
    fn header_errors() {
        assert_eq!(err(b""), (Location::Line(1), PlyErrorKind::NotPly));
        assert_eq!(err_kind(b"plyx\nformat ascii 1.0\n"), PlyErrorKind::NotPly);
        assert_eq!(
            err(format!("ply\n{XYZ}end_header\n").as_bytes()),
            (Location::Line(6), PlyErrorKind::MissingFormat)
        );
        assert_eq!(
            err(b"ply\nformat binary_middle_endian 1.0\nend_header\n"),
            (
                Location::Line(2),
                PlyErrorKind::UnknownFormat {
                    format: "binary_middle_endian".into()
                }
            )
        );
        assert_eq!(
            err_kind(b"ply\nformat ascii 2.0\nend_header\n"),
            PlyErrorKind::UnsupportedVersion {
                version: "2.0".into()
            }
        );
        assert_eq!(
            err(&ascii("element vertex\n", "")),
            (
                Location::Line(3),
                PlyErrorKind::BadHeaderLine {
                    line: "element vertex".into()
                }
            )
        );
        for bad in [
            "property float\n",
            "property list uchar int\n",
            "bogus line\n",
        ] {
            let kind = err_kind(&ascii(&format!("{XYZ}{bad}"), ""));
            assert!(matches!(kind, PlyErrorKind::BadHeaderLine { .. }), "{bad}");
        }
        assert_eq!(
            err_kind(b"ply\nformat ascii 1.0\nformat ascii 1.0\nend_header\n"),
            PlyErrorKind::BadHeaderLine {
                line: "format ascii 1.0".into()
            }
        );
        assert_eq!(
            err(&ascii("element vertex 1\nproperty float128 x\n", "")),
            (
                Location::Line(4),
                PlyErrorKind::UnknownType {
                    name: "float128".into()
                }
            )
        );
        assert_eq!(
            err_kind(&ascii(
                "element vertex 1\nproperty list uchar bigint l\n",
                ""
            )),
            PlyErrorKind::UnknownType {
                name: "bigint".into()
            }
        );
        for count in ["-3", "many", "1.5"] {
            assert_eq!(
                err_kind(&ascii(&format!("element vertex {count}\n"), "")),
                PlyErrorKind::BadElementCount {
                    token: count.into()
                }
            );
        }
        assert_eq!(
            err(&ascii("property float x\n", "")),
            (Location::Line(3), PlyErrorKind::PropertyOutsideElement)
        );
        assert_eq!(
            err(format!("ply\nformat ascii 1.0\n{XYZ}").as_bytes()),
            (Location::Line(6), PlyErrorKind::MissingEndHeader)
        );
    }

    #[test]
    fn element_declaration_errors() {
        assert_eq!(
            err(&ascii(FACE, "3 0 1 2\n")),
            (Location::Line(5), PlyErrorKind::MissingVertexElement)
        );
        let no_z = "element vertex 3\nproperty float x\nproperty float y\n";
        assert_eq!(
            err(&ascii(&format!("{no_z}{FACE}"), TRI_BODY)),
            (
                Location::Line(3),
                PlyErrorKind::MissingProperty {
                    element: "vertex".into(),
                    property: "z".into()
                }
            )
        );
        assert_eq!(
            err(&ascii(
                &format!("{XYZ}element face 1\nproperty int flags\n"),
                ""
            )),
            (
                Location::Line(7),
                PlyErrorKind::MissingProperty {
                    element: "face".into(),
                    property: "vertex_indices".into()
                }
            )
        );
        let list_x =
            "element vertex 1\nproperty list uchar float x\nproperty float y\nproperty float z\n";
        assert_eq!(
            err_kind(&ascii(list_x, "")),
            PlyErrorKind::ListNotAllowed {
                element: "vertex".into(),
                property: "x".into()
            }
        );
        assert_eq!(
            err_kind(&ascii(
                &format!("{XYZ}element face 1\nproperty int vertex_indices\n"),
                ""
            )),
            PlyErrorKind::ScalarFaceIndices {
                property: "vertex_indices".into()
            }
        );
        let float_ids = format!("{XYZ}element face 1\nproperty list uchar float vertex_indices\n");
        assert_eq!(
            err_kind(&ascii(&float_ids, "")),
            PlyErrorKind::NonIntegerListType {
                property: "vertex_indices".into(),
                type_name: "float".into()
            }
        );
        let float_count = format!("{XYZ}element face 1\nproperty list float int vertex_indices\n");
        assert!(matches!(
            err_kind(&ascii(&float_count, "")),
            PlyErrorKind::NonIntegerListType { .. }
        ));
        let huge =
            "element vertex 5000000000\nproperty float x\nproperty float y\nproperty float z\n";
        assert_eq!(
            err_kind(&ascii(huge, "")),
            PlyErrorKind::TooManyVertices {
                count: 5_000_000_000
            }
        );
    }

    #[test]
    fn ascii_value_errors_name_the_line() {
        let decl = format!("{XYZ}{FACE}");
        // Header is 9 lines, so body line k is file line 9 + k.
        assert_eq!(
            err(&ascii(&decl, "0 0 0\n1 x 0\n0 1 0\n3 0 1 2\n")),
            (
                Location::Line(11),
                PlyErrorKind::BadNumber {
                    token: "x".into(),
                    expected: "float"
                }
            )
        );
        assert_eq!(
            err(&ascii(&decl, "0 0 0\n1 0 0\n0 1 0\n300 0 1 2\n")),
            (
                Location::Line(13),
                PlyErrorKind::BadNumber {
                    token: "300".into(),
                    expected: "uchar"
                }
            )
        );
        assert!(matches!(
            err(&ascii(&decl, "0 0 0\n1 0 0\n0 nan 0\n3 0 1 2\n")),
            (Location::Line(12), PlyErrorKind::NonFiniteCoordinate { .. })
        ));
        assert_eq!(
            err(&ascii(&decl, "0 0 0\n1 0 0\n0 1 0\n3 0 1\n")),
            (
                Location::Line(13),
                PlyErrorKind::UnexpectedEnd {
                    element: "face".into(),
                    instance: 0,
                    count: 1
                }
            )
        );
        assert!(matches!(
            err(&ascii(&decl, "0 0 0\n1 0 0\n")),
            (
                Location::Line(11),
                PlyErrorKind::UnexpectedEnd { instance: 2, .. }
            )
        ));
        assert_eq!(
            err(&ascii(&decl, "0 0 0\n1 0 0\n0 1 0\n2 0 1\n")),
            (
                Location::Line(13),
                PlyErrorKind::TooFewFaceVertices { count: 2 }
            )
        );
    }

    #[test]
    fn face_index_errors() {
        let decl = format!("{XYZ}element face 2\nproperty list char int vertex_indices\n");
        assert_eq!(
            err(&ascii(&decl, "0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n3 0 1 3\n")),
            (
                Location::Line(14),
                PlyErrorKind::IndexOutOfRange {
                    index: 3,
                    vertex_count: 3
                }
            )
        );
        assert_eq!(
            err(&ascii(&decl, "0 0 0\n1 0 0\n0 1 0\n3 0 -1 2\n3 0 1 2\n")),
            (
                Location::Line(13),
                PlyErrorKind::IndexOutOfRange {
                    index: -1,
                    vertex_count: 3
                }
            )
        );
        assert_eq!(
            err(&ascii(&decl, "0 0 0\n1 0 0\n0 1 0\n-1\n3 0 1 2\n")),
            (
                Location::Line(13),
                PlyErrorKind::NegativeListCount { count: -1 }
            )
        );
        // Faces before vertices: the index is checked once the vertices are read.
        let faces_first = format!("element face 1\nproperty list uchar int vertex_indices\n{XYZ}");
        assert!(matches!(
            err(&ascii(&faces_first, "3 0 1 5\n0 0 0\n1 0 0\n0 1 0\n")),
            (
                Location::Line(10),
                PlyErrorKind::IndexOutOfRange { index: 5, .. }
            )
        ));
        let ok = parse_ply(&ascii(&faces_first, "3 2 1 0\n0 0 0\n1 0 0\n0 1 0\n"), "f").unwrap();
        assert_eq!(ok.faces, vec![[2, 1, 0]]);
    }

    #[test]
    fn binary_value_errors_name_the_byte_offset() {
        let mut mesh = sample_mesh();
        let bytes = ply_bytes(&mesh, PlyWriteOptions::default()).unwrap();
        let body = bytes.len() - 4 * 12 - 2 * 13;
        // Second face's third index set to 4 (out of range).
        let mut bad = bytes.clone();
        let last = bad.len() - 4;
        bad[last..].copy_from_slice(&4i32.to_le_bytes());
        assert_eq!(
            err(&bad),
            (
                Location::Byte((body + 4 * 12 + 13) as u64),
                PlyErrorKind::IndexOutOfRange {
                    index: 4,
                    vertex_count: 4
                }
            )
        );
        // A NaN coordinate (vertex 1, y).
        let mut bad = bytes.clone();
        let at = body + 12 + 4;
        bad[at..at + 4].copy_from_slice(&f32::NAN.to_le_bytes());
        assert!(matches!(
            err(&bad),
            (Location::Byte(b), PlyErrorKind::NonFiniteCoordinate { .. }) if b == at as u64
        ));
        // A two-vertex face.
        let mut bad = bytes.clone();
        bad[body + 4 * 12] = 2;
        assert!(matches!(
            err(&bad),
            (
                Location::Byte(_),
                PlyErrorKind::TooFewFaceVertices { count: 2 }
            )
        ));
        mesh.faces.clear();
        assert!(
            parse_ply(&ply_bytes(&mesh, PlyWriteOptions::default()).unwrap(), "n")
                .unwrap()
                .faces
                .is_empty()
        );
    }

    #[test]
    fn error_message_names_file_and_location() {
        let e = parse_ply(
            &ascii(&format!("{XYZ}{FACE}"), "0 0 0\n1 q 0\n"),
            "dir/m.ply",
        )
        .unwrap_err();
        assert_eq!(e.to_string(), "dir/m.ply: line 11: bad float value `q`");
        let e = read_ply(Path::new("/nonexistent/m.ply")).unwrap_err();
        assert!(matches!(e, PlyError::Io { .. }));
    }

    #[test]
    fn truncated_or_corrupted_files_never_panic() {
        let ascii_cube = include_bytes!("../../tests/fixtures/mesh/cube_ascii.ply").to_vec();
        for file in [mixed_binary(false), mixed_binary(true), ascii_cube] {
            for cut in 0..file.len() {
                let _ = parse_ply(&file[..cut], "cut.ply");
            }
            for at in 0..file.len() {
                for byte in [0x00, 0x20, 0x39, 0x7f, 0xff] {
                    let mut bad = file.clone();
                    bad[at] = byte;
                    let _ = parse_ply(&bad, "bad.ply");
                }
            }
            assert!(parse_ply(&file, "ok.ply").is_ok());
        }
    }

    #[test]
    fn vertex_only_file_reads_as_points() {
        let mesh = parse_ply(&ascii(XYZ, "0 0 0\n1 0 0\n0 1 0\n"), "p.ply").unwrap();
        assert_eq!(mesh.vertices.len(), 3);
        assert!(mesh.faces.is_empty());
    }
}
