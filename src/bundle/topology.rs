//! A bundle's topology: the template, its landmarks, the decimation hierarchy
//! (D and U between levels) and the spirals of every level, with a
//! deterministic safetensors file format and a validating loader.
//!
//! Tensors: `template` [V,3] f32, `faces` [F,3] u32, `landmarks` [K] u32,
//! `reference_vertex` [1] u32, per level `level{i}.faces` [F_i,3] u32 and
//! `level{i}.spirals` [V_i,L_i] u32, per transition `down{i}` [V_{i+1}] u32,
//! `up{i}.ids` [V_i,3] u32 and `up{i}.weights` [V_i,3] f32. Metadata:
//! `format`, `format_version`, `spiral_lengths`, `spiral_dilations`,
//! `level_vertex_counts`, `level_reference_vertices` (JSON lists).

use crate::mesh::decimate::{DecimateError, DecimateOptions, Decimation, decimate_levels, quarter};
use crate::mesh::sampling::{SamplingError, down_sample, up_sampling};
use crate::mesh::spiral::{SpiralError, spirals};
use crate::mesh::{Mesh, rows3};
use crate::tensors::{NamedTensor, TensorFile, TensorFileError, serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Spiral lengths of levels 0..4 (FC-4DFS / S2D).
pub const SPIRAL_LENGTHS: [usize; 5] = [15, 14, 9, 9, 7];
/// Spiral dilations of levels 0..4.
pub const SPIRAL_DILATIONS: [usize; 5] = [2, 2, 1, 1, 1];
/// The `format` metadata value of a topology file.
pub const FORMAT: &str = "fc4dfs-topology";
/// The `format_version` metadata value this code writes and reads.
pub const FORMAT_VERSION: u32 = 1;
/// Most a loaded up-sampling weight row may differ from summing to 1.
const WEIGHT_SUM_TOLERANCE: f32 = 1e-3;

/// Topology building, saving and loading failures.
#[derive(Debug, thiserror::Error)]
pub enum TopologyError {
    #[error("cannot access topology file {path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("topology file {path} is invalid: {message}")]
    Format { path: PathBuf, message: String },
    #[error("topology file {path}: tensor `{name}` {message}")]
    Tensor {
        path: PathBuf,
        name: String,
        message: String,
    },
    #[error("topology: {0}")]
    Input(String),
    #[error("decimating level {level}: {source}")]
    Decimate { level: usize, source: DecimateError },
    #[error("up-sampling level {level}: {source}")]
    Sampling { level: usize, source: SamplingError },
    #[error("spirals of level {level}: {source}")]
    Spiral { level: usize, source: SpiralError },
}

impl From<TensorFileError> for TopologyError {
    fn from(e: TensorFileError) -> Self {
        match e {
            TensorFileError::Format { path, message } => TopologyError::Format { path, message },
            TensorFileError::Tensor {
                path,
                name,
                message,
            } => TopologyError::Tensor {
                path,
                name,
                message,
            },
        }
    }
}

/// The template and its hierarchy; level 0 is the template, the last level the coarsest.
#[derive(Debug, Clone, PartialEq)]
pub struct Topology {
    pub template: Mesh,
    pub landmarks: Vec<u32>,
    pub reference_vertex: u32,
    pub levels: Vec<Level>,
    /// `transitions[i]` links level `i` (fine) and `i + 1` (coarse).
    pub transitions: Vec<Transition>,
}

/// One level of the hierarchy.
#[derive(Debug, Clone, PartialEq)]
pub struct Level {
    pub vertex_count: usize,
    pub faces: Vec<[u32; 3]>,
    pub spiral_len: usize,
    pub spiral_dilation: usize,
    /// Row-major `[vertex_count, spiral_len]`; padding id == `vertex_count`.
    pub spirals: Vec<u32>,
}

/// Sampling between level `i` and `i + 1`.
#[derive(Debug, Clone, PartialEq)]
pub struct Transition {
    /// Per coarse vertex, its id in the fine level (ascending).
    pub down: Vec<u32>,
    /// Per fine vertex, 3 coarse vertex ids.
    pub up_ids: Vec<[u32; 3]>,
    /// Per fine vertex, barycentric weights (sum 1).
    pub up_weights: Vec<[f32; 3]>,
}

/// How to build the hierarchy.
#[derive(Debug, Clone)]
pub struct HierarchyConfig {
    /// Spiral length per level; its length is the number of levels.
    pub spiral_lengths: Vec<usize>,
    pub spiral_dilations: Vec<usize>,
    pub decimate: DecimateOptions,
}

impl Default for HierarchyConfig {
    fn default() -> Self {
        Self {
            spiral_lengths: SPIRAL_LENGTHS.to_vec(),
            spiral_dilations: SPIRAL_DILATIONS.to_vec(),
            decimate: DecimateOptions::default(),
        }
    }
}

impl Topology {
    /// Build the hierarchy: each level is the previous one decimated to `ceil(V/4)` vertices.
    pub fn build(
        template: Mesh,
        landmarks: Vec<u32>,
        reference_vertex: u32,
        config: &HierarchyConfig,
    ) -> Result<Self, TopologyError> {
        check_build_input(&template, &landmarks, reference_vertex, config)?;
        let t0 = Instant::now();
        let chain = decimation_chain(&template, config)?;
        tracing::info!(
            ms = t0.elapsed().as_millis() as u64,
            "decimation hierarchy built"
        );
        let mut meshes: Vec<&Mesh> = vec![&template];
        meshes.extend(chain.iter().map(|d| &d.mesh));
        let mut transitions = Vec::with_capacity(chain.len());
        for (i, d) in chain.iter().enumerate() {
            let up = up_sampling(&meshes[i].vertices, &d.kept, &d.mesh)
                .map_err(|source| TopologyError::Sampling { level: i, source })?;
            transitions.push(Transition {
                down: d.kept.clone(),
                up_ids: up.ids,
                up_weights: up.weights,
            });
        }
        let mut levels = Vec::with_capacity(meshes.len());
        let mut reference = reference_vertex;
        for (i, mesh) in meshes.iter().enumerate() {
            if i > 0 {
                reference =
                    track_reference(&meshes[i - 1].vertices, &transitions[i - 1].down, reference);
            }
            let (len, dil) = (config.spiral_lengths[i], config.spiral_dilations[i]);
            let spirals = spirals(mesh, reference, len, dil)
                .map_err(|source| TopologyError::Spiral { level: i, source })?;
            levels.push(Level {
                vertex_count: mesh.vertices.len(),
                faces: mesh.faces.clone(),
                spiral_len: len,
                spiral_dilation: dil,
                spirals,
            });
            tracing::info!(
                level = i,
                vertices = mesh.vertices.len(),
                faces = mesh.faces.len(),
                "topology level"
            );
        }
        tracing::info!(ms = t0.elapsed().as_millis() as u64, "topology built");
        Ok(Topology {
            template,
            landmarks,
            reference_vertex,
            levels,
            transitions,
        })
    }

    /// Vertex positions of level `i` (the template's, selected through the D chain).
    pub fn level_vertices(&self, i: usize) -> Vec<[f32; 3]> {
        let mut v = self.template.vertices.clone();
        for t in self.transitions.iter().take(i) {
            v = down_sample(&v, &t.down);
        }
        v
    }

    /// The mesh of level `i`.
    pub fn level_mesh(&self, i: usize) -> Mesh {
        let faces = self
            .levels
            .get(i)
            .map(|l| l.faces.clone())
            .unwrap_or_default();
        Mesh::new(self.level_vertices(i), faces)
    }

    /// The spiral reference vertex on every level.
    pub fn level_references(&self) -> Vec<u32> {
        let mut refs = vec![self.reference_vertex];
        let mut v = self.template.vertices.clone();
        for t in &self.transitions {
            let r = track_reference(&v, &t.down, refs[refs.len() - 1]);
            refs.push(r);
            v = down_sample(&v, &t.down);
        }
        refs
    }

    /// The spiral row of vertex `v` on level `i`.
    pub fn spiral(&self, i: usize, v: usize) -> Option<&[u32]> {
        let l = self.levels.get(i)?;
        l.spirals.get(v * l.spiral_len..(v + 1) * l.spiral_len)
    }

    /// Serialise to safetensors bytes (deterministic: sorted names, fixed metadata).
    pub fn to_bytes(&self) -> Result<Vec<u8>, TopologyError> {
        let path = Path::new("<memory>");
        self.validate(path)?;
        serialize(&self.tensors(), &self.metadata()).map_err(|message| TopologyError::Format {
            path: path.to_path_buf(),
            message,
        })
    }

    /// Write the topology file.
    pub fn save(&self, path: &Path) -> Result<(), TopologyError> {
        self.validate(path)?;
        let bytes = serialize(&self.tensors(), &self.metadata()).map_err(|message| {
            TopologyError::Format {
                path: path.to_path_buf(),
                message,
            }
        })?;
        std::fs::write(path, bytes).map_err(|source| TopologyError::Io {
            path: path.to_path_buf(),
            source,
        })
    }

    /// Read and validate a topology file.
    pub fn load(path: &Path) -> Result<Self, TopologyError> {
        let bytes = std::fs::read(path).map_err(|source| TopologyError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Self::from_bytes(path, &bytes)
    }

    /// Parse and validate topology bytes; `path` is only used in messages.
    pub fn from_bytes(path: &Path, bytes: &[u8]) -> Result<Self, TopologyError> {
        let file = TensorFile::parse(path, bytes)?;
        let topo = read_topology(&file)?;
        topo.validate(path)?;
        Ok(topo)
    }

    fn metadata(&self) -> BTreeMap<String, String> {
        let list = |v: Vec<String>| format!("[{}]", v.join(","));
        let mut m = BTreeMap::new();
        m.insert("format".to_string(), FORMAT.to_string());
        m.insert("format_version".to_string(), FORMAT_VERSION.to_string());
        m.insert(
            "spiral_lengths".to_string(),
            list(
                self.levels
                    .iter()
                    .map(|l| l.spiral_len.to_string())
                    .collect(),
            ),
        );
        m.insert(
            "spiral_dilations".to_string(),
            list(
                self.levels
                    .iter()
                    .map(|l| l.spiral_dilation.to_string())
                    .collect(),
            ),
        );
        m.insert(
            "level_vertex_counts".to_string(),
            list(
                self.levels
                    .iter()
                    .map(|l| l.vertex_count.to_string())
                    .collect(),
            ),
        );
        m.insert(
            "level_reference_vertices".to_string(),
            list(
                self.level_references()
                    .iter()
                    .map(|r| r.to_string())
                    .collect(),
            ),
        );
        m
    }

    fn tensors(&self) -> Vec<NamedTensor> {
        let v = self.template.vertices.len();
        let mut t = vec![
            NamedTensor::f32("template", vec![v, 3], self.template.vertices.concat()),
            NamedTensor::u32(
                "faces",
                vec![self.template.faces.len(), 3],
                self.template.faces.concat(),
            ),
            NamedTensor::u32(
                "landmarks",
                vec![self.landmarks.len()],
                self.landmarks.clone(),
            ),
            NamedTensor::u32("reference_vertex", vec![1], vec![self.reference_vertex]),
        ];
        for (i, l) in self.levels.iter().enumerate() {
            t.push(NamedTensor::u32(
                format!("level{i}.faces"),
                vec![l.faces.len(), 3],
                l.faces.concat(),
            ));
            t.push(NamedTensor::u32(
                format!("level{i}.spirals"),
                vec![l.vertex_count, l.spiral_len],
                l.spirals.clone(),
            ));
        }
        for (i, tr) in self.transitions.iter().enumerate() {
            t.push(NamedTensor::u32(
                format!("down{i}"),
                vec![tr.down.len()],
                tr.down.clone(),
            ));
            t.push(NamedTensor::u32(
                format!("up{i}.ids"),
                vec![tr.up_ids.len(), 3],
                tr.up_ids.concat(),
            ));
            t.push(NamedTensor::f32(
                format!("up{i}.weights"),
                vec![tr.up_weights.len(), 3],
                tr.up_weights.concat(),
            ));
        }
        t
    }

    /// Check every invariant; errors name `path` and the offending tensor.
    pub fn validate(&self, path: &Path) -> Result<(), TopologyError> {
        let err = |name: &str, message: String| TopologyError::Tensor {
            path: path.to_path_buf(),
            name: name.to_string(),
            message,
        };
        let v = self.template.vertices.len();
        if v == 0 {
            return Err(err("template", "has no vertices".to_string()));
        }
        if let Some(i) = self
            .template
            .vertices
            .iter()
            .flatten()
            .position(|x| !x.is_finite())
        {
            return Err(err(
                "template",
                format!("holds a non-finite value at element {i}"),
            ));
        }
        check_ids("faces", self.template.faces.iter().flatten(), v).map_err(|m| err("faces", m))?;
        check_ids("landmarks", self.landmarks.iter(), v).map_err(|m| err("landmarks", m))?;
        if self.reference_vertex as usize >= v {
            return Err(err(
                "reference_vertex",
                format!(
                    "is {} but the template has {v} vertices",
                    self.reference_vertex
                ),
            ));
        }
        if self.levels.is_empty() {
            return Err(TopologyError::Format {
                path: path.to_path_buf(),
                message: "no levels".to_string(),
            });
        }
        if self.transitions.len() + 1 != self.levels.len() {
            return Err(TopologyError::Format {
                path: path.to_path_buf(),
                message: format!(
                    "{} levels but {} transitions",
                    self.levels.len(),
                    self.transitions.len()
                ),
            });
        }
        if self.levels[0].faces != self.template.faces {
            return Err(err("level0.faces", "differs from `faces`".to_string()));
        }
        let mut expected_v = v;
        for (i, l) in self.levels.iter().enumerate() {
            if i > 0 {
                expected_v = self.transitions[i - 1].down.len();
            }
            self.validate_level(i, l, expected_v, &err)?;
        }
        for (i, t) in self.transitions.iter().enumerate() {
            validate_transition(
                i,
                t,
                self.levels[i].vertex_count,
                self.levels[i + 1].vertex_count,
                &err,
            )?;
        }
        Ok(())
    }

    fn validate_level(
        &self,
        i: usize,
        l: &Level,
        expected_v: usize,
        err: &dyn Fn(&str, String) -> TopologyError,
    ) -> Result<(), TopologyError> {
        let fname = format!("level{i}.faces");
        let sname = format!("level{i}.spirals");
        if l.vertex_count != expected_v {
            return Err(err(
                &sname,
                format!("is for {} vertices, expected {expected_v}", l.vertex_count),
            ));
        }
        check_ids(&fname, l.faces.iter().flatten(), l.vertex_count).map_err(|m| err(&fname, m))?;
        if l.spiral_len == 0 || l.spiral_dilation == 0 {
            return Err(err(
                &sname,
                "has a zero spiral length or dilation".to_string(),
            ));
        }
        if l.spirals.len() != l.vertex_count * l.spiral_len {
            return Err(err(
                &sname,
                format!(
                    "has {} ids, expected {} x {}",
                    l.spirals.len(),
                    l.vertex_count,
                    l.spiral_len
                ),
            ));
        }
        check_ids(&sname, l.spirals.iter(), l.vertex_count + 1).map_err(|m| err(&sname, m))?;
        for (vtx, row) in l.spirals.chunks_exact(l.spiral_len).enumerate() {
            if row[0] as usize != vtx {
                return Err(err(
                    &sname,
                    format!("row {vtx} starts at {} instead of its own vertex", row[0]),
                ));
            }
        }
        Ok(())
    }
}

fn validate_transition(
    i: usize,
    t: &Transition,
    fine: usize,
    coarse: usize,
    err: &dyn Fn(&str, String) -> TopologyError,
) -> Result<(), TopologyError> {
    let dname = format!("down{i}");
    let iname = format!("up{i}.ids");
    let wname = format!("up{i}.weights");
    if coarse == 0 || coarse > fine {
        return Err(err(&dname, format!("selects {coarse} of {fine} vertices")));
    }
    check_ids(&dname, t.down.iter(), fine).map_err(|m| err(&dname, m))?;
    let mut sorted = t.down.clone();
    sorted.sort_unstable();
    if sorted.windows(2).any(|w| w[0] == w[1]) {
        return Err(err(&dname, "selects a vertex twice".to_string()));
    }
    if t.up_ids.len() != fine {
        return Err(err(
            &iname,
            format!("has {} rows, expected {fine}", t.up_ids.len()),
        ));
    }
    if t.up_weights.len() != fine {
        return Err(err(
            &wname,
            format!("has {} rows, expected {fine}", t.up_weights.len()),
        ));
    }
    check_ids(&iname, t.up_ids.iter().flatten(), coarse).map_err(|m| err(&iname, m))?;
    for (r, w) in t.up_weights.iter().enumerate() {
        if !w.iter().all(|x| x.is_finite()) {
            return Err(err(&wname, format!("row {r} holds a non-finite weight")));
        }
        let s: f32 = w.iter().sum();
        if (s - 1.0).abs() > WEIGHT_SUM_TOLERANCE {
            return Err(err(&wname, format!("row {r} sums to {s}, not 1")));
        }
    }
    Ok(())
}

fn check_ids<'a>(
    name: &str,
    ids: impl Iterator<Item = &'a u32>,
    bound: usize,
) -> Result<(), String> {
    for (k, &id) in ids.enumerate() {
        if id as usize >= bound {
            return Err(format!(
                "element {k} is {id}, out of range (< {bound}) for `{name}`"
            ));
        }
    }
    Ok(())
}

fn check_build_input(
    template: &Mesh,
    landmarks: &[u32],
    reference: u32,
    config: &HierarchyConfig,
) -> Result<(), TopologyError> {
    let v = template.vertices.len();
    let bad = |m: String| Err(TopologyError::Input(m));
    if v == 0 || template.faces.is_empty() {
        return bad("the template has no vertices or no faces".to_string());
    }
    if config.spiral_lengths.is_empty()
        || config.spiral_lengths.len() != config.spiral_dilations.len()
    {
        return bad(format!(
            "{} spiral lengths for {} dilations",
            config.spiral_lengths.len(),
            config.spiral_dilations.len()
        ));
    }
    if reference as usize >= v {
        return bad(format!(
            "reference vertex {reference} is out of range ({v} vertices)"
        ));
    }
    if let Some(l) = landmarks.iter().find(|&&l| l as usize >= v) {
        return bad(format!(
            "landmark vertex {l} is out of range ({v} vertices)"
        ));
    }
    Ok(())
}

/// The decimation steps of the hierarchy: level `i + 1` has `ceil(V_i / 4)` vertices.
pub fn decimation_chain(
    template: &Mesh,
    config: &HierarchyConfig,
) -> Result<Vec<Decimation>, TopologyError> {
    let mut targets = Vec::new();
    let mut v = template.vertices.len();
    for _ in 1..config.spiral_lengths.len() {
        v = quarter(v);
        targets.push(v);
    }
    decimate_levels(template, &targets, &config.decimate)
        .map_err(|source| TopologyError::Decimate { level: 0, source })
}

/// The reference vertex's id on the coarser level: itself if kept, else the
/// nearest kept vertex (ties: the smaller coarse id).
pub fn track_reference(fine: &[[f32; 3]], kept: &[u32], reference: u32) -> u32 {
    if let Some(j) = kept.iter().position(|&k| k == reference) {
        return j as u32;
    }
    let Some(&p) = fine.get(reference as usize) else {
        return 0;
    };
    let d2 = |q: [f32; 3]| (0..3).map(|k| f64::from(q[k] - p[k]).powi(2)).sum::<f64>();
    let mut best = (f64::INFINITY, 0u32);
    for (j, &k) in kept.iter().enumerate() {
        let Some(&q) = fine.get(k as usize) else {
            continue;
        };
        let d = d2(q);
        if d < best.0 {
            best = (d, j as u32);
        }
    }
    best.1
}

/// Parse a metadata JSON list of integers.
fn meta_list(file: &TensorFile<'_>, key: &str) -> Result<Vec<usize>, TopologyError> {
    let raw = file
        .metadata()
        .get(key)
        .ok_or_else(|| file.format_err(format!("metadata `{key}` is missing")))?;
    serde_json::from_str(raw).map_err(|e| {
        file.format_err(format!("metadata `{key}` is not a list of counts: {e}"))
            .into()
    })
}

fn read_topology(file: &TensorFile<'_>) -> Result<Topology, TopologyError> {
    let meta = file.metadata();
    if meta.get("format").map(String::as_str) != Some(FORMAT) {
        return Err(file
            .format_err(format!("metadata `format` is not `{FORMAT}`"))
            .into());
    }
    let version = meta
        .get("format_version")
        .and_then(|s| s.parse::<u32>().ok());
    if version != Some(FORMAT_VERSION) {
        return Err(file
            .format_err(format!(
                "metadata `format_version` is {version:?}, this build reads {FORMAT_VERSION}"
            ))
            .into());
    }
    let lengths = meta_list(file, "spiral_lengths")?;
    let dilations = meta_list(file, "spiral_dilations")?;
    if lengths.is_empty() || lengths.len() != dilations.len() {
        return Err(file
            .format_err(format!(
                "{} spiral lengths for {} dilations",
                lengths.len(),
                dilations.len()
            ))
            .into());
    }
    let (tshape, tdata) = file.f32s("template", &[None, Some(3)])?;
    let v = tshape[0];
    let (_, faces) = file.u32s("faces", &[None, Some(3)])?;
    let (_, landmarks) = file.u32s("landmarks", &[None])?;
    let (_, reference) = file.u32s("reference_vertex", &[Some(1)])?;
    let mut levels = Vec::with_capacity(lengths.len());
    let mut transitions = Vec::with_capacity(lengths.len() - 1);
    let mut vi = v;
    for i in 0..lengths.len() {
        if i > 0 {
            let (_, down) = file.u32s(&format!("down{}", i - 1), &[None])?;
            let fine = vi;
            vi = down.len();
            let (_, ids) = file.u32s(&format!("up{}.ids", i - 1), &[Some(fine), Some(3)])?;
            let (_, w) = file.f32s(&format!("up{}.weights", i - 1), &[Some(fine), Some(3)])?;
            transitions.push(Transition {
                down,
                up_ids: rows3(&ids),
                up_weights: rows3(&w),
            });
        }
        let (_, lf) = file.u32s(&format!("level{i}.faces"), &[None, Some(3)])?;
        let (_, sp) = file.u32s(&format!("level{i}.spirals"), &[Some(vi), Some(lengths[i])])?;
        levels.push(Level {
            vertex_count: vi,
            faces: rows3(&lf),
            spiral_len: lengths[i],
            spiral_dilation: dilations[i],
            spirals: sp,
        });
    }
    Ok(Topology {
        template: Mesh::new(rows3(&tdata), rows3(&faces)),
        landmarks,
        reference_vertex: reference[0],
        levels,
        transitions,
    })
}

#[cfg(test)]
mod tests;
