//! GLB (binary glTF 2.0) export: the neutral mesh (positions, normals, u32 triangles) with the
//! sequence as morph targets, one per frame (POSITION deltas from the neutral), and an animation
//! whose weights channel is keyed per frame at `i / fps` with one-hot weights, so Blender,
//! three.js and game engines play it back at the requested frame rate.

use super::ExportError;
use crate::core::{Frame, OutputKind};
use gltf_json as json;
use json::validation::Checked::Valid;
use json::validation::USize64;
use std::collections::BTreeMap;

/// How players move between keys.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Interpolation {
    /// Blend neighbouring frames linearly (smooth playback at any frame rate).
    #[default]
    Linear,
    /// Hold each frame until the next key.
    Step,
}

/// What goes into a GLB file.
#[derive(Debug, Clone, Copy)]
pub struct GlbInput<'a> {
    /// Name of the mesh, node and animation (e.g. the expression label).
    pub name: &'a str,
    /// The neutral mesh's vertex positions: the base of the morph targets.
    pub neutral: &'a [[f32; 3]],
    pub faces: &'a [[u32; 3]],
    /// The sequence; frame `i` becomes morph target `i`.
    pub frames: &'a [Frame],
    /// Whether the frames hold positions or displacements from `neutral`.
    pub output: OutputKind,
    pub fps: f32,
    pub interpolation: Interpolation,
}

/// A rig target's offsets shorter than this fraction of its longest offset are left out of its
/// sparse accessor (1e-4 of a 1 cm shape is 1 micrometre, far below the fit's residual).
pub const SPARSE_TOLERANCE: f32 = 1e-4;

const GLB_MAGIC: u32 = 0x4654_6C67;
const CHUNK_JSON: u32 = 0x4E4F_534A;
const CHUNK_BIN: u32 = 0x004E_4942;

/// Write a GLB file into memory.
pub fn write_glb(input: &GlbInput<'_>) -> Result<Vec<u8>, ExportError> {
    check_input(input)?;
    let mut builder = Builder::default();
    let positions =
        builder.vec3_accessor(input.neutral, Some(json::buffer::Target::ArrayBuffer), true);
    let normals = builder.vec3_accessor(
        &vertex_normals(input.neutral, input.faces),
        Some(json::buffer::Target::ArrayBuffer),
        false,
    );
    let indices = builder.index_accessor(input.faces);
    let targets = input
        .frames
        .iter()
        .map(|frame| {
            let deltas = frame_deltas(input.neutral, frame, input.output);
            json::mesh::MorphTarget {
                positions: Some(builder.vec3_accessor(
                    &deltas,
                    Some(json::buffer::Target::ArrayBuffer),
                    true,
                )),
                normals: None,
                tangents: None,
            }
        })
        .collect::<Vec<_>>();
    let times: Vec<f32> = (0..input.frames.len())
        .map(|i| i as f32 / input.fps)
        .collect();
    let input_accessor = builder.scalar_accessor(&times, true);
    let output_accessor = builder.scalar_accessor(&one_hot_weights(input.frames.len()), false);
    let (root, bin) = builder.into_root(
        &Animated {
            name: input.name,
            interpolation: input.interpolation,
            target_names: None,
        },
        [positions, normals, indices],
        targets,
        [input_accessor, output_accessor],
    )?;
    let json_bytes = root.to_vec()?;
    Ok(glb_container(&json_bytes, &bin))
}

/// A GLB of a blendshape rig: the neutral, one morph target per named shape (`mesh.extras.targetNames`,
/// which three.js, Blender and the Khronos validator read), and one animation of the `weights`
/// path keyed per frame. Its size grows by one weight per shape and frame.
#[derive(Debug, Clone, Copy)]
pub struct RigGlbInput<'a> {
    pub name: &'a str,
    pub neutral: &'a [[f32; 3]],
    pub faces: &'a [[u32; 3]],
    pub target_names: &'a [&'a str],
    /// Per shape, its offsets from `neutral`.
    pub targets: &'a [Vec<[f32; 3]>],
    /// Per frame, one weight per shape.
    pub weights: &'a [Vec<f32>],
    pub fps: f32,
    pub interpolation: Interpolation,
}

/// Write a rig GLB into memory. Targets are sparse accessors of the vertices they move where that
/// is smaller (see [`SPARSE_TOLERANCE`]), dense otherwise.
pub fn write_rig_glb(input: &RigGlbInput<'_>) -> Result<Vec<u8>, ExportError> {
    check_rig_input(input)?;
    let mut builder = Builder::default();
    let positions =
        builder.vec3_accessor(input.neutral, Some(json::buffer::Target::ArrayBuffer), true);
    let normals = builder.vec3_accessor(
        &vertex_normals(input.neutral, input.faces),
        Some(json::buffer::Target::ArrayBuffer),
        false,
    );
    let indices = builder.index_accessor(input.faces);
    let targets = input
        .targets
        .iter()
        .map(|offsets| json::mesh::MorphTarget {
            positions: Some(builder.target_accessor(offsets)),
            normals: None,
            tangents: None,
        })
        .collect::<Vec<_>>();
    let times: Vec<f32> = (0..input.weights.len())
        .map(|i| i as f32 / input.fps)
        .collect();
    let flat: Vec<f32> = input.weights.iter().flatten().copied().collect();
    let input_accessor = builder.scalar_accessor(&times, true);
    let output_accessor = builder.scalar_accessor(&flat, false);
    let (root, bin) = builder.into_root(
        &Animated {
            name: input.name,
            interpolation: input.interpolation,
            target_names: Some(input.target_names),
        },
        [positions, normals, indices],
        targets,
        [input_accessor, output_accessor],
    )?;
    let json_bytes = root.to_vec()?;
    Ok(glb_container(&json_bytes, &bin))
}

fn check_rig_input(input: &RigGlbInput<'_>) -> Result<(), ExportError> {
    let v = input.neutral.len();
    let n = input.target_names.len();
    if v == 0 || input.faces.is_empty() || input.weights.is_empty() || n == 0 {
        return Err(ExportError::Invalid(
            "a rig GLB needs vertices, faces, shapes and at least one frame".into(),
        ));
    }
    if !(input.fps.is_finite() && input.fps > 0.0) {
        return Err(ExportError::Invalid(format!(
            "fps {} is not positive",
            input.fps
        )));
    }
    if input.faces.iter().flatten().any(|&i| i as usize >= v) {
        return Err(ExportError::Invalid(format!(
            "a face refers past {v} vertices"
        )));
    }
    if input.targets.len() != n || input.targets.iter().any(|t| t.len() != v) {
        return Err(ExportError::Invalid(format!(
            "{} targets for {n} names and {v} vertices",
            input.targets.len()
        )));
    }
    if let Some(i) = input.weights.iter().position(|w| w.len() != n) {
        return Err(ExportError::Invalid(format!(
            "frame {i} has {} weights for {n} shapes",
            input.weights[i].len()
        )));
    }
    let finite = input.neutral.iter().flatten().all(|x| x.is_finite())
        && input
            .targets
            .iter()
            .flatten()
            .flatten()
            .all(|x| x.is_finite())
        && input.weights.iter().flatten().all(|x| x.is_finite());
    if !finite {
        return Err(ExportError::Invalid(
            "a rig GLB input holds non-finite values".into(),
        ));
    }
    Ok(())
}

fn check_input(input: &GlbInput<'_>) -> Result<(), ExportError> {
    let v = input.neutral.len();
    if v == 0 || input.faces.is_empty() || input.frames.is_empty() {
        return Err(ExportError::Invalid(
            "a GLB needs vertices, faces and at least one frame".into(),
        ));
    }
    if !(input.fps.is_finite() && input.fps > 0.0) {
        return Err(ExportError::Invalid(format!(
            "fps {} is not positive",
            input.fps
        )));
    }
    if let Some(face) = input
        .faces
        .iter()
        .find(|f| f.iter().any(|&i| i as usize >= v))
    {
        return Err(ExportError::Invalid(format!(
            "face {face:?} refers past {v} vertices"
        )));
    }
    if input.neutral.iter().flatten().any(|x| !x.is_finite()) {
        return Err(ExportError::Invalid(
            "neutral has non-finite coordinates".into(),
        ));
    }
    for frame in input.frames {
        if frame.values.len() != v {
            return Err(ExportError::Invalid(format!(
                "frame {} has {} values, expected {v}",
                frame.index,
                frame.values.len()
            )));
        }
        if frame.values.iter().flatten().any(|x| !x.is_finite()) {
            return Err(ExportError::Invalid(format!(
                "frame {} has non-finite values",
                frame.index
            )));
        }
    }
    Ok(())
}

fn frame_deltas(neutral: &[[f32; 3]], frame: &Frame, output: OutputKind) -> Vec<[f32; 3]> {
    match output {
        OutputKind::Displacements => frame.values.clone(),
        OutputKind::Positions => frame
            .values
            .iter()
            .zip(neutral)
            .map(|(p, n)| [p[0] - n[0], p[1] - n[1], p[2] - n[2]])
            .collect(),
    }
}

/// Key `k` has weight 1 on target `k` and 0 elsewhere (row-major `[keys][targets]`).
fn one_hot_weights(n: usize) -> Vec<f32> {
    let mut weights = vec![0.0; n * n];
    for k in 0..n {
        weights[k * n + k] = 1.0;
    }
    weights
}

/// Area-weighted unit vertex normals; a vertex on no (non-degenerate) face gets +Z; faces that
/// refer past the vertices are ignored.
pub fn vertex_normals(vertices: &[[f32; 3]], faces: &[[u32; 3]]) -> Vec<[f32; 3]> {
    let mut sums = vec![[0f64; 3]; vertices.len()];
    for face in faces
        .iter()
        .filter(|f| f.iter().all(|&i| (i as usize) < vertices.len()))
    {
        let [a, b, c] = face.map(|i| vertices[i as usize].map(f64::from));
        let u = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
        let w = [c[0] - a[0], c[1] - a[1], c[2] - a[2]];
        let n = [
            u[1] * w[2] - u[2] * w[1],
            u[2] * w[0] - u[0] * w[2],
            u[0] * w[1] - u[1] * w[0],
        ];
        for &i in face {
            for k in 0..3 {
                sums[i as usize][k] += n[k];
            }
        }
    }
    sums.iter()
        .map(|s| {
            let len = (s[0] * s[0] + s[1] * s[1] + s[2] * s[2]).sqrt();
            if len > 1e-20 {
                [
                    (s[0] / len) as f32,
                    (s[1] / len) as f32,
                    (s[2] / len) as f32,
                ]
            } else {
                [0.0, 0.0, 1.0]
            }
        })
        .collect()
}

/// Accumulates the BIN chunk, buffer views and accessors.
#[derive(Default)]
struct Builder {
    bin: Vec<u8>,
    views: Vec<json::buffer::View>,
    accessors: Vec<json::Accessor>,
}

impl Builder {
    fn push_view(
        &mut self,
        bytes: &[u8],
        target: Option<json::buffer::Target>,
    ) -> json::Index<json::buffer::View> {
        let offset = self.bin.len();
        self.bin.extend_from_slice(bytes);
        while !self.bin.len().is_multiple_of(4) {
            self.bin.push(0);
        }
        self.views.push(json::buffer::View {
            buffer: json::Index::new(0),
            byte_length: USize64(bytes.len() as u64),
            byte_offset: Some(USize64(offset as u64)),
            byte_stride: None,
            name: None,
            target: target.map(Valid),
            extensions: None,
            extras: Default::default(),
        });
        json::Index::new(self.views.len() as u32 - 1)
    }

    fn push_accessor(
        &mut self,
        view: json::Index<json::buffer::View>,
        count: usize,
        component: json::accessor::ComponentType,
        kind: json::accessor::Type,
        bounds: Option<(serde_json::Value, serde_json::Value)>,
    ) -> json::Index<json::Accessor> {
        let (min, max) = bounds.map_or((None, None), |(lo, hi)| (Some(lo), Some(hi)));
        self.accessors.push(json::Accessor {
            buffer_view: Some(view),
            byte_offset: None,
            count: USize64(count as u64),
            component_type: Valid(json::accessor::GenericComponentType(component)),
            extensions: None,
            extras: Default::default(),
            type_: Valid(kind),
            min,
            max,
            name: None,
            normalized: false,
            sparse: None,
        });
        json::Index::new(self.accessors.len() as u32 - 1)
    }

    fn vec3_accessor(
        &mut self,
        data: &[[f32; 3]],
        target: Option<json::buffer::Target>,
        bounds: bool,
    ) -> json::Index<json::Accessor> {
        let view = self.push_view(bytemuck::cast_slice(data), target);
        let bounds = bounds.then(|| vec3_bounds(data));
        self.push_accessor(
            view,
            data.len(),
            json::accessor::ComponentType::F32,
            json::accessor::Type::Vec3,
            bounds,
        )
    }

    /// A morph target's POSITION accessor: sparse (the vertices that move by more than
    /// [`SPARSE_TOLERANCE`] of the target's largest offset) when that is smaller than dense. A
    /// target that moves none still lists vertex 0 (as zero): importers such as the `gltf` crate
    /// want a buffer view or a sparse part on every accessor.
    fn target_accessor(&mut self, data: &[[f32; 3]]) -> json::Index<json::Accessor> {
        let length = |v: &[f32; 3]| (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
        let largest = data.iter().map(length).fold(0.0f32, f32::max);
        let mut moved: Vec<u32> = (0..data.len() as u32)
            .filter(|&i| length(&data[i as usize]) > SPARSE_TOLERANCE * largest)
            .collect();
        if moved.len() * 16 >= data.len() * 12 {
            return self.vec3_accessor(data, Some(json::buffer::Target::ArrayBuffer), true);
        }
        if moved.is_empty() {
            moved.push(0);
        }
        let (lo, hi) = vec3_bounds(data);
        let sparse = Some({
            let values: Vec<[f32; 3]> = moved.iter().map(|&i| data[i as usize]).collect();
            let indices_view = self.push_view(bytemuck::cast_slice(&moved), None);
            let values_view = self.push_view(bytemuck::cast_slice(&values), None);
            json::accessor::sparse::Sparse {
                count: USize64(moved.len() as u64),
                indices: json::accessor::sparse::Indices {
                    buffer_view: indices_view,
                    byte_offset: USize64(0),
                    component_type: Valid(json::accessor::IndexComponentType(
                        json::accessor::ComponentType::U32,
                    )),
                    extensions: None,
                    extras: Default::default(),
                },
                values: json::accessor::sparse::Values {
                    buffer_view: values_view,
                    byte_offset: USize64(0),
                    extensions: None,
                    extras: Default::default(),
                },
                extensions: None,
                extras: Default::default(),
            }
        });
        self.accessors.push(json::Accessor {
            buffer_view: None,
            byte_offset: None,
            count: USize64(data.len() as u64),
            component_type: Valid(json::accessor::GenericComponentType(
                json::accessor::ComponentType::F32,
            )),
            extensions: None,
            extras: Default::default(),
            type_: Valid(json::accessor::Type::Vec3),
            min: Some(lo),
            max: Some(hi),
            name: None,
            normalized: false,
            sparse,
        });
        json::Index::new(self.accessors.len() as u32 - 1)
    }

    fn scalar_accessor(&mut self, data: &[f32], bounds: bool) -> json::Index<json::Accessor> {
        let view = self.push_view(bytemuck::cast_slice(data), None);
        let bounds = bounds.then(|| {
            let lo = data.iter().copied().fold(f32::INFINITY, f32::min);
            let hi = data.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            (serde_json::json!([lo]), serde_json::json!([hi]))
        });
        self.push_accessor(
            view,
            data.len(),
            json::accessor::ComponentType::F32,
            json::accessor::Type::Scalar,
            bounds,
        )
    }

    fn index_accessor(&mut self, faces: &[[u32; 3]]) -> json::Index<json::Accessor> {
        let view = self.push_view(
            bytemuck::cast_slice(faces),
            Some(json::buffer::Target::ElementArrayBuffer),
        );
        self.push_accessor(
            view,
            faces.len() * 3,
            json::accessor::ComponentType::U32,
            json::accessor::Type::Scalar,
            None,
        )
    }
}

fn vec3_bounds(data: &[[f32; 3]]) -> (serde_json::Value, serde_json::Value) {
    let mut lo = [f32::INFINITY; 3];
    let mut hi = [f32::NEG_INFINITY; 3];
    for v in data {
        for k in 0..3 {
            lo[k] = lo[k].min(v[k]);
            hi[k] = hi[k].max(v[k]);
        }
    }
    (serde_json::json!(lo), serde_json::json!(hi))
}

impl Builder {
    /// The glTF document over the accumulated views and accessors, and the BIN chunk's data.
    fn into_root(
        self,
        input: &Animated<'_>,
        [positions, normals, indices]: [json::Index<json::Accessor>; 3],
        targets: Vec<json::mesh::MorphTarget>,
        [times, weights]: [json::Index<json::Accessor>; 2],
    ) -> Result<(json::Root, Vec<u8>), ExportError> {
        let mut root = json::Root {
            asset: json::Asset {
                generator: Some(format!("fc4dfs {}", env!("CARGO_PKG_VERSION"))),
                ..Default::default()
            },
            accessors: self.accessors,
            buffer_views: self.views,
            ..Default::default()
        };
        root.buffers.push(json::Buffer {
            byte_length: USize64(self.bin.len() as u64),
            name: None,
            uri: None,
            extensions: None,
            extras: Default::default(),
        });
        let target_count = targets.len();
        let attributes = BTreeMap::from([
            (Valid(json::mesh::Semantic::Positions), positions),
            (Valid(json::mesh::Semantic::Normals), normals),
        ]);
        let extras = match input.target_names {
            Some(names) => Some(serde_json::value::to_raw_value(
                &serde_json::json!({ "targetNames": names }),
            )?),
            None => Default::default(),
        };
        let mesh = root.push(json::Mesh {
            extensions: None,
            extras,
            name: Some(input.name.to_string()),
            primitives: vec![json::mesh::Primitive {
                attributes,
                extensions: None,
                extras: Default::default(),
                indices: Some(indices),
                material: None,
                mode: Valid(json::mesh::Mode::Triangles),
                targets: Some(targets),
            }],
            weights: Some(vec![0.0; target_count]),
        });
        let node = root.push(json::Node {
            mesh: Some(mesh),
            name: Some(input.name.to_string()),
            ..Default::default()
        });
        let scene = root.push(json::Scene {
            extensions: None,
            extras: Default::default(),
            name: None,
            nodes: vec![node],
        });
        root.scene = Some(scene);
        root.animations
            .push(weights_animation(input, node, times, weights));
        Ok((root, self.bin))
    }
}

/// What the document around the morph targets needs: names and the animation's interpolation.
struct Animated<'a> {
    name: &'a str,
    interpolation: Interpolation,
    /// `mesh.extras.targetNames`, when the targets have names.
    target_names: Option<&'a [&'a str]>,
}

fn weights_animation(
    input: &Animated<'_>,
    node: json::Index<json::Node>,
    times: json::Index<json::Accessor>,
    weights: json::Index<json::Accessor>,
) -> json::Animation {
    let interpolation = match input.interpolation {
        Interpolation::Linear => json::animation::Interpolation::Linear,
        Interpolation::Step => json::animation::Interpolation::Step,
    };
    json::Animation {
        extensions: None,
        extras: Default::default(),
        channels: vec![json::animation::Channel {
            sampler: json::Index::new(0),
            target: json::animation::Target {
                extensions: None,
                extras: Default::default(),
                node,
                path: Valid(json::animation::Property::MorphTargetWeights),
            },
            extensions: None,
            extras: Default::default(),
        }],
        name: Some(input.name.to_string()),
        samplers: vec![json::animation::Sampler {
            extensions: None,
            extras: Default::default(),
            input: times,
            interpolation: Valid(interpolation),
            output: weights,
        }],
    }
}

/// The GLB container: 12-byte header, JSON chunk (space padded), BIN chunk (zero padded).
fn glb_container(json_bytes: &[u8], bin: &[u8]) -> Vec<u8> {
    let json_len = json_bytes.len().next_multiple_of(4);
    let bin_len = bin.len().next_multiple_of(4);
    let total = 12 + 8 + json_len + 8 + bin_len;
    let mut out = Vec::with_capacity(total);
    out.extend_from_slice(&GLB_MAGIC.to_le_bytes());
    out.extend_from_slice(&2u32.to_le_bytes());
    out.extend_from_slice(&(total as u32).to_le_bytes());
    out.extend_from_slice(&(json_len as u32).to_le_bytes());
    out.extend_from_slice(&CHUNK_JSON.to_le_bytes());
    out.extend_from_slice(json_bytes);
    out.resize(20 + json_len, b' ');
    out.extend_from_slice(&(bin_len as u32).to_le_bytes());
    out.extend_from_slice(&CHUNK_BIN.to_le_bytes());
    out.extend_from_slice(bin);
    out.resize(total, 0);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn quad() -> (Vec<[f32; 3]>, Vec<[u32; 3]>) {
        (
            vec![
                [0.0, 0.0, 0.0],
                [1.0, 0.0, 0.0],
                [1.0, 1.0, 0.0],
                [0.0, 1.0, 0.0],
            ],
            vec![[0, 1, 2], [0, 2, 3]],
        )
    }

    fn frames(neutral: &[[f32; 3]], n: usize) -> Vec<Frame> {
        (0..n)
            .map(|i| Frame {
                index: i,
                time: i as f32 / 10.0,
                values: neutral
                    .iter()
                    .map(|p| [p[0], p[1], p[2] + 0.1 * i as f32 * p[0]])
                    .collect(),
                landmarks: None,
            })
            .collect()
    }

    #[test]
    fn container_is_aligned_and_json_validates() {
        let (neutral, faces) = quad();
        let frames = frames(&neutral, 3);
        let input = GlbInput {
            name: "happy",
            neutral: &neutral,
            faces: &faces,
            frames: &frames,
            output: OutputKind::Positions,
            fps: 10.0,
            interpolation: Interpolation::Linear,
        };
        let bytes = write_glb(&input).unwrap();
        assert_eq!(&bytes[..4], b"glTF");
        assert_eq!(bytes.len() % 4, 0);
        assert_eq!(
            u32::from_le_bytes(bytes[8..12].try_into().unwrap()) as usize,
            bytes.len()
        );
        let json_len = u32::from_le_bytes(bytes[12..16].try_into().unwrap()) as usize;
        let root = json::Root::from_slice(&bytes[20..20 + json_len]).unwrap();
        let mut problems = Vec::new();
        json::validation::Validate::validate(&root, &root, json::Path::new, &mut |path, error| {
            problems.push(format!("{}: {error}", path()))
        });
        assert!(problems.is_empty(), "{problems:?}");
        assert_eq!(
            root.meshes[0].primitives[0].targets.as_ref().unwrap().len(),
            3
        );
        assert_eq!(
            root.animations[0].samplers[0].interpolation,
            Valid(json::animation::Interpolation::Linear)
        );
        let times = &root.accessors[root.animations[0].samplers[0].input.value()];
        assert_eq!(times.max, Some(serde_json::json!([0.2f32])));
    }

    #[test]
    fn normals_are_unit_and_face_up() {
        let (neutral, faces) = quad();
        for n in vertex_normals(&neutral, &faces) {
            assert_eq!(n, [0.0, 0.0, 1.0]);
        }
    }

    #[test]
    fn bad_input_is_refused() {
        let (neutral, faces) = quad();
        let mut frames = frames(&neutral, 2);
        frames[1].values.pop();
        let input = GlbInput {
            name: "x",
            neutral: &neutral,
            faces: &faces,
            frames: &frames,
            output: OutputKind::Positions,
            fps: 10.0,
            interpolation: Interpolation::Step,
        };
        assert!(matches!(write_glb(&input), Err(ExportError::Invalid(_))));
        let bad_faces = vec![[0, 1, 9]];
        let frames = self::frames(&neutral, 2);
        let input = GlbInput {
            faces: &bad_faces,
            frames: &frames,
            ..input
        };
        assert!(matches!(write_glb(&input), Err(ExportError::Invalid(_))));
    }
}
