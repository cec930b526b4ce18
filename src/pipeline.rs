//! Generation pipeline: request -> landmark rollout -> chunked decode -> frames.
//!
//! INTERFACE FIRST: the server codes against [`Generator`]; the real
//! implementation over a bundle's networks lands with the end-to-end work.

use crate::data::Profile;
use crate::mesh::Mesh;
use serde::{Deserialize, Serialize};
use std::ops::ControlFlow;

/// What each frame carries.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum OutputKind {
    #[default]
    Positions,
    Displacements,
}

/// A validated-to-be request to generate one sequence (units already converted to the bundle's).
#[derive(Debug, Clone)]
pub struct GenerateParams {
    pub label: String,
    pub profile: Profile,
    pub frames: usize,
    pub fps: f32,
    /// Neutral vertices in template order; `None` means the template.
    pub neutral: Option<Vec<[f32; 3]>>,
    pub intensity: f32,
    pub output: OutputKind,
    pub include_landmarks: bool,
}

/// One generated frame. Frame `index` is at time `index / fps`; frame 0 is the neutral.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    pub index: usize,
    pub time: f32,
    /// Positions or displacements (per [`GenerateParams::output`]), V entries.
    pub values: Vec<[f32; 3]>,
    /// The frame's 68 landmarks (positions), when asked for.
    pub landmarks: Option<Vec<[f32; 3]>>,
}

/// Public facts about the loaded model (the manifest's public part).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct ModelInfo {
    pub name: String,
    pub labels: Vec<String>,
    pub profiles: Vec<String>,
    pub units: String,
    pub vertex_count: usize,
    pub landmark_count: usize,
    pub fps_min: f32,
    pub fps_max: f32,
    pub max_frames: usize,
}

/// Why a request was refused or failed.
#[derive(Debug, thiserror::Error)]
pub enum PipelineError {
    /// The request is well-formed but not acceptable; `field` names the culprit.
    #[error("{message}")]
    Validation { field: String, message: String },
    /// The model failed while generating.
    #[error("generation failed: {0}")]
    Internal(String),
}

/// Anything that turns a request into frames; implemented over a bundle's networks.
pub trait Generator: Send + Sync {
    fn info(&self) -> &ModelInfo;
    fn template(&self) -> &Mesh;
    /// Check a request without doing model work.
    fn validate(&self, params: &GenerateParams) -> Result<(), PipelineError>;
    /// Generate, calling `sink` for each frame in order as soon as it is ready.
    /// `sink` returning `Break` stops the work early (client gone). Returns the number of frames produced.
    fn generate(
        &self,
        params: &GenerateParams,
        sink: &mut dyn FnMut(Frame) -> ControlFlow<()>,
    ) -> Result<usize, PipelineError>;
}

/// Frames decoded per MIADNet call: large enough to batch the matmuls, small enough to stream.
pub const DECODE_CHUNK: usize = 8;

/// Largest accepted ratio between a neutral's bounding-box diagonal and the template's.
const MAX_SCALE_RATIO: f32 = 2.0;

/// The real generator: FC-LSTM rollout, then MIADNet decoding in chunks, over a loaded bundle.
pub struct BundleGenerator {
    bundle: crate::bundle::model::ModelBundle,
    info: ModelInfo,
    template_diag: f32,
    template_centroid: [f32; 3],
}

impl BundleGenerator {
    pub fn new(bundle: crate::bundle::model::ModelBundle) -> Self {
        let template = &bundle.topology.template;
        let info = ModelInfo {
            name: bundle.manifest.name.clone(),
            labels: bundle.labels.clone(),
            profiles: Profile::ALL
                .iter()
                .map(|p| p.as_str().to_string())
                .collect(),
            units: bundle.manifest.units.clone(),
            vertex_count: template.vertices.len(),
            landmark_count: bundle.topology.landmarks.len(),
            fps_min: bundle.limits.fps_min,
            fps_max: bundle.limits.fps_max,
            max_frames: bundle.limits.max_frames,
        };
        Self {
            template_diag: template.bbox_diagonal(),
            template_centroid: centroid(&template.vertices),
            bundle,
            info,
        }
    }

    /// Load a bundle directory and wrap it.
    pub fn load(dir: &std::path::Path) -> Result<Self, crate::bundle::model::BundleError> {
        crate::bundle::model::ModelBundle::load(dir).map(Self::new)
    }

    pub fn bundle(&self) -> &crate::bundle::model::ModelBundle {
        &self.bundle
    }

    /// Generate a whole sequence into memory (offline use and tests).
    pub fn generate_all(&self, params: &GenerateParams) -> Result<Vec<Frame>, PipelineError> {
        let mut frames = Vec::with_capacity(params.frames);
        self.generate(params, &mut |f| {
            frames.push(f);
            ControlFlow::Continue(())
        })?;
        Ok(frames)
    }

    fn label_index(&self, label: &str) -> Result<usize, PipelineError> {
        self.info
            .labels
            .iter()
            .position(|l| l == label)
            .ok_or_else(|| {
                validation(
                    "label",
                    format!(
                        "unknown label `{label}`; known: {}",
                        self.info.labels.join(", ")
                    ),
                )
            })
    }

    fn check_neutral(&self, neutral: &[[f32; 3]]) -> Result<(), PipelineError> {
        let v = self.info.vertex_count;
        if neutral.len() != v {
            return Err(validation(
                "neutral",
                format!(
                    "neutral has {} vertices, the template has {v}",
                    neutral.len()
                ),
            ));
        }
        if let Some(i) = neutral
            .iter()
            .position(|p| p.iter().any(|x| !x.is_finite()))
        {
            return Err(validation(
                "neutral",
                format!("neutral vertex {i} is NaN or infinite"),
            ));
        }
        let mesh = Mesh::new(neutral.to_vec(), Vec::new());
        let ratio = mesh.bbox_diagonal() / self.template_diag;
        if !(1.0 / MAX_SCALE_RATIO..=MAX_SCALE_RATIO).contains(&ratio) {
            return Err(validation(
                "neutral",
                format!(
                    "neutral is {ratio:.2}x the template's size (accepted {:.2}..{MAX_SCALE_RATIO}); check its units",
                    1.0 / MAX_SCALE_RATIO
                ),
            ));
        }
        let c = centroid(neutral);
        let offset = distance(c, self.template_centroid);
        if offset > 0.5 * self.template_diag {
            return Err(validation(
                "neutral",
                format!(
                    "neutral is centred {offset:.1} {} away from the template; align it first",
                    self.info.units
                ),
            ));
        }
        Ok(())
    }

    fn landmarks_of(&self, mesh: &[[f32; 3]]) -> Vec<[f32; 3]> {
        crate::mesh::gather_points(mesh, &self.bundle.topology.landmarks)
    }
}

fn validation(field: &str, message: String) -> PipelineError {
    PipelineError::Validation {
        field: field.to_string(),
        message,
    }
}

fn internal(e: impl std::fmt::Display) -> PipelineError {
    PipelineError::Internal(e.to_string())
}

fn centroid(points: &[[f32; 3]]) -> [f32; 3] {
    let n = points.len().max(1) as f64;
    let mut c = [0f64; 3];
    for p in points {
        for k in 0..3 {
            c[k] += f64::from(p[k]) / n;
        }
    }
    [c[0] as f32, c[1] as f32, c[2] as f32]
}

fn distance(a: [f32; 3], b: [f32; 3]) -> f32 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

fn to_rows(t: &candle_core::Tensor) -> Result<Vec<Vec<[f32; 3]>>, PipelineError> {
    let v = t.to_vec3::<f32>().map_err(internal)?;
    Ok(v.into_iter()
        .map(|frame| frame.into_iter().map(|p| [p[0], p[1], p[2]]).collect())
        .collect())
}

fn normalized_tensor(
    norm: &crate::nn::fc_lstm::LandmarkNormalizer,
    points: &[[f32; 3]],
) -> Result<candle_core::Tensor, PipelineError> {
    candle_core::Tensor::from_vec(
        norm.normalize_flat(points),
        (1, points.len(), 3),
        &candle_core::Device::Cpu,
    )
    .map_err(internal)
}

impl Generator for BundleGenerator {
    fn info(&self) -> &ModelInfo {
        &self.info
    }

    fn template(&self) -> &Mesh {
        &self.bundle.topology.template
    }

    fn validate(&self, params: &GenerateParams) -> Result<(), PipelineError> {
        self.label_index(&params.label)?;
        let max = self.info.max_frames;
        if params.frames < 2 || params.frames > max {
            return Err(validation(
                "frames",
                format!("frames must be in 2..={max}, got {}", params.frames),
            ));
        }
        let (lo, hi) = (self.info.fps_min, self.info.fps_max);
        if !params.fps.is_finite() || params.fps < lo || params.fps > hi {
            return Err(validation(
                "fps",
                format!("fps must be in {lo}..={hi}, got {}", params.fps),
            ));
        }
        if !params.intensity.is_finite() || !(0.0..=3.0).contains(&params.intensity) {
            return Err(validation(
                "intensity",
                format!("intensity must be in 0..=3, got {}", params.intensity),
            ));
        }
        if let Some(n) = &params.neutral {
            self.check_neutral(n)?;
        }
        Ok(())
    }

    fn generate(
        &self,
        params: &GenerateParams,
        sink: &mut dyn FnMut(Frame) -> ControlFlow<()>,
    ) -> Result<usize, PipelineError> {
        self.validate(params)?;
        let label = self.label_index(&params.label)? as u32;
        let norm = &self.bundle.normalizer;
        let neutral: &[[f32; 3]] = params
            .neutral
            .as_deref()
            .unwrap_or(&self.bundle.topology.template.vertices);
        let lm0 = self.landmarks_of(neutral);
        let lm0_n = normalized_tensor(norm, &lm0)?;
        let rolled = self
            .bundle
            .landmarks
            .rollout(
                &lm0_n,
                &[label],
                &[params.profile.index() as u32],
                params.frames,
                params.fps,
            )
            .map_err(internal)?
            .squeeze(0)
            .map_err(internal)?;
        let decoder = self.bundle.decoder.as_dyn();
        let features = decoder
            .encode(&normalized_tensor(norm, neutral)?)
            .map_err(internal)?;
        let lm0_flat = lm0_n.squeeze(0).map_err(internal)?;
        let frame_of = |index: usize, disp: Option<&[[f32; 3]]>, lm: Option<&[[f32; 3]]>| {
            let k = params.intensity;
            let values = neutral
                .iter()
                .enumerate()
                .map(|(v, p)| {
                    let d = disp.map_or([0.0; 3], |d| d[v]);
                    let d = [d[0] * k, d[1] * k, d[2] * k];
                    match params.output {
                        OutputKind::Positions => [p[0] + d[0], p[1] + d[1], p[2] + d[2]],
                        OutputKind::Displacements => d,
                    }
                })
                .collect();
            let landmarks = params.include_landmarks.then(|| {
                lm0.iter()
                    .enumerate()
                    .map(|(j, p0)| {
                        let p = lm.map_or(*p0, |l| l[j]);
                        std::array::from_fn(|c| p0[c] + k * (p[c] - p0[c]))
                    })
                    .collect()
            });
            Frame {
                index,
                time: index as f32 / params.fps,
                values,
                landmarks,
            }
        };
        if sink(frame_of(0, None, None)).is_break() {
            return Ok(1);
        }
        let mut sent = 1;
        let mut start = 1;
        while start < params.frames {
            let len = DECODE_CHUNK.min(params.frames - start);
            metrics::histogram!(crate::server::metrics::DECODE_BATCH_SIZE).record(len as f64);
            let lm_chunk = rolled.narrow(0, start, len).map_err(internal)?;
            let delta = lm_chunk.broadcast_sub(&lm0_flat).map_err(internal)?;
            let disp_n = decoder
                .decode(&features, &delta, &lm0_flat)
                .map_err(internal)?;
            let disp = (disp_n * f64::from(norm.scale)).map_err(internal)?;
            let disp_rows = to_rows(&disp)?;
            let lm_rows: Vec<Vec<[f32; 3]>> = to_rows(&lm_chunk)?
                .into_iter()
                .map(|f| f.into_iter().map(|p| norm.denormalize(p)).collect())
                .collect();
            for (j, (d, l)) in disp_rows.iter().zip(&lm_rows).enumerate() {
                sent += 1;
                if sink(frame_of(start + j, Some(d), Some(l))).is_break() {
                    return Ok(sent);
                }
            }
            start += len;
        }
        Ok(sent)
    }
}
