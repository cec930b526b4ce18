//! Blendshape rigs a generator can answer in besides vertices (`rig: arkit`): what a rig is
//! called, its shape names, and the per-neutral solver that turns each frame's displacement into
//! weights. The machinery lives above (`arkit/`, `pipeline.rs`); this is the vocabulary the
//! server and the command line name it by.

use super::GenerateError;
use serde::{Deserialize, Serialize};

/// What a sequence is delivered as.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Rig {
    /// Per-frame vertex data (the model's own output).
    #[default]
    Vertex,
    /// Apple ARKit's 52 blendshapes, solved per frame.
    Arkit,
}

impl Rig {
    pub fn as_str(self) -> &'static str {
        match self {
            Rig::Vertex => "vertex",
            Rig::Arkit => "arkit",
        }
    }

    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "vertex" => Some(Rig::Vertex),
            "arkit" => Some(Rig::Arkit),
            _ => None,
        }
    }
}

/// One frame's rig weights and how far they are from the frame.
#[derive(Debug, Clone, PartialEq)]
pub struct RigFrame {
    /// One weight in [0, 1] per shape, in [`RigSolver::names`] order.
    pub weights: Vec<f32>,
    /// RMS over the vertices of the distance between the frame and the rig's fit, millimetres.
    pub residual_mm: f32,
}

/// A rig fitted to one neutral.
pub trait RigSolver: Send + Sync {
    /// The shape names, in weight order.
    fn names(&self) -> &[&'static str];
    /// Shape `j`'s offsets on the neutral, in the model's units (a GLB morph target).
    fn shape(&self, j: usize) -> Vec<[f32; 3]>;
    /// The weights of one frame's displacement from the neutral (model units), warm-started from
    /// `previous` (the weights of the frame before, if any).
    fn solve(
        &self,
        displacement: &[[f32; 3]],
        previous: Option<&[f32]>,
    ) -> Result<RigFrame, GenerateError>;
}

/// Where a generator's rigs come from: the rig of a neutral, built or taken from a cache.
pub trait RigProvider: Send + Sync {
    fn rig(&self) -> Rig;
    fn names(&self) -> &[&'static str];
    /// The solver for `neutral` (template vertex order, model units); `None`: the template.
    /// May take a while for a new neutral (a deformation transfer): call it off async threads.
    fn solver(
        &self,
        neutral: Option<&[[f32; 3]]>,
    ) -> Result<std::sync::Arc<dyn RigSolver>, GenerateError>;
}
