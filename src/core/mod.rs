//! The generation core's vocabulary: what a request for one sequence is ([`GenerateParams`]), what
//! comes back ([`Frame`]), what a model tells about itself ([`ModelInfo`]), the [`Generator`] trait,
//! its error, and the one validation of a request with the one set of limits ([`validate`]).
//!
//! It sits just above `mesh/` and knows nothing of HTTP, files or networks: the server and the
//! command line are two faces on it (see `docs/architecture.md`).

pub mod cache;
pub mod observe;
pub mod rig;
pub mod validate;

pub use cache::{NeutralCache, vertex_hash};
pub use observe::{GenerationObserver, observe, report_decode_batch};
pub use rig::{Rig, RigFrame, RigProvider, RigSolver};
pub use validate::{RequestSpec, resolve};

use crate::mesh::Mesh;
use serde::{Deserialize, Serialize};
use std::ops::ControlFlow;

/// Motion profile, conditioning beside the label.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize, Default,
)]
#[serde(rename_all = "lowercase")]
pub enum Profile {
    /// neutral -> apex -> neutral (Florence4D-like).
    #[default]
    Return,
    /// neutral -> apex (aligned-CoMA-like).
    Hold,
}

impl Profile {
    pub const ALL: [Profile; 2] = [Profile::Return, Profile::Hold];

    /// Index used for the profile embedding.
    pub fn index(self) -> usize {
        match self {
            Profile::Return => 0,
            Profile::Hold => 1,
        }
    }

    pub fn as_str(self) -> &'static str {
        match self {
            Profile::Return => "return",
            Profile::Hold => "hold",
        }
    }

    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "return" => Some(Profile::Return),
            "hold" => Some(Profile::Hold),
            _ => None,
        }
    }
}

impl std::fmt::Display for Profile {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// What each frame carries.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum OutputKind {
    #[default]
    Positions,
    Displacements,
}

/// A request to generate one sequence, in the model's units. [`resolve`] makes one from a
/// [`RequestSpec`] and checks it; [`validate`](validate::validate) checks one built by hand.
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
    /// Timing, asymmetry, seed and a label mix (DESIGN section 10); all absent by default.
    pub controls: ControlParams,
}

/// A mix of labels: `(name, weight)`, weights summing to 1.
pub type LabelMix = Vec<(String, f32)>;

/// The label a mix is reported under: its heaviest (the first of equal weights); `None` for an
/// empty mix.
pub fn heaviest_label(mix: &[(String, f32)]) -> Option<String> {
    mix.iter()
        .fold(None::<&(String, f32)>, |best, e| match best {
            Some(b) if b.1 >= e.1 => Some(b),
            _ => Some(e),
        })
        .map(|e| e.0.clone())
}

impl GenerateParams {
    /// The label as answers name it: the label, or a mix as `happy=0.6,surprise=0.4` (the
    /// command line's syntax).
    pub fn label_text(&self) -> String {
        match &self.controls.mix {
            Some(mix) => mix
                .iter()
                .map(|(name, w)| format!("{name}={w}"))
                .collect::<Vec<_>>()
                .join(","),
            None => self.label.clone(),
        }
    }
}

/// The controls of a request (DESIGN section 10). Absent parts take the training mean, or,
/// with `seed`, a draw from the training distribution with that seed.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ControlParams {
    /// A mix of labels `(name, weight)`, weights summing to 1; `None`: `label` alone.
    pub mix: Option<LabelMix>,
    pub timing: Option<Timing>,
    /// -1..1: > 0 weakens the left side by this fraction, < 0 the right side.
    pub asymmetry: Option<f32>,
    pub seed: Option<u64>,
}

impl ControlParams {
    /// Whether any control beside the label is set.
    pub fn any_motion_control(&self) -> bool {
        self.timing.is_some() || self.asymmetry.is_some() || self.seed.is_some()
    }
}

pub use crate::data::controls::{Controls, Timing};

/// One profile's controls in `/v1/model`: the training mean and the range seen in training.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct ProfileControls {
    pub profile: String,
    pub mean: Controls,
    pub min: Controls,
    pub max: Controls,
}

/// What a model's landmark generator knows of the controls.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct ControlsInfo {
    pub profiles: Vec<ProfileControls>,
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
    /// The precision the decoder streams its large matrices in: `f16` (the default) or `f32`
    /// (`--decode-precision`; the model card's *Inference precision*).
    pub decode_precision: String,
    /// The controls the landmark generator is conditioned on; `None`: label and profile only.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub controls: Option<ControlsInfo>,
}

/// Why a request was refused or failed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum GenerateError {
    /// The request is well-formed but not acceptable; `field` names the culprit.
    #[error("{message}")]
    Validation { field: String, message: String },
    /// The model failed while generating.
    #[error("generation failed: {0}")]
    Internal(String),
}

impl GenerateError {
    /// A refusal naming `field`.
    pub fn validation(field: impl Into<String>, message: impl Into<String>) -> Self {
        Self::Validation {
            field: field.into(),
            message: message.into(),
        }
    }

    /// A failure of the model's work.
    pub fn internal(error: impl std::fmt::Display) -> Self {
        Self::Internal(error.to_string())
    }
}

/// Anything that turns a request into frames; implemented over a bundle's networks.
pub trait Generator: Send + Sync {
    fn info(&self) -> &ModelInfo;
    fn template(&self) -> &Mesh;
    /// Check a request without doing model work: by default the one validation
    /// ([`validate::validate`]) against [`Generator::info`] and [`Generator::template`].
    fn validate(&self, params: &GenerateParams) -> Result<(), GenerateError> {
        validate::validate(params, self.info(), self.template())
    }
    /// Generate, calling `sink` for each frame in order as soon as it is ready.
    /// `sink` returning `Break` stops the work early (client gone). Returns the number of frames produced.
    fn generate(
        &self,
        params: &GenerateParams,
        sink: &mut dyn FnMut(Frame) -> ControlFlow<()>,
    ) -> Result<usize, GenerateError>;
    /// The blendshape rigs this generator can answer in besides vertices (none by default).
    fn rigs(&self) -> Vec<std::sync::Arc<dyn RigProvider>> {
        Vec::new()
    }
    /// The provider of `rig`, if this generator has it.
    fn rig(&self, rig: Rig) -> Option<std::sync::Arc<dyn RigProvider>> {
        self.rigs().into_iter().find(|p| p.rig() == rig)
    }
}
