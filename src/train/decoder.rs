//! Training core of the mesh decoders (MIADNet and its variants, and fitting the PCA baseline), over batches of frames.
//!
//! A [`FrameBatchSource`] yields batches of frames of one sequence (one identity, so the
//! identity extractor runs once per batch). The loss is
//!
//! `L = mean_{t,v,xyz}(w_v |D^_t,v - D_t,v|) + displacement_weight * mean_{t,v,xyz}(|D^_t,v - D_t,v|)`
//!
//! `+ laplacian_weight * mean_{t,v,xyz}(|(L D^_t)_v - (L D_t)_v|)`
//!
//! where, since `M^_t = M_0 + D^_t`, the vertex error equals the displacement error; `w_v`
//! (see [`vertex_loss_weights`]) is S2D's landmark-proximity weight
//! `floor + (1 - floor)(1 - d_v / d_max)`, `d_v` the distance from template vertex `v` to the
//! nearest inner landmark (17..67: not the jaw line), normalised to mean 1. The floor
//! (default 0.1) keeps far vertices (forehead, neck) in the loss; the small unweighted
//! displacement term (default weight 0.1) does too, uniformly. The optional smoothness term
//! (`L` the template's uniform graph Laplacian, default weight 0: the paper's loss) asks the
//! prediction to be exactly as smooth as the data: per-vertex noise that a vertex L1 barely
//! sees is the whole of the Laplacian difference.
//!
//! Optimiser: Adam ([`crate::train::adam::Adam`], weight decay 0), lr `1e-3` decayed by
//! `0.99` per epoch (the paper), or a per-step cosine from the lr down to `lr_min_ratio`
//! of it. The `prior.*` variables of a `miad-lp` model are frozen (not given to Adam). Checkpoints are written after every epoch: `checkpoint.safetensors`
//! (weights), `checkpoint.adam.safetensors` (Adam moments and step) and `checkpoint.json`
//! (epochs done, next lr, loss history and the run's settings, written last); a run given the
//! same directory resumes from them on the same trajectory, and one whose settings differ
//! (`DecoderTrainConfig::run`) is refused. `loss_history.json` has one record per epoch.

use std::path::{Path, PathBuf};
use std::time::Instant;

use candle_core::{Device, Tensor};
use candle_nn::VarMap;
use rand::{Rng, RngCore, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::mesh::laplacian::UniformLaplacian;
use crate::nn::decoders::miadnet::{MiadNet, PRIOR_VARS};
use crate::nn::decoders::pca::{PcaConfig, PcaDecoder, PcaError, PcaFitData};
use crate::nn::decoders::{DecoderError, MeshDecoder};
use crate::train::adam::{Adam, AdamError, AdamParams};
use crate::train::checkpoint::{CheckpointDir, CheckpointError, as_read_back, run_differences};
use crate::train::progress::Progress;

/// Errors of decoder training.
#[derive(Debug, thiserror::Error)]
pub enum DecoderTrainError {
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    #[error(transparent)]
    Model(#[from] DecoderError),
    #[error(transparent)]
    Pca(#[from] PcaError),
    #[error(transparent)]
    Optimizer(#[from] AdamError),
    #[error("batch: {0}")]
    Batch(String),
    #[error("batch source: {0}")]
    Source(String),
    #[error("training config: {0}")]
    Config(String),
    #[error("checkpoint {path}: {message}")]
    Checkpoint { path: PathBuf, message: String },
    #[error("loss became non-finite at epoch {epoch}, step {step}")]
    NonFinite { epoch: usize, step: usize },
}

type Result<T> = std::result::Result<T, DecoderTrainError>;

/// Frames of one sequence, all normalised by the caller.
#[derive(Debug, Clone)]
pub struct FrameBatch {
    /// `[1, V, 3]`
    pub neutral: Tensor,
    /// `[68, 3]`
    pub lm0: Tensor,
    /// `[T, 68, 3]`: `lm_t - lm_0`
    pub delta_lm: Tensor,
    /// `[T, V, 3]`: `M_t - M_0`
    pub target_disp: Tensor,
}

impl FrameBatch {
    /// From plain vectors: the neutral, its landmarks, and per frame the mesh and landmarks.
    pub fn from_meshes(
        neutral: &[[f32; 3]],
        lm0: &[[f32; 3]],
        meshes: &[Vec<[f32; 3]>],
        landmarks: &[Vec<[f32; 3]>],
    ) -> Result<Self> {
        let (v, l, t) = (neutral.len(), lm0.len(), meshes.len());
        if t == 0 || landmarks.len() != t {
            return Err(DecoderTrainError::Batch(format!(
                "{t} meshes and {} landmark sets (need the same positive count)",
                landmarks.len()
            )));
        }
        if meshes.iter().any(|m| m.len() != v) || landmarks.iter().any(|m| m.len() != l) {
            return Err(DecoderTrainError::Batch(format!(
                "frames must have {v} vertices and {l} landmarks"
            )));
        }
        let diff = |frames: &[Vec<[f32; 3]>], base: &[[f32; 3]]| -> Vec<f32> {
            frames
                .iter()
                .flat_map(|f| {
                    f.iter()
                        .zip(base)
                        .flat_map(|(p, q)| [p[0] - q[0], p[1] - q[1], p[2] - q[2]])
                })
                .collect()
        };
        let flat = |p: &[[f32; 3]]| p.iter().flatten().copied().collect::<Vec<f32>>();
        let dev = Device::Cpu;
        let batch = Self {
            neutral: Tensor::from_vec(flat(neutral), (1, v, 3), &dev)?,
            lm0: Tensor::from_vec(flat(lm0), (l, 3), &dev)?,
            delta_lm: Tensor::from_vec(diff(landmarks, lm0), (t, l, 3), &dev)?,
            target_disp: Tensor::from_vec(diff(meshes, neutral), (t, v, 3), &dev)?,
        };
        batch.check(v, l)?;
        Ok(batch)
    }

    /// Number of frames `T`.
    pub fn frames(&self) -> usize {
        self.delta_lm.dims().first().copied().unwrap_or(0)
    }

    /// Checks the shapes against `V` vertices and `L` landmarks and that every value is finite.
    pub fn check(&self, vertices: usize, landmarks: usize) -> Result<()> {
        let t = self.frames();
        let expect = [
            ("neutral", &self.neutral, vec![1, vertices, 3]),
            ("lm0", &self.lm0, vec![landmarks, 3]),
            ("delta_lm", &self.delta_lm, vec![t, landmarks, 3]),
            ("target_disp", &self.target_disp, vec![t, vertices, 3]),
        ];
        for (name, tensor, dims) in expect {
            if tensor.dims() != dims.as_slice() || t == 0 {
                return Err(DecoderTrainError::Batch(format!(
                    "{name} is {:?}, expected {dims:?}",
                    tensor.dims()
                )));
            }
            let finite: f32 = tensor.abs()?.sum_all()?.to_scalar()?;
            if !finite.is_finite() {
                return Err(DecoderTrainError::Batch(format!(
                    "{name} has non-finite values"
                )));
            }
        }
        Ok(())
    }
}

/// Where training batches come from (the dataset, or memory in tests).
pub trait FrameBatchSource {
    /// Up to `frames` frames of one sequence.
    fn batch(&mut self, rng: &mut dyn RngCore, frames: usize) -> Result<FrameBatch>;
}

/// Sequences held in memory; a batch is `frames` frames (without replacement when there are
/// enough) of a uniformly drawn sequence.
#[derive(Debug, Clone, Default)]
pub struct InMemorySource {
    sequences: Vec<FrameBatch>,
}

impl InMemorySource {
    pub fn new(sequences: Vec<FrameBatch>) -> Self {
        Self { sequences }
    }

    pub fn sequences(&self) -> &[FrameBatch] {
        &self.sequences
    }
}

impl FrameBatchSource for InMemorySource {
    fn batch(&mut self, rng: &mut dyn RngCore, frames: usize) -> Result<FrameBatch> {
        if self.sequences.is_empty() || frames == 0 {
            return Err(DecoderTrainError::Source(
                "no sequences (or 0 frames requested)".into(),
            ));
        }
        let seq = &self.sequences[rng.random_range(0..self.sequences.len())];
        let n = seq.frames();
        let ids: Vec<u32> = if frames >= n {
            (0..n as u32).collect()
        } else {
            rand::seq::index::sample(rng, n, frames)
                .into_iter()
                .map(|i| i as u32)
                .collect()
        };
        let ids = Tensor::from_vec(ids.clone(), ids.len(), &Device::Cpu)?;
        Ok(FrameBatch {
            neutral: seq.neutral.clone(),
            lm0: seq.lm0.clone(),
            delta_lm: seq.delta_lm.index_select(&ids, 0)?,
            target_disp: seq.target_disp.index_select(&ids, 0)?,
        })
    }
}

/// Loss hyper-parameters.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct LossConfig {
    /// Minimum landmark-proximity weight (before normalising to mean 1).
    pub weight_floor: f32,
    /// Weight of the unweighted L1 displacement term.
    pub displacement_weight: f32,
    /// Weight of the L1 term on the Laplacian of the displacement (0: the paper's loss).
    pub laplacian_weight: f32,
}

impl Default for LossConfig {
    fn default() -> Self {
        Self {
            weight_floor: 0.1,
            displacement_weight: 0.1,
            laplacian_weight: 0.0,
        }
    }
}

/// Index of the first inner landmark in the 68-point scheme (0..16 is the jaw line).
pub const FIRST_INNER_LANDMARK: usize = 17;

/// Per-vertex loss weights `floor + (1 - floor)(1 - d_v/d_max)`, normalised to mean 1.
///
/// `d_v` is the distance from vertex `v` to the nearest inner landmark (`landmarks[17..]`
/// when there are 68, else all of them). Vertices and landmarks in the same (template) frame.
pub fn vertex_loss_weights(vertices: &[[f32; 3]], landmarks: &[[f32; 3]], floor: f32) -> Vec<f32> {
    let inner = if landmarks.len() == 68 {
        &landmarks[FIRST_INNER_LANDMARK..]
    } else {
        landmarks
    };
    let floor = floor.clamp(0.0, 1.0);
    let dist: Vec<f32> = vertices
        .iter()
        .map(|v| {
            inner
                .iter()
                .map(|l| {
                    ((v[0] - l[0]).powi(2) + (v[1] - l[1]).powi(2) + (v[2] - l[2]).powi(2)).sqrt()
                })
                .fold(f32::INFINITY, f32::min)
        })
        .collect();
    let d_max = dist
        .iter()
        .copied()
        .filter(|d| d.is_finite())
        .fold(0f32, f32::max);
    let raw: Vec<f32> = dist
        .iter()
        .map(|&d| {
            if d_max > 0.0 && d.is_finite() {
                floor + (1.0 - floor) * (1.0 - d / d_max)
            } else {
                1.0
            }
        })
        .collect();
    let mean = raw.iter().sum::<f32>() / raw.len().max(1) as f32;
    raw.iter()
        .map(|w| w / mean.max(f32::MIN_POSITIVE))
        .collect()
}

/// The decoder loss with its per-vertex weights.
#[derive(Debug, Clone)]
pub struct DecoderLoss {
    weights: Tensor,
    config: LossConfig,
    laplacian: Option<LaplacianOp>,
}

/// The uniform Laplacian as tensors: `L x = x - sum_k w[v, k] x[nb[v, k]]`, neighbours padded
/// to the largest degree with weight 0.
#[derive(Debug, Clone)]
struct LaplacianOp {
    /// `[V * K]` neighbour ids.
    ids: Tensor,
    /// `[1, V, K, 1]`: `1 / deg(v)` or 0 for padding.
    weights: Tensor,
    degree: usize,
}

impl LaplacianOp {
    fn new(lap: &UniformLaplacian) -> Result<Self> {
        let (v, k) = (lap.vertex_count(), lap.max_degree().max(1));
        let mut ids = Vec::with_capacity(v * k);
        let mut weights = Vec::with_capacity(v * k);
        for (i, nb) in lap.neighbours().iter().enumerate() {
            let w = if nb.is_empty() {
                0.0
            } else {
                1.0 / nb.len() as f32
            };
            for slot in 0..k {
                ids.push(nb.get(slot).copied().unwrap_or(i as u32));
                weights.push(if slot < nb.len() { w } else { 0.0 });
            }
        }
        let dev = Device::Cpu;
        Ok(Self {
            ids: Tensor::from_vec(ids, v * k, &dev)?,
            weights: Tensor::from_vec(weights, (1, v, k, 1), &dev)?,
            degree: k,
        })
    }

    /// `L x` for `x` `[T, V, 3]`.
    fn apply(&self, x: &Tensor) -> Result<Tensor> {
        let (t, v, c) = x.dims3()?;
        let gathered = x
            .index_select(&self.ids, 1)?
            .reshape((t, v, self.degree, c))?;
        let mean = gathered.broadcast_mul(&self.weights)?.sum(2)?;
        Ok((x - mean)?)
    }
}

/// The parts of one loss evaluation.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LossParts {
    pub total: f32,
    pub weighted_vertex: f32,
    pub displacement: f32,
    /// The unweighted Laplacian term (0 without one).
    #[serde(default)]
    pub laplacian: f32,
}

impl DecoderLoss {
    /// `weights`: one per vertex (e.g. from [`vertex_loss_weights`]).
    pub fn new(weights: &[f32], config: LossConfig) -> Result<Self> {
        if weights.is_empty() || weights.iter().any(|w| !w.is_finite() || *w < 0.0) {
            return Err(DecoderTrainError::Config(
                "vertex weights must be finite and non-negative".into(),
            ));
        }
        if !(config.laplacian_weight.is_finite() && config.laplacian_weight >= 0.0) {
            return Err(DecoderTrainError::Config(format!(
                "laplacian_weight must be finite and non-negative, got {}",
                config.laplacian_weight
            )));
        }
        Ok(Self {
            weights: Tensor::from_slice(weights, (1, weights.len(), 1), &Device::Cpu)?,
            config,
            laplacian: None,
        })
    }

    /// Adds the smoothness term over the template's uniform Laplacian `lap` (its weight is
    /// the config's `laplacian_weight`).
    pub fn with_laplacian(mut self, lap: &UniformLaplacian) -> Result<Self> {
        if Some(&lap.vertex_count()) != self.weights.dims().get(1) {
            return Err(DecoderTrainError::Config(format!(
                "the Laplacian has {} vertices, the loss weights {}",
                lap.vertex_count(),
                self.weights.dims()[1]
            )));
        }
        self.laplacian = Some(LaplacianOp::new(lap)?);
        Ok(self)
    }

    /// The loss tensor (scalar) for predicted and target displacements `[T, V, 3]`.
    pub fn compute(&self, pred: &Tensor, target: &Tensor) -> Result<(Tensor, Tensor, Tensor)> {
        let (total, weighted, plain, _) = self.compute_all(pred, target)?;
        Ok((total, weighted, plain))
    }

    /// [`Self::compute`] and the Laplacian term (`None` without one).
    fn compute_all(
        &self,
        pred: &Tensor,
        target: &Tensor,
    ) -> Result<(Tensor, Tensor, Tensor, Option<Tensor>)> {
        if pred.dims() != target.dims() || pred.dims().get(1) != self.weights.dims().get(1) {
            return Err(DecoderTrainError::Batch(format!(
                "prediction {:?} vs target {:?} vs {} weights",
                pred.dims(),
                target.dims(),
                self.weights.dims()[1]
            )));
        }
        let diff = (pred - target)?;
        let abs = diff.abs()?;
        let weighted = abs.broadcast_mul(&self.weights)?.mean_all()?;
        let plain = abs.mean_all()?;
        let mut total = (&weighted + (&plain * self.config.displacement_weight as f64)?)?;
        let lap = match &self.laplacian {
            Some(op) if self.config.laplacian_weight > 0.0 => {
                // L is linear: L pred - L target = L (pred - target)
                let term = op.apply(&diff)?.abs()?.mean_all()?;
                total = (total + (&term * f64::from(self.config.laplacian_weight))?)?;
                Some(term)
            }
            _ => None,
        };
        Ok((total, weighted, plain, lap))
    }

    fn parts(&self, pred: &Tensor, target: &Tensor) -> Result<(Tensor, LossParts)> {
        let (total, weighted, plain, lap) = self.compute_all(pred, target)?;
        let parts = LossParts {
            total: total.to_scalar()?,
            weighted_vertex: weighted.to_scalar()?,
            displacement: plain.to_scalar()?,
            laplacian: match lap {
                Some(t) => t.to_scalar()?,
                None => 0.0,
            },
        };
        Ok((total, parts))
    }
}

/// Training schedule and bookkeeping.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct DecoderTrainConfig {
    pub epochs: usize,
    pub steps_per_epoch: usize,
    /// Frames per optimisation step, split evenly over `sequences_per_batch` sequences.
    pub frames_per_batch: usize,
    /// Sequences a step draws its frames from. Frames of one sequence share one identity
    /// and one expression; a step over a single sequence (the first design) made every
    /// gradient chase one expression, and 200 steps left the decoder worse than zero.
    pub sequences_per_batch: usize,
    pub learning_rate: f64,
    /// Multiplies the learning rate after every epoch (the exponential schedule).
    pub lr_decay: f64,
    pub lr_schedule: LrSchedule,
    /// The cosine schedule ends at this share of the learning rate.
    pub lr_min_ratio: f64,
    pub seed: u64,
    pub loss: LossConfig,
    /// Draw a progress bar on a terminal.
    pub progress: bool,
    /// What this run is: the settings a checkpoint must have been written with to be resumed
    /// by it (`fc4dfs train decoder` gives its network, prior, batches, loss and seed; the
    /// epochs and the learning-rate schedule may change between runs). `Null` resumes any.
    #[serde(skip)]
    pub run: serde_json::Value,
}

impl Default for DecoderTrainConfig {
    fn default() -> Self {
        Self {
            epochs: 50,
            steps_per_epoch: 200,
            frames_per_batch: 16,
            sequences_per_batch: 4,
            learning_rate: 1e-3,
            lr_decay: 0.99,
            lr_schedule: LrSchedule::Exponential,
            lr_min_ratio: 0.02,
            seed: 0,
            loss: LossConfig::default(),
            progress: true,
            run: serde_json::Value::Null,
        }
    }
}

/// How the learning rate moves during training.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum LrSchedule {
    /// Multiplied by `lr_decay` after every epoch (the paper).
    #[default]
    Exponential,
    /// Per step, `lr_min + (lr - lr_min)(1 + cos(pi s / S)) / 2` over all `S` steps.
    Cosine,
}

impl DecoderTrainConfig {
    /// The cosine schedule's learning rate at global step `step`.
    pub fn cosine_lr(&self, step: usize) -> f64 {
        let total = (self.epochs * self.steps_per_epoch).max(1) as f64;
        let min = self.learning_rate * self.lr_min_ratio;
        let phase = (step as f64 / total).min(1.0);
        min + (self.learning_rate - min) * 0.5 * (1.0 + (std::f64::consts::PI * phase).cos())
    }
}

/// One epoch's record in the loss history.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpochRecord {
    pub epoch: usize,
    pub learning_rate: f64,
    pub mean_loss: f32,
    pub mean_weighted_vertex: f32,
    pub mean_displacement: f32,
    #[serde(default)]
    pub mean_laplacian: f32,
    pub seconds: f64,
    pub frames: usize,
}

/// What `checkpoint.json` holds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CheckpointState {
    /// Number of completed epochs.
    pub epochs_done: usize,
    /// Learning rate for the next epoch.
    pub learning_rate: f64,
    pub history: Vec<EpochRecord>,
    /// The [`DecoderTrainConfig::run`] that wrote it (absent in checkpoints written before it
    /// was recorded, and for runs that give none).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub run: Option<serde_json::Value>,
}

/// The result of a training run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainReport {
    pub history: Vec<EpochRecord>,
    pub resumed_from_epoch: Option<usize>,
    pub seconds: f64,
}

const CHECKPOINT_WEIGHTS: &str = "checkpoint.safetensors";
const CHECKPOINT_ADAM: &str = "checkpoint.adam.safetensors";
const CHECKPOINT_STATE: &str = "checkpoint.json";
const LOSS_HISTORY: &str = "loss_history.json";

/// One optimisation step on a batch; returns the loss parts (before the step).
pub fn train_step(
    model: &MiadNet,
    optimizer: &mut Adam,
    loss: &DecoderLoss,
    batch: &FrameBatch,
) -> Result<LossParts> {
    train_step_groups(model, optimizer, loss, std::slice::from_ref(batch))
}

/// One optimisation step on several groups of frames (each group one sequence, so one
/// identity encoding): the loss is the frame-weighted mean of the groups' losses.
pub fn train_step_groups(
    model: &MiadNet,
    optimizer: &mut Adam,
    loss: &DecoderLoss,
    groups: &[FrameBatch],
) -> Result<LossParts> {
    let frames: usize = groups.iter().map(FrameBatch::frames).sum();
    if frames == 0 {
        return Err(DecoderTrainError::Batch(
            "a step needs at least one frame".into(),
        ));
    }
    let mut total: Option<Tensor> = None;
    let mut parts = LossParts {
        total: 0.0,
        weighted_vertex: 0.0,
        displacement: 0.0,
        laplacian: 0.0,
    };
    for batch in groups {
        let share = batch.frames() as f64 / frames as f64;
        let features = model.encode(&batch.neutral)?;
        let pred = model.decode(&features, &batch.delta_lm, &batch.lm0)?;
        let (group_total, group_parts) = loss.parts(&pred, &batch.target_disp)?;
        let weighted = (group_total * share)?;
        total = Some(match total {
            Some(t) => (t + weighted)?,
            None => weighted,
        });
        parts.total += group_parts.total * share as f32;
        parts.weighted_vertex += group_parts.weighted_vertex * share as f32;
        parts.displacement += group_parts.displacement * share as f32;
        parts.laplacian += group_parts.laplacian * share as f32;
    }
    if let Some(total) = total {
        optimizer.step(&total.backward()?, 1.0)?;
    }
    Ok(parts)
}

/// A step's groups: `sequences_per_batch` draws, the frames split as evenly as possible.
fn draw_groups(
    source: &mut dyn FrameBatchSource,
    rng: &mut dyn RngCore,
    config: &DecoderTrainConfig,
) -> Result<Vec<FrameBatch>> {
    let groups = config.sequences_per_batch.min(config.frames_per_batch);
    (0..groups)
        .map(|g| {
            let frames = config.frames_per_batch / groups
                + usize::from(g < config.frames_per_batch % groups);
            source.batch(rng, frames)
        })
        .collect()
}

/// The loss of any decoder on a batch, without gradients.
pub fn evaluate_batch(
    model: &dyn MeshDecoder,
    loss: &DecoderLoss,
    batch: &FrameBatch,
) -> Result<LossParts> {
    let features = model.encode(&batch.neutral)?;
    let pred = model
        .decode(&features, &batch.delta_lm, &batch.lm0)?
        .detach();
    Ok(loss.parts(&pred, &batch.target_disp)?.1)
}

/// Trains `model` (whose variables are `varmap`) on batches from `source`.
///
/// With `checkpoint_dir`, a checkpoint and the loss history are written after every epoch,
/// and an existing checkpoint there is resumed (its weights loaded, its epochs skipped).
pub fn train_decoder(
    model: &MiadNet,
    varmap: &mut VarMap,
    source: &mut dyn FrameBatchSource,
    loss: &DecoderLoss,
    config: &DecoderTrainConfig,
    checkpoint_dir: Option<&Path>,
) -> Result<TrainReport> {
    if config.steps_per_epoch == 0
        || config.frames_per_batch == 0
        || config.sequences_per_batch == 0
        || !(config.lr_decay.is_finite() && config.lr_decay > 0.0)
        || !config.learning_rate.is_finite()
        || config.learning_rate <= 0.0
        || !(0.0..=1.0).contains(&config.lr_min_ratio)
    {
        return Err(DecoderTrainError::Config(
            "steps, frames and sequences per batch, learning rate and its decay must be positive"
                .into(),
        ));
    }
    let started = Instant::now();
    let mut state = CheckpointState {
        epochs_done: 0,
        learning_rate: config.learning_rate,
        history: Vec::new(),
        run: (!config.run.is_null()).then(|| config.run.clone()),
    };
    let mut resumed_from_epoch = None;
    let checkpoint = checkpoint_dir
        .map(|dir| CheckpointDir::create(dir, CHECKPOINT_STATE))
        .transpose()?;
    if let Some(ckpt) = &checkpoint
        && let Some(saved) = resume_checkpoint(ckpt, varmap, &config.run)?
    {
        tracing::info!(
            epoch = saved.epochs_done,
            "resuming decoder training from checkpoint"
        );
        resumed_from_epoch = Some(saved.epochs_done);
        state = CheckpointState {
            run: state.run.or(saved.run),
            ..saved
        };
    }
    let mut optimizer = new_adam(varmap, state.learning_rate)?;
    if let (Some(ckpt), Some(_)) = (&checkpoint, resumed_from_epoch)
        && !ckpt.load_optimizer(CHECKPOINT_ADAM, &mut optimizer)?
    {
        let path = ckpt.path(CHECKPOINT_ADAM);
        tracing::warn!(path = %path.display(), "no optimizer state in the checkpoint: Adam restarts");
    }
    let vertices = model.vertex_count();
    let landmarks = model.config().landmark_count;
    let total_steps = config.epochs.saturating_sub(state.epochs_done) * config.steps_per_epoch;
    let progress = Progress::new(total_steps as u64, Some(config.progress));
    for epoch in state.epochs_done..config.epochs {
        let epoch_start = Instant::now();
        let mut rng = ChaCha8Rng::seed_from_u64(
            config.seed ^ (epoch as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15),
        );
        let (mut sum, mut sum_w, mut sum_d, mut sum_l, mut frames) =
            (0f64, 0f64, 0f64, 0f64, 0usize);
        for step in 0..config.steps_per_epoch {
            if config.lr_schedule == LrSchedule::Cosine {
                optimizer.set_lr(config.cosine_lr(epoch * config.steps_per_epoch + step));
            }
            let groups = draw_groups(source, &mut rng, config)?;
            for g in &groups {
                g.check(vertices, landmarks)?;
            }
            let parts = train_step_groups(model, &mut optimizer, loss, &groups)?;
            if !parts.total.is_finite() {
                return Err(DecoderTrainError::NonFinite { epoch, step });
            }
            sum += parts.total as f64;
            sum_w += parts.weighted_vertex as f64;
            sum_d += parts.displacement as f64;
            sum_l += parts.laplacian as f64;
            frames += groups.iter().map(FrameBatch::frames).sum::<usize>();
            progress.step(|| {
                format!(
                    "epoch {}/{} loss {:.5}",
                    epoch + 1,
                    config.epochs,
                    sum / (step + 1) as f64
                )
            });
        }
        let steps = config.steps_per_epoch as f64;
        let record = EpochRecord {
            epoch,
            learning_rate: optimizer.lr(),
            mean_loss: (sum / steps) as f32,
            mean_weighted_vertex: (sum_w / steps) as f32,
            mean_displacement: (sum_d / steps) as f32,
            mean_laplacian: (sum_l / steps) as f32,
            seconds: epoch_start.elapsed().as_secs_f64(),
            frames,
        };
        progress.log(|| {
            tracing::info!(
                epoch,
                loss = record.mean_loss,
                lr = record.learning_rate,
                seconds = record.seconds,
                "decoder epoch"
            )
        });
        state.history.push(record);
        state.epochs_done = epoch + 1;
        state.learning_rate = match config.lr_schedule {
            LrSchedule::Exponential => optimizer.lr() * config.lr_decay,
            LrSchedule::Cosine => config.cosine_lr((epoch + 1) * config.steps_per_epoch),
        };
        optimizer.set_lr(state.learning_rate);
        if let Some(ckpt) = &checkpoint {
            save_checkpoint_to(ckpt, varmap, &optimizer, &state)?;
        }
    }
    progress.finish();
    Ok(TrainReport {
        history: state.history,
        resumed_from_epoch,
        seconds: started.elapsed().as_secs_f64(),
    })
}

/// RMS of the landmark displacements and of the vertex displacements over `batches` batches
/// of `frames` frames from `source`: the decoder's
/// [`input_scale`](crate::nn::decoders::miadnet::MiadConfig::input_scale) and
/// [`output_scale`](crate::nn::decoders::miadnet::MiadConfig::output_scale). With a `baseline` (the
/// linear prior of `miad-lp`), the vertex RMS is that of the residual the network learns,
/// `D_t - baseline(delta lm_t)`.
pub fn displacement_scales(
    source: &mut dyn FrameBatchSource,
    rng: &mut dyn RngCore,
    batches: usize,
    frames: usize,
    baseline: Option<&dyn MeshDecoder>,
) -> Result<(f32, f32)> {
    let (mut lm_sq, mut lm_n, mut disp_sq, mut disp_n) = (0f64, 0usize, 0f64, 0usize);
    for _ in 0..batches {
        let b = source.batch(rng, frames)?;
        let sq =
            |t: &Tensor| -> Result<f64> { Ok(f64::from(t.sqr()?.sum_all()?.to_scalar::<f32>()?)) };
        lm_sq += sq(&b.delta_lm)?;
        lm_n += b.delta_lm.elem_count();
        let target = match baseline {
            Some(model) => {
                let features = model.encode(&b.neutral)?;
                (&b.target_disp - model.decode(&features, &b.delta_lm, &b.lm0)?)?
            }
            None => b.target_disp.clone(),
        };
        disp_sq += sq(&target)?;
        disp_n += target.elem_count();
    }
    let rms = |sq: f64, n: usize| (sq / n.max(1) as f64).sqrt() as f32;
    let (input, output) = (rms(lm_sq, lm_n), rms(disp_sq, disp_n));
    if !(input.is_finite() && input > 0.0 && output.is_finite() && output > 0.0) {
        return Err(DecoderTrainError::Source(format!(
            "the training frames do not move (RMS landmark displacement {input}, vertex {output})"
        )));
    }
    Ok((input, output))
}

/// Fits the PCA baseline on `batches` batches of `frames` frames drawn from `source`.
pub fn fit_pca(
    source: &mut dyn FrameBatchSource,
    rng: &mut dyn RngCore,
    config: PcaConfig,
    vertex_count: usize,
    landmark_count: usize,
    batches: usize,
    frames: usize,
) -> Result<PcaDecoder> {
    let mut data = PcaFitData::new(config.target, vertex_count, landmark_count);
    for _ in 0..batches {
        let b = source.batch(rng, frames)?;
        b.check(vertex_count, landmark_count)?;
        data.push_tensors(&b.neutral, &b.lm0, &b.target_disp, &b.delta_lm)?;
    }
    Ok(PcaDecoder::fit(config, &data)?)
}

impl From<crate::files::FileError> for DecoderTrainError {
    fn from(e: crate::files::FileError) -> Self {
        checkpoint_error(&e.path, e.source)
    }
}

impl From<CheckpointError> for DecoderTrainError {
    fn from(e: CheckpointError) -> Self {
        match e {
            CheckpointError::File(e) => e.into(),
            CheckpointError::Json { path, source } => checkpoint_error(&path, source),
            CheckpointError::Tensors { path, message } => {
                DecoderTrainError::Checkpoint { path, message }
            }
            CheckpointError::Optimizer(e) => DecoderTrainError::Optimizer(e),
        }
    }
}

fn checkpoint_error(path: &Path, e: impl std::fmt::Display) -> DecoderTrainError {
    DecoderTrainError::Checkpoint {
        path: path.to_path_buf(),
        message: e.to_string(),
    }
}

/// Adam (weight decay 0) over the variables of `varmap`, named as in the varmap.
pub fn new_adam(varmap: &VarMap, lr: f64) -> Result<Adam> {
    let mut vars: Vec<(String, candle_core::Var)> = match varmap.data().lock() {
        // a miad-lp model's linear prior is fitted in closed form and stays frozen
        Ok(data) => data
            .iter()
            .filter(|(k, _)| !PRIOR_VARS.contains(&k.as_str()))
            .map(|(k, v)| (k.clone(), v.clone()))
            .collect(),
        Err(_) => {
            return Err(DecoderTrainError::Config(
                "variable map lock poisoned".into(),
            ));
        }
    };
    vars.sort_by(|a, b| a.0.cmp(&b.0));
    let params = AdamParams {
        lr,
        weight_decay: 0.0,
        ..AdamParams::default()
    };
    Ok(Adam::new(vars, params)?)
}

/// Writes weights, optimizer state, loss history and state (the state last, so a partial
/// write is not resumed).
pub fn save_checkpoint(
    dir: &Path,
    varmap: &VarMap,
    optimizer: &Adam,
    state: &CheckpointState,
) -> Result<()> {
    save_checkpoint_to(
        &CheckpointDir::open(dir, CHECKPOINT_STATE),
        varmap,
        optimizer,
        state,
    )
}

fn save_checkpoint_to(
    ckpt: &CheckpointDir,
    varmap: &VarMap,
    optimizer: &Adam,
    state: &CheckpointState,
) -> Result<()> {
    ckpt.save_vars(CHECKPOINT_WEIGHTS, varmap)?;
    ckpt.save_optimizer(CHECKPOINT_ADAM, optimizer)?;
    Ok(ckpt.finish(LOSS_HISTORY, &state.history, state)?)
}

/// Loads a checkpoint into `varmap` if `dir` has one.
pub fn load_checkpoint(dir: &Path, varmap: &mut VarMap) -> Result<Option<CheckpointState>> {
    resume_checkpoint(
        &CheckpointDir::open(dir, CHECKPOINT_STATE),
        varmap,
        &serde_json::Value::Null,
    )
}

/// The checkpoint in `ckpt`, if any, loaded into `varmap` for a run that is `run`
/// ([`DecoderTrainConfig::run`]; `Null` takes any): one written by a run with other settings is
/// refused before its weights are loaded (`varmap` is left as it was), one that records none is
/// resumed with a warning.
fn resume_checkpoint(
    ckpt: &CheckpointDir,
    varmap: &mut VarMap,
    run: &serde_json::Value,
) -> Result<Option<CheckpointState>> {
    let Some(state) = ckpt.read_state::<CheckpointState>()? else {
        return Ok(None);
    };
    match &state.run {
        _ if run.is_null() => {}
        None => tracing::warn!(
            dir = %ckpt.dir().display(),
            "the checkpoint does not record the settings it was written with: resumed as this run"
        ),
        Some(saved) => {
            let other = run_differences(saved, &as_read_back(run));
            if !other.is_empty() {
                return Err(DecoderTrainError::Checkpoint {
                    path: ckpt.dir().to_path_buf(),
                    message: format!(
                        "was written by a run with other {}; start over with --fresh, or write \
                         to another --out",
                        other.join(", ")
                    ),
                });
            }
        }
    }
    ckpt.load_vars(CHECKPOINT_WEIGHTS, varmap)?;
    Ok(Some(state))
}

#[cfg(test)]
mod tests;
