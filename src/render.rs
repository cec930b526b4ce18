//! Preview images of meshes and sequences: a small CPU z-buffer rasteriser.
//!
//! The view is orthographic from the front: the camera looks down -z onto
//! the mesh's +z side, x to the right and y up (the ICT face looks toward +z).
//! Surfaces are Lambert-shaded with smooth per-vertex normals, lit from the
//! front-upper-left, optionally with per-vertex colours (error heatmaps, see
//! [`heat_color`]). A contact sheet lays frames out in a row and sequences as
//! rows; every cell of a row shares one framing, so motion stays visible.

use crate::mesh::Mesh;
use image::{Rgb, RgbImage};
use std::path::{Path, PathBuf};

/// Background colour of every image.
pub const BACKGROUND: [u8; 3] = [24, 26, 30];
/// Surface colour when no per-vertex colours are given (light clay).
pub const BASE_COLOR: [u8; 3] = [222, 206, 190];
/// Colour of the lines between sheet cells.
const GRID_COLOR: [u8; 3] = [58, 60, 68];
/// Colour of label text.
const LABEL_COLOR: [u8; 3] = [235, 235, 235];
/// Direction toward the light: front (+z), upper (+y), left (-x).
const LIGHT_DIR: [f32; 3] = [-0.45, 0.55, 1.0];
/// Share of the light that reaches every surface regardless of its normal.
const AMBIENT: f32 = 0.16;
/// Empty border around the framed bounds, as a share of the cell.
const MARGIN: f32 = 0.06;
/// Largest image side accepted, in pixels.
const MAX_SIDE: u64 = 1 << 16;
/// Largest image accepted, in pixels.
const MAX_PIXELS: u64 = 1 << 27;

/// Why an image cannot be rendered or saved.
#[derive(Debug, thiserror::Error)]
pub enum RenderError {
    #[error("{got} vertex colours given for {expected} vertices")]
    ColorCount { expected: usize, got: usize },
    #[error("face {face} uses vertex {index}, but the mesh has {vertex_count} vertices")]
    FaceIndexOutOfRange {
        face: usize,
        index: u32,
        vertex_count: usize,
    },
    #[error("image size must be positive (got {width} x {height})")]
    ZeroSize { width: u32, height: u32 },
    #[error("image of {width} x {height} pixels is too large")]
    TooLarge { width: u64, height: u64 },
    #[error("{labels} labels given for {rows} rows")]
    LabelCount { rows: usize, labels: usize },
    #[error("nothing to render: the sheet has no cells")]
    EmptySheet,
    #[error("cannot write {path}: {error}")]
    Save {
        path: PathBuf,
        error: image::ImageError,
    },
}

/// Something to draw: positions, triangles and optional per-vertex colours.
#[derive(Debug, Clone, Copy)]
pub struct Surface<'a> {
    pub vertices: &'a [[f32; 3]],
    pub faces: &'a [[u32; 3]],
    pub colors: Option<&'a [[u8; 3]]>,
}

impl<'a> Surface<'a> {
    /// A mesh in the base colour.
    pub fn of(mesh: &'a Mesh) -> Self {
        Self {
            vertices: &mesh.vertices,
            faces: &mesh.faces,
            colors: None,
        }
    }

    /// A mesh with one colour per vertex.
    pub fn colored(mesh: &'a Mesh, colors: &'a [[u8; 3]]) -> Self {
        Self {
            colors: Some(colors),
            ..Self::of(mesh)
        }
    }

    fn validate(&self) -> Result<(), RenderError> {
        let vertex_count = self.vertices.len();
        if let Some(colors) = self.colors
            && colors.len() != vertex_count
        {
            return Err(RenderError::ColorCount {
                expected: vertex_count,
                got: colors.len(),
            });
        }
        for (face, tri) in self.faces.iter().enumerate() {
            if let Some(&index) = tri.iter().find(|&&i| i as usize >= vertex_count) {
                return Err(RenderError::FaceIndexOutOfRange {
                    face,
                    index,
                    vertex_count,
                });
            }
        }
        Ok(())
    }
}

/// An axis-aligned rectangle in the image plane (world x, y).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Bounds {
    pub min: [f32; 2],
    pub max: [f32; 2],
}

impl Bounds {
    /// The bounds of the finite vertices, `None` if there are none.
    pub fn of_vertices(vertices: &[[f32; 3]]) -> Option<Self> {
        let mut finite = vertices.iter().filter(|v| v.iter().all(|c| c.is_finite()));
        let first = finite.next()?;
        let start = Self {
            min: [first[0], first[1]],
            max: [first[0], first[1]],
        };
        Some(finite.fold(start, |b, v| Self {
            min: [b.min[0].min(v[0]), b.min[1].min(v[1])],
            max: [b.max[0].max(v[0]), b.max[1].max(v[1])],
        }))
    }

    /// The smallest bounds holding both.
    pub fn union(self, other: Self) -> Self {
        Self {
            min: [self.min[0].min(other.min[0]), self.min[1].min(other.min[1])],
            max: [self.max[0].max(other.max[0]), self.max[1].max(other.max[1])],
        }
    }
}

/// An orthographic framing: world (x, y) to pixel coordinates of a viewport.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct View {
    /// The world point at the viewport's centre.
    pub center: [f32; 2],
    /// Pixels per world unit.
    pub scale: f32,
    pub width: u32,
    pub height: u32,
}

impl View {
    /// A view of a `width` x `height` viewport showing all of `bounds`, centred,
    /// with a small margin.
    pub fn fit(bounds: Bounds, width: u32, height: u32) -> Self {
        let extent_x = (bounds.max[0] - bounds.min[0]).max(f32::MIN_POSITIVE);
        let extent_y = (bounds.max[1] - bounds.min[1]).max(f32::MIN_POSITIVE);
        let usable = 1.0 - 2.0 * MARGIN;
        let scale = (usable * width as f32 / extent_x).min(usable * height as f32 / extent_y);
        Self {
            center: [
                0.5 * (bounds.min[0] + bounds.max[0]),
                0.5 * (bounds.min[1] + bounds.max[1]),
            ],
            scale: if scale.is_finite() { scale } else { 1.0 },
            width,
            height,
        }
    }

    /// Pixel coordinates (x right, y down) of a world point; z passes through.
    pub fn project(&self, v: [f32; 3]) -> [f32; 3] {
        [
            (v[0] - self.center[0]) * self.scale + 0.5 * self.width as f32,
            0.5 * self.height as f32 - (v[1] - self.center[1]) * self.scale,
            v[2],
        ]
    }
}

/// Smooth per-vertex normals: area-weighted sums of the adjacent triangles'
/// normals, normalised (zero for vertices on no triangle). Faces must be valid.
pub fn vertex_normals(vertices: &[[f32; 3]], faces: &[[u32; 3]]) -> Vec<[f32; 3]> {
    let mut normals = vec![[0f32; 3]; vertices.len()];
    for tri in faces {
        let [Some(a), Some(b), Some(c)] = tri.map(|i| vertices.get(i as usize)) else {
            continue;
        };
        let n = cross(sub(*b, *a), sub(*c, *a));
        for &i in tri {
            if let Some(acc) = normals.get_mut(i as usize) {
                *acc = add(*acc, n);
            }
        }
    }
    for n in &mut normals {
        *n = normalize(*n);
    }
    normals
}

fn sub(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

fn add(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}

fn dot(a: [f32; 3], b: [f32; 3]) -> f32 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn cross(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

fn normalize(v: [f32; 3]) -> [f32; 3] {
    let len = dot(v, v).sqrt();
    if len > 0.0 && len.is_finite() {
        [v[0] / len, v[1] / len, v[2] / len]
    } else {
        [0.0; 3]
    }
}

/// The "jet" colormap: dark blue at 0 (low), through cyan, green and yellow,
/// to dark red at 1 (high). `t` is clamped to [0, 1]; NaN maps to 0.
pub fn heat_color(t: f32) -> [u8; 3] {
    let t = if t.is_nan() { 0.0 } else { t.clamp(0.0, 1.0) };
    let channel = |center: f32| {
        let v = (1.5 - (4.0 * t - center).abs()).clamp(0.0, 1.0);
        (v * 255.0).round() as u8
    };
    [channel(3.0), channel(2.0), channel(1.0)]
}

fn check_size(width: u64, height: u64) -> Result<(), RenderError> {
    if width == 0 || height == 0 {
        return Err(RenderError::ZeroSize {
            width: width.min(u64::from(u32::MAX)) as u32,
            height: height.min(u64::from(u32::MAX)) as u32,
        });
    }
    if width > MAX_SIDE || height > MAX_SIDE || width * height > MAX_PIXELS {
        return Err(RenderError::TooLarge { width, height });
    }
    Ok(())
}

fn blank(width: u32, height: u32) -> Result<RgbImage, RenderError> {
    check_size(width.into(), height.into())?;
    Ok(RgbImage::from_pixel(width, height, Rgb(BACKGROUND)))
}

/// A front view of a mesh, framed to fit, in the base colour.
pub fn render_mesh(mesh: &Mesh, width: u32, height: u32) -> Result<RgbImage, RenderError> {
    render_surface(Surface::of(mesh), width, height)
}

/// A front view of a mesh, framed to fit, with one colour per vertex.
pub fn render_colored(
    mesh: &Mesh,
    colors: &[[u8; 3]],
    width: u32,
    height: u32,
) -> Result<RgbImage, RenderError> {
    render_surface(Surface::colored(mesh, colors), width, height)
}

/// A front view of a surface, framed to fit.
pub fn render_surface(
    surface: Surface<'_>,
    width: u32,
    height: u32,
) -> Result<RgbImage, RenderError> {
    let mut image = blank(width, height)?;
    if let Some(bounds) = Bounds::of_vertices(surface.vertices) {
        draw(
            &mut image,
            [0, 0],
            &View::fit(bounds, width, height),
            surface,
        )?;
    }
    Ok(image)
}

/// Draw a surface into the viewport of `image` whose top-left pixel is
/// `origin`, as framed by `view`. Pixels outside the image are clipped. The
/// depth buffer belongs to this call: draw what must occlude as one surface.
pub fn draw(
    image: &mut RgbImage,
    origin: [u32; 2],
    view: &View,
    surface: Surface<'_>,
) -> Result<(), RenderError> {
    surface.validate()?;
    check_size(view.width.into(), view.height.into())?;
    let normals = vertex_normals(surface.vertices, surface.faces);
    let projected: Vec<[f32; 3]> = surface.vertices.iter().map(|&v| view.project(v)).collect();
    let mut target = Target {
        image,
        origin,
        width: view.width,
        height: view.height,
        depth: vec![f32::NEG_INFINITY; view.width as usize * view.height as usize],
        light: normalize(LIGHT_DIR),
    };
    for tri in surface.faces {
        target.triangle(tri.map(|i| {
            let i = i as usize;
            Corner {
                p: projected.get(i).copied().unwrap_or([f32::NAN; 3]),
                n: normals.get(i).copied().unwrap_or([0.0; 3]),
                c: color_of(surface.colors, i),
            }
        }));
    }
    Ok(())
}

fn color_of(colors: Option<&[[u8; 3]]>, i: usize) -> [f32; 3] {
    let c = colors.and_then(|c| c.get(i)).copied().unwrap_or(BASE_COLOR);
    c.map(f32::from)
}

/// One projected triangle corner: pixel position and depth, normal, colour.
#[derive(Debug, Clone, Copy)]
struct Corner {
    p: [f32; 3],
    n: [f32; 3],
    c: [f32; 3],
}

/// A viewport of an image with its depth buffer.
struct Target<'i> {
    image: &'i mut RgbImage,
    origin: [u32; 2],
    width: u32,
    height: u32,
    depth: Vec<f32>,
    light: [f32; 3],
}

/// Twice the signed area of (a, b, p): positive when p is left of a->b.
fn edge(a: [f32; 3], b: [f32; 3], p: [f32; 2]) -> f32 {
    (b[0] - a[0]) * (p[1] - a[1]) - (b[1] - a[1]) * (p[0] - a[0])
}

impl Target<'_> {
    /// Rasterise one triangle: every pixel whose centre lies inside (or on an
    /// edge) and in front of what is already drawn.
    fn triangle(&mut self, [a, b, c]: [Corner; 3]) {
        let area = edge(a.p, b.p, [c.p[0], c.p[1]]);
        if !area.is_finite() || area.abs() < 1e-12 {
            return;
        }
        let xs = [a.p[0], b.p[0], c.p[0]];
        let ys = [a.p[1], b.p[1], c.p[1]];
        let x0 = xs
            .iter()
            .fold(f32::INFINITY, |m, &v| m.min(v))
            .floor()
            .max(0.0);
        let x1 = xs.iter().fold(f32::NEG_INFINITY, |m, &v| m.max(v)).ceil();
        let y0 = ys
            .iter()
            .fold(f32::INFINITY, |m, &v| m.min(v))
            .floor()
            .max(0.0);
        let y1 = ys.iter().fold(f32::NEG_INFINITY, |m, &v| m.max(v)).ceil();
        let x1 = x1.min(self.width as f32 - 1.0);
        let y1 = y1.min(self.height as f32 - 1.0);
        if x1 < x0 || y1 < y0 {
            return;
        }
        for py in y0 as u32..=y1 as u32 {
            for px in x0 as u32..=x1 as u32 {
                let center = [px as f32 + 0.5, py as f32 + 0.5];
                let w = [
                    edge(b.p, c.p, center) / area,
                    edge(c.p, a.p, center) / area,
                    edge(a.p, b.p, center) / area,
                ];
                if w.iter().all(|&x| x >= 0.0) {
                    self.fragment(px, py, w, [a, b, c]);
                }
            }
        }
    }

    /// Depth-test and shade one covered pixel with barycentric weights `w`.
    fn fragment(&mut self, px: u32, py: u32, w: [f32; 3], corners: [Corner; 3]) {
        let z = w[0] * corners[0].p[2] + w[1] * corners[1].p[2] + w[2] * corners[2].p[2];
        let Some(slot) = self
            .depth
            .get_mut(py as usize * self.width as usize + px as usize)
        else {
            return;
        };
        if z <= *slot {
            return;
        }
        *slot = z;
        let mix = |f: fn(&Corner) -> [f32; 3]| {
            let [p, q, r] = corners.map(|c| f(&c));
            [0, 1, 2].map(|k| w[0] * p[k] + w[1] * q[k] + w[2] * r[k])
        };
        let mut n = normalize(mix(|c| c.n));
        if n[2] < 0.0 {
            // Two-sided: a surface seen from behind is lit as if it faced us.
            n = n.map(|x| -x);
        }
        let shade = AMBIENT + (1.0 - AMBIENT) * dot(n, self.light).max(0.0);
        let color = mix(|c| c.c).map(|v| (v * shade).round().clamp(0.0, 255.0) as u8);
        let (x, y) = (self.origin[0] + px, self.origin[1] + py);
        if x < self.image.width() && y < self.image.height() {
            self.image.put_pixel(x, y, Rgb(color));
        }
    }
}

/// One row of a contact sheet: an optional label and its cells, all framed
/// by the row's common bounds.
#[derive(Debug, Clone, Default)]
pub struct SheetRow<'a> {
    pub label: Option<String>,
    pub cells: Vec<Surface<'a>>,
}

/// A sequence of frames that share one triangulation, for [`sheet_from_sequences`].
#[derive(Debug, Clone, Copy)]
pub struct Sequence<'a> {
    pub label: Option<&'a str>,
    pub faces: &'a [[u32; 3]],
    pub frames: &'a [Vec<[f32; 3]>],
    /// Optional per-frame, per-vertex colours (same length as `frames`).
    pub colors: Option<&'a [Vec<[u8; 3]>]>,
}

/// A contact sheet of meshes: one row per entry of `rows`, frames left to
/// right, square cells of `cell_px`. `labels`, if given, names each row.
pub fn render_sheet(
    rows: &[Vec<Mesh>],
    cell_px: u32,
    labels: Option<&[String]>,
) -> Result<RgbImage, RenderError> {
    if let Some(labels) = labels
        && labels.len() != rows.len()
    {
        return Err(RenderError::LabelCount {
            rows: rows.len(),
            labels: labels.len(),
        });
    }
    let sheet: Vec<SheetRow<'_>> = rows
        .iter()
        .enumerate()
        .map(|(i, row)| SheetRow {
            label: labels.and_then(|l| l.get(i)).cloned(),
            cells: row.iter().map(Surface::of).collect(),
        })
        .collect();
    render_sheet_rows(&sheet, cell_px)
}

/// A contact sheet of sequences, one per row; with `max_frames`, each row
/// shows that many frames evenly spaced over the sequence (first and last kept).
pub fn sheet_from_sequences(
    sequences: &[Sequence<'_>],
    cell_px: u32,
    max_frames: Option<usize>,
) -> Result<RgbImage, RenderError> {
    let rows: Vec<SheetRow<'_>> = sequences
        .iter()
        .map(|s| {
            let keep = max_frames.unwrap_or(s.frames.len());
            let cells = even_subset(s.frames.len(), keep)
                .into_iter()
                .filter_map(|i| {
                    let vertices = s.frames.get(i)?;
                    Some(Surface {
                        vertices,
                        faces: s.faces,
                        colors: s.colors.and_then(|c| c.get(i)).map(Vec::as_slice),
                    })
                })
                .collect();
            SheetRow {
                label: s.label.map(str::to_string),
                cells,
            }
        })
        .collect();
    render_sheet_rows(&rows, cell_px)
}

/// `k` indices spread evenly over `0..n`, first and last included (all of
/// them if `k >= n`; just the first if `k == 1`).
pub fn even_subset(n: usize, k: usize) -> Vec<usize> {
    if k >= n {
        return (0..n).collect();
    }
    match k {
        0 => Vec::new(),
        1 => vec![0],
        _ => (0..k)
            .map(|i| ((i as f64) * (n - 1) as f64 / (k - 1) as f64).round() as usize)
            .collect(),
    }
}

/// Scale of the label font (pixels per font dot) for a cell size.
fn label_scale(cell_px: u32) -> u32 {
    (cell_px / 128).clamp(1, 3)
}

/// A contact sheet of prepared rows: cells of `cell_px` squared, a label band
/// above each row when any row has a label, thin grid lines between cells.
pub fn render_sheet_rows(rows: &[SheetRow<'_>], cell_px: u32) -> Result<RgbImage, RenderError> {
    let columns = rows.iter().map(|r| r.cells.len()).max().unwrap_or(0);
    if columns == 0 {
        return Err(RenderError::EmptySheet);
    }
    let scale = label_scale(cell_px);
    let band = if rows.iter().any(|r| r.label.is_some()) {
        font::HEIGHT * scale + 2 * scale + 2
    } else {
        0
    };
    let width = columns as u64 * u64::from(cell_px);
    let row_height = u64::from(band) + u64::from(cell_px);
    let height = rows.len() as u64 * row_height;
    check_size(width, height)?;
    let mut image = RgbImage::from_pixel(width as u32, height as u32, Rgb(BACKGROUND));
    for (r, row) in rows.iter().enumerate() {
        let top = (r as u64 * row_height) as u32;
        if let Some(label) = &row.label {
            font::draw_text(
                &mut image,
                [scale + 2, top + scale + 1],
                scale,
                label,
                LABEL_COLOR,
            );
        }
        let bounds = row
            .cells
            .iter()
            .filter_map(|c| Bounds::of_vertices(c.vertices))
            .reduce(Bounds::union);
        let Some(bounds) = bounds else { continue };
        let view = View::fit(bounds, cell_px, cell_px);
        for (c, cell) in row.cells.iter().enumerate() {
            let origin = [c as u32 * cell_px, top + band];
            draw(&mut image, origin, &view, *cell)?;
        }
    }
    draw_grid(&mut image, rows.len(), columns, cell_px, band);
    Ok(image)
}

/// One-pixel lines between cells and rows.
fn draw_grid(image: &mut RgbImage, rows: usize, columns: usize, cell_px: u32, band: u32) {
    let (w, h) = image.dimensions();
    for c in 1..columns as u32 {
        let x = c * cell_px;
        for y in 0..h {
            if x < w {
                image.put_pixel(x, y, Rgb(GRID_COLOR));
            }
        }
    }
    for r in 1..rows as u32 {
        let y = r * (cell_px + band);
        for x in 0..w {
            if y < h {
                image.put_pixel(x, y, Rgb(GRID_COLOR));
            }
        }
    }
}

/// Write an image as PNG.
pub fn save_png(image: &RgbImage, path: &Path) -> Result<(), RenderError> {
    image
        .save_with_format(path, image::ImageFormat::Png)
        .map_err(|error| RenderError::Save {
            path: path.to_path_buf(),
            error,
        })
}

/// A 5x7 bitmap font for row labels: A-Z (lowercase drawn as uppercase),
/// 0-9 and common punctuation; other characters draw as `?`.
pub mod font {
    use image::{Rgb, RgbImage};

    pub const WIDTH: u32 = 5;
    pub const HEIGHT: u32 = 7;

    /// Rows of 5 bits, most significant bit leftmost.
    fn glyph(c: char) -> [u8; 7] {
        match c.to_ascii_uppercase() {
            'A' => [0x0E, 0x11, 0x11, 0x1F, 0x11, 0x11, 0x11],
            'B' => [0x1E, 0x11, 0x11, 0x1E, 0x11, 0x11, 0x1E],
            'C' => [0x0E, 0x11, 0x10, 0x10, 0x10, 0x11, 0x0E],
            'D' => [0x1C, 0x12, 0x11, 0x11, 0x11, 0x12, 0x1C],
            'E' => [0x1F, 0x10, 0x10, 0x1E, 0x10, 0x10, 0x1F],
            'F' => [0x1F, 0x10, 0x10, 0x1E, 0x10, 0x10, 0x10],
            'G' => [0x0E, 0x11, 0x10, 0x17, 0x11, 0x11, 0x0F],
            'H' => [0x11, 0x11, 0x11, 0x1F, 0x11, 0x11, 0x11],
            'I' => [0x0E, 0x04, 0x04, 0x04, 0x04, 0x04, 0x0E],
            'J' => [0x07, 0x02, 0x02, 0x02, 0x02, 0x12, 0x0C],
            'K' => [0x11, 0x12, 0x14, 0x18, 0x14, 0x12, 0x11],
            'L' => [0x10, 0x10, 0x10, 0x10, 0x10, 0x10, 0x1F],
            'M' => [0x11, 0x1B, 0x15, 0x15, 0x11, 0x11, 0x11],
            'N' => [0x11, 0x11, 0x19, 0x15, 0x13, 0x11, 0x11],
            'O' => [0x0E, 0x11, 0x11, 0x11, 0x11, 0x11, 0x0E],
            'P' => [0x1E, 0x11, 0x11, 0x1E, 0x10, 0x10, 0x10],
            'Q' => [0x0E, 0x11, 0x11, 0x11, 0x15, 0x12, 0x0D],
            'R' => [0x1E, 0x11, 0x11, 0x1E, 0x14, 0x12, 0x11],
            'S' => [0x0F, 0x10, 0x10, 0x0E, 0x01, 0x01, 0x1E],
            'T' => [0x1F, 0x04, 0x04, 0x04, 0x04, 0x04, 0x04],
            'U' => [0x11, 0x11, 0x11, 0x11, 0x11, 0x11, 0x0E],
            'V' => [0x11, 0x11, 0x11, 0x11, 0x11, 0x0A, 0x04],
            'W' => [0x11, 0x11, 0x11, 0x15, 0x15, 0x15, 0x0A],
            'X' => [0x11, 0x11, 0x0A, 0x04, 0x0A, 0x11, 0x11],
            'Y' => [0x11, 0x11, 0x11, 0x0A, 0x04, 0x04, 0x04],
            'Z' => [0x1F, 0x01, 0x02, 0x04, 0x08, 0x10, 0x1F],
            '0' => [0x0E, 0x11, 0x13, 0x15, 0x19, 0x11, 0x0E],
            '1' => [0x04, 0x0C, 0x04, 0x04, 0x04, 0x04, 0x0E],
            '2' => [0x0E, 0x11, 0x01, 0x02, 0x04, 0x08, 0x1F],
            '3' => [0x1F, 0x02, 0x04, 0x02, 0x01, 0x11, 0x0E],
            '4' => [0x02, 0x06, 0x0A, 0x12, 0x1F, 0x02, 0x02],
            '5' => [0x1F, 0x10, 0x1E, 0x01, 0x01, 0x11, 0x0E],
            '6' => [0x06, 0x08, 0x10, 0x1E, 0x11, 0x11, 0x0E],
            '7' => [0x1F, 0x01, 0x02, 0x04, 0x08, 0x08, 0x08],
            '8' => [0x0E, 0x11, 0x11, 0x0E, 0x11, 0x11, 0x0E],
            '9' => [0x0E, 0x11, 0x11, 0x0F, 0x01, 0x02, 0x0C],
            ' ' => [0; 7],
            '_' => [0, 0, 0, 0, 0, 0, 0x1F],
            '-' => [0, 0, 0, 0x1F, 0, 0, 0],
            '+' => [0, 0x04, 0x04, 0x1F, 0x04, 0x04, 0],
            '=' => [0, 0, 0x1F, 0, 0x1F, 0, 0],
            '.' => [0, 0, 0, 0, 0, 0x0C, 0x0C],
            ',' => [0, 0, 0, 0, 0x0C, 0x04, 0x08],
            ':' => [0, 0x0C, 0x0C, 0, 0x0C, 0x0C, 0],
            '/' => [0, 0x01, 0x02, 0x04, 0x08, 0x10, 0],
            '(' => [0x02, 0x04, 0x08, 0x08, 0x08, 0x04, 0x02],
            ')' => [0x08, 0x04, 0x02, 0x02, 0x02, 0x04, 0x08],
            _ => [0x0E, 0x11, 0x01, 0x02, 0x04, 0, 0x04],
        }
    }

    /// Draw `text` with its top-left at `at`, `scale` pixels per dot; clipped.
    pub fn draw_text(image: &mut RgbImage, at: [u32; 2], scale: u32, text: &str, color: [u8; 3]) {
        let (w, h) = image.dimensions();
        let advance = (WIDTH + 1) * scale;
        for (i, ch) in text.chars().enumerate() {
            let Some(x0) = u32::try_from(i)
                .ok()
                .and_then(|i| i.checked_mul(advance))
                .and_then(|dx| dx.checked_add(at[0]))
                .filter(|&x| x < w)
            else {
                return;
            };
            for (row, bits) in glyph(ch).iter().enumerate() {
                for col in 0..WIDTH {
                    if bits & (0x10 >> col) == 0 {
                        continue;
                    }
                    for dy in 0..scale {
                        for dx in 0..scale {
                            let x = x0 + col * scale + dx;
                            let y = at[1] + row as u32 * scale + dy;
                            if x < w && y < h {
                                image.put_pixel(x, y, Rgb(color));
                            }
                        }
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn triangle(z: f32) -> Mesh {
        Mesh::new(
            vec![[0.0, 0.0, z], [1.0, 0.0, z], [0.0, 1.0, z]],
            vec![[0, 1, 2]],
        )
    }

    fn unit_view(px: u32) -> View {
        View {
            center: [0.5, 0.5],
            scale: px as f32,
            width: px,
            height: px,
        }
    }

    fn is_background(p: &Rgb<u8>) -> bool {
        p.0 == BACKGROUND
    }

    #[test]
    fn triangle_covers_the_expected_pixels() {
        let mut image = blank(10, 10).unwrap();
        let mesh = triangle(0.0);
        draw(&mut image, [0, 0], &unit_view(10), Surface::of(&mesh)).unwrap();
        // World (x, y) = ((px + .5) / 10, 1 - (py + .5) / 10): inside iff px <= py.
        for py in 0..10 {
            for px in 0..10 {
                let p = image.get_pixel(px, py);
                if px < py {
                    assert!(!is_background(p), "({px},{py}) should be covered");
                } else if px > py {
                    assert!(is_background(p), "({px},{py}) should be empty");
                }
            }
        }
    }

    #[test]
    fn both_windings_are_drawn_and_lit_alike() {
        let mut flipped = triangle(0.0);
        flipped.faces = vec![[0, 2, 1]];
        let a = render_mesh(&triangle(0.0), 16, 16).unwrap();
        let b = render_mesh(&flipped, 16, 16).unwrap();
        assert_eq!(a, b);
        assert!(a.pixels().any(|p| !is_background(p)));
    }

    #[test]
    fn nearer_surface_occludes_farther_in_either_draw_order() {
        // Two copies of the triangle, red at z = 1 (near), blue at z = 0 (far).
        let mut vertices = triangle(1.0).vertices;
        vertices.extend(triangle(0.0).vertices);
        let colors = [[255u8, 0, 0]; 3]
            .into_iter()
            .chain([[0u8, 0, 255]; 3])
            .collect::<Vec<_>>();
        for near_first in [true, false] {
            let faces = if near_first {
                vec![[0, 1, 2], [3, 4, 5]]
            } else {
                vec![[3, 4, 5], [0, 1, 2]]
            };
            let mesh = Mesh::new(vertices.clone(), faces);
            let mut image = blank(10, 10).unwrap();
            draw(
                &mut image,
                [0, 0],
                &unit_view(10),
                Surface::colored(&mesh, &colors),
            )
            .unwrap();
            let p = image.get_pixel(2, 7).0;
            assert!(p[0] > 100 && p[2] == 0, "near_first={near_first}: {p:?}");
        }
    }

    #[test]
    fn image_is_upright_and_not_mirrored() {
        // A small triangle in the world's upper-left corner of the bounds.
        let mesh = Mesh::new(
            vec![
                [-1.0, 1.0, 0.0],
                [-0.8, 1.0, 0.0],
                [-1.0, 0.8, 0.0],
                [1.0, -1.0, 0.0],
            ],
            vec![[0, 1, 2]],
        );
        let image = render_mesh(&mesh, 40, 40).unwrap();
        let covered: Vec<(u32, u32)> = image
            .enumerate_pixels()
            .filter(|(_, _, p)| !is_background(p))
            .map(|(x, y, _)| (x, y))
            .collect();
        assert!(!covered.is_empty());
        assert!(
            covered.iter().all(|&(x, y)| x < 12 && y < 12),
            "{covered:?}"
        );
    }

    /// Brightness of a tilted square seen from the front.
    fn brightness_of_plane(normal: [f32; 3]) -> u32 {
        // Plane through the origin with the given normal: z = -(nx x + ny y) / nz.
        let z = |x: f32, y: f32| -(normal[0] * x + normal[1] * y) / normal[2];
        let mesh = Mesh::new(
            vec![
                [-1.0, -1.0, z(-1.0, -1.0)],
                [1.0, -1.0, z(1.0, -1.0)],
                [1.0, 1.0, z(1.0, 1.0)],
                [-1.0, 1.0, z(-1.0, 1.0)],
            ],
            vec![[0, 1, 2], [0, 2, 3]],
        );
        let image = render_mesh(&mesh, 8, 8).unwrap();
        image.get_pixel(4, 4).0.iter().map(|&c| u32::from(c)).sum()
    }

    #[test]
    fn light_comes_from_the_front_upper_left() {
        let facing_light = brightness_of_plane([-0.4, 0.5, 1.0]);
        let facing_viewer = brightness_of_plane([0.0, 0.0, 1.0]);
        let facing_lower_right = brightness_of_plane([0.4, -0.5, 1.0]);
        assert!(
            facing_light > facing_viewer,
            "{facing_light} {facing_viewer}"
        );
        assert!(facing_viewer > facing_lower_right);
        assert!(brightness_of_plane([-0.5, 0.0, 1.0]) > brightness_of_plane([0.5, 0.0, 1.0]));
        assert!(brightness_of_plane([0.0, 0.5, 1.0]) > brightness_of_plane([0.0, -0.5, 1.0]));
    }

    #[test]
    fn vertex_normals_are_smooth_unit_vectors() {
        // A ridge: two planes meeting at x = 0; the shared vertices average them.
        let vertices = vec![
            [-1.0, 0.0, 0.0],
            [0.0, 0.0, 1.0],
            [0.0, 1.0, 1.0],
            [-1.0, 1.0, 0.0],
            [1.0, 0.0, 0.0],
            [1.0, 1.0, 0.0],
        ];
        let faces = vec![[0, 1, 2], [0, 2, 3], [1, 4, 5], [1, 5, 2]];
        let n = vertex_normals(&vertices, &faces);
        let s = std::f32::consts::FRAC_1_SQRT_2;
        assert!(
            (n[0][0] + s).abs() < 1e-6 && (n[0][2] - s).abs() < 1e-6,
            "{:?}",
            n[0]
        );
        // Vertex 1 is on one left face and two right ones: (-1,0,1) + 2 (1,0,1).
        let t = 1.0 / 10f32.sqrt();
        assert!(
            (n[1][0] - t).abs() < 1e-6 && (n[1][2] - 3.0 * t).abs() < 1e-6,
            "{:?}",
            n[1]
        );
        assert!((n[4][0] - s).abs() < 1e-6, "{:?}", n[4]);
    }

    #[test]
    fn sheet_has_the_expected_dimensions_and_labels() {
        let rows = vec![
            vec![triangle(0.0), triangle(0.0), triangle(0.0)],
            vec![triangle(0.0)],
        ];
        let plain = render_sheet(&rows, 32, None).unwrap();
        assert_eq!(plain.dimensions(), (96, 64));
        let labels = vec!["high_smile".to_string(), "row 2".to_string()];
        let labelled = render_sheet(&rows, 32, Some(&labels)).unwrap();
        let band = font::HEIGHT + 2 + 2;
        assert_eq!(labelled.dimensions(), (96, 2 * (32 + band)));
        let label_pixels = (0..96)
            .flat_map(|x| (0..band).map(move |y| (x, y)))
            .filter(|&(x, y)| labelled.get_pixel(x, y).0 == LABEL_COLOR)
            .count();
        assert!(label_pixels > 20, "{label_pixels}");
        // The second row's missing cells stay empty.
        let top = 32 + band + band;
        assert!((top + 1..top + 31).all(|y| is_background(labelled.get_pixel(48, y))));
    }

    #[test]
    fn sheet_rows_share_one_framing_so_motion_shows() {
        let mut moved = triangle(0.0);
        for v in &mut moved.vertices {
            v[0] += 1.0;
        }
        let sheet = render_sheet(&[vec![triangle(0.0), moved]], 40, None).unwrap();
        let centroid_x = |cell: u32| {
            let xs: Vec<u32> = (0..40)
                .flat_map(|x| (1..40).map(move |y| (x, y)))
                .filter(|&(x, y)| x > 0 && !is_background(sheet.get_pixel(cell * 40 + x, y)))
                .map(|(x, _)| x)
                .collect();
            xs.iter().sum::<u32>() as f32 / xs.len().max(1) as f32
        };
        let (a, b) = (centroid_x(0), centroid_x(1));
        assert!(b > a + 10.0, "frame centroids {a} vs {b}");
    }

    #[test]
    fn rendering_is_deterministic() {
        let rows = vec![vec![triangle(0.0), triangle(0.5)]];
        let a = render_sheet(&rows, 24, Some(&["x".to_string()])).unwrap();
        let b = render_sheet(&rows, 24, Some(&["x".to_string()])).unwrap();
        assert_eq!(a.as_raw(), b.as_raw());
    }

    #[test]
    fn sequences_are_subsampled_evenly() {
        assert_eq!(even_subset(10, 4), vec![0, 3, 6, 9]);
        assert_eq!(even_subset(3, 5), vec![0, 1, 2]);
        assert_eq!(even_subset(7, 1), vec![0]);
        assert!(even_subset(7, 0).is_empty());
        let mesh = triangle(0.0);
        let frames = vec![mesh.vertices.clone(); 9];
        let colors = vec![vec![[0u8, 255, 0]; 3]; 9];
        let seq = Sequence {
            label: Some("seq"),
            faces: &mesh.faces,
            frames: &frames,
            colors: Some(&colors),
        };
        let sheet = sheet_from_sequences(&[seq, seq], 20, Some(3)).unwrap();
        assert_eq!(sheet.width(), 60);
        let greenish = sheet
            .pixels()
            .filter(|p| p.0[1] > 100 && p.0[0] == 0)
            .count();
        assert!(greenish > 6 * 50, "{greenish}");
    }

    #[test]
    fn heat_colors_run_blue_to_red() {
        let low = heat_color(0.0);
        let mid = heat_color(0.5);
        let high = heat_color(1.0);
        assert!(low[2] > 100 && low[0] == 0, "{low:?}");
        assert!(mid[1] == 255 && mid[0] < 200 && mid[2] < 200, "{mid:?}");
        assert!(high[0] > 100 && high[2] == 0, "{high:?}");
        assert_eq!(heat_color(-3.0), low);
        assert_eq!(heat_color(7.0), high);
        assert_eq!(heat_color(f32::NAN), low);
    }

    #[test]
    fn bad_input_is_an_error_not_a_panic() {
        let mesh = triangle(0.0);
        assert!(matches!(
            render_colored(&mesh, &[[0, 0, 0]; 2], 8, 8),
            Err(RenderError::ColorCount {
                expected: 3,
                got: 2
            })
        ));
        let mut bad = triangle(0.0);
        bad.faces.push([0, 1, 3]);
        assert!(matches!(
            render_mesh(&bad, 8, 8),
            Err(RenderError::FaceIndexOutOfRange {
                face: 1,
                index: 3,
                ..
            })
        ));
        assert!(matches!(
            render_mesh(&mesh, 0, 8),
            Err(RenderError::ZeroSize { .. })
        ));
        assert!(matches!(
            render_sheet(&[vec![mesh.clone()]], u32::MAX, None),
            Err(RenderError::TooLarge { .. })
        ));
        assert!(matches!(
            render_sheet(&[vec![], vec![]], 8, None),
            Err(RenderError::EmptySheet)
        ));
        assert!(matches!(
            render_sheet(&[vec![mesh.clone()]], 8, Some(&[])),
            Err(RenderError::LabelCount { rows: 1, labels: 0 })
        ));
        let nan = Mesh::new(
            vec![[f32::NAN, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]],
            vec![[0, 1, 2]],
        );
        assert!(render_mesh(&nan, 8, 8).is_ok());
        assert!(render_mesh(&Mesh::default(), 8, 8).is_ok());
    }

    /// The real ICT neutral, if present (see PLAN: skip unless required).
    fn ict_neutral() -> Option<(Mesh, Vec<u32>)> {
        use crate::face_model::{FaceModel, Region};
        let path = crate::face_model_path();
        if !path.exists() && std::env::var("FC4DFS_REQUIRE_FACE_MODEL").as_deref() != Ok("1") {
            eprintln!("skipping: face model {} not found", path.display());
            return None;
        }
        let model = FaceModel::load(&path, Region::Narrow).expect("face model loads");
        Some((model.neutral, model.landmarks))
    }

    #[test]
    fn ict_neutral_renders_as_an_upright_front_lit_face() {
        let Some((mesh, landmarks)) = ict_neutral() else {
            return;
        };
        let size = 128;
        let image = render_mesh(&mesh, size, size).unwrap();
        let view = View::fit(Bounds::of_vertices(&mesh.vertices).unwrap(), size, size);
        let pixel_of = |ids: &[usize]| {
            let sum = ids.iter().fold([0f32; 3], |acc, &i| {
                add(acc, mesh.vertices[landmarks[i] as usize])
            });
            let p = view.project(sum.map(|c| c / ids.len() as f32));
            (p[0] as u32, p[1] as u32)
        };
        let brightness = |(x, y): (u32, u32)| {
            image
                .get_pixel(x, y)
                .0
                .iter()
                .map(|&c| u32::from(c))
                .sum::<u32>()
        };
        let nose = pixel_of(&[30]);
        let chin = pixel_of(&[8]);
        let right_eye = pixel_of(&[36, 37, 38, 39, 40, 41]);
        let left_eye = pixel_of(&[42, 43, 44, 45, 46, 47]);
        // Upright: nose above chin, eyes above nose. Subject's right eye on the image's left.
        assert!(
            nose.1 < chin.1 && right_eye.1 < nose.1,
            "{nose:?} {chin:?} {right_eye:?}"
        );
        assert!(right_eye.0 < nose.0 && nose.0 < left_eye.0);
        // The eye openings are holes in the mask; the nose tip is drawn.
        assert!(is_background(image.get_pixel(right_eye.0, right_eye.1)));
        assert!(is_background(image.get_pixel(left_eye.0, left_eye.1)));
        assert!(!is_background(image.get_pixel(nose.0, nose.1)));
        // Lit from the left: the cheek on the image's left is brighter.
        let cheek_l = pixel_of(&[2, 3]);
        let cheek_r = pixel_of(&[14, 13]);
        let (l, r) = (
            brightness((cheek_l.0 + 4, cheek_l.1)),
            brightness((cheek_r.0 - 4, cheek_r.1)),
        );
        assert!(l > r, "left cheek {l} vs right cheek {r}");
    }

    #[test]
    fn png_round_trips_through_the_image_crate() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("t.png");
        let image = render_mesh(&triangle(0.0), 12, 10).unwrap();
        save_png(&image, &path).unwrap();
        let back = image::open(&path).unwrap().to_rgb8();
        assert_eq!(back, image);
        let err = save_png(&image, &dir.path().join("no/such/dir/t.png")).unwrap_err();
        assert!(err.to_string().contains("no/such/dir"), "{err}");
    }
}
