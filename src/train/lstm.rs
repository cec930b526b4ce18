//! Training of the landmark generators (`fc`, `lstm`, `mlp`): autoregressive rollout (no teacher
//! forcing) over sequences of varied lengths, loss `L1(lm) + W * L1(m)` with
//! `m_t = lm_t - lm_{t-1}`, Adam, a cosine learning-rate schedule, checkpoints and resume.
//!
//! Data comes through [`LandmarkBatchSource`] (the dataset adapter implements it; an in-memory
//! synthetic source, [`SyntheticLandmarks`], serves tests and benchmarks).
//!
//! * An epoch visits every sequence of the source once, in an order shuffled from
//!   `(seed, epoch)`; each batch gets one length `n` drawn uniformly from
//!   `min_frames..=max_frames`, so the model sees all lengths in the range.
//! * Learning rate at epoch `e` of `E`: `lr * (f + (1 - f) * (1 + cos(pi e / E)) / 2)`,
//!   `f = lr_final_factor` (cosine from `lr` down to `f * lr`).
//! * Gradients are clipped to global norm `clip_norm` (0 = off).
//! * Loss terms are means over frames 1..n-1 (frame 0 is `lm_0`, exact by construction), all
//!   landmarks and coordinates, in normalised units.
//! * Checkpoint directory: `model.safetensors` (weights), `model.json` ([`ModelSpec`]),
//!   `optimizer.safetensors` (Adam state), `state.json` ([`CheckpointState`]: epochs done,
//!   optimiser step, config, history) and `history.json` ([`TrainHistory`], for plots), each
//!   written to a temporary file and renamed. A run resumed after epoch `k` continues exactly as
//!   the uninterrupted run would (the shuffles are re-derived from `(seed, epoch)`). A checkpoint
//!   of another model, or of another seed, batch size, frame range, temporal weight or clip, is
//!   refused; the epochs, learning rate and validation lengths may change on a resume.

use std::path::{Path, PathBuf};
use std::time::Instant;

use candle_core::{Device, Tensor};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::adam::{Adam, AdamError, AdamParams};
use super::checkpoint::{CheckpointDir, CheckpointError, run_differences};
use super::progress::Progress;
use crate::data::Profile;
use crate::nn::landmarks::LandmarkError;
use crate::nn::landmarks::fc_lstm::LandmarkNormalizer;
use crate::nn::landmarks::{Condition, LandmarkModel, ModelSpec, Variant, read_spec};

/// Errors of landmark-generator training.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error("tensor error: {0}")]
    Candle(#[from] candle_core::Error),
    #[error(transparent)]
    Model(#[from] LandmarkError),
    #[error(transparent)]
    Optimizer(#[from] AdamError),
    #[error("data source: {0}")]
    Source(String),
    #[error("invalid training config: {0}")]
    Config(String),
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: {source}")]
    Json {
        path: PathBuf,
        source: serde_json::Error,
    },
    #[error("checkpoint {path}: {message}")]
    Checkpoint { path: PathBuf, message: String },
    #[error("loss became non-finite at epoch {epoch}, step {step}")]
    NonFinite { epoch: usize, step: u64 },
}

/// A batch of whole sequences of one length.
#[derive(Debug, Clone)]
pub struct LmBatch {
    /// Normalised landmarks `[B, n, n_landmarks, 3]`; frame 0 is each sequence's `lm_0`.
    pub lm: Tensor,
    /// Per sequence: label weights, profile and (when the data has them) the true controls.
    pub cond: Vec<Condition>,
    /// Nominal frame rate of the batch (the relative encoding depends only on `n`).
    pub fps: f32,
}

/// Where training sequences come from.
pub trait LandmarkBatchSource {
    /// Number of sequences (an epoch visits each once).
    fn len(&self) -> usize;

    /// Whether there are no sequences.
    fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Sequences `indices` (each `< len()`), resampled to `n` frames each.
    fn batch(
        &mut self,
        indices: &[usize],
        n: usize,
        device: &Device,
    ) -> Result<LmBatch, TrainError>;
}

/// Training hyper-parameters (recorded in the history and checkpoints).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LstmTrainConfig {
    pub epochs: usize,
    pub batch_size: usize,
    pub lr: f64,
    /// The schedule ends at `lr * lr_final_factor`.
    pub lr_final_factor: f64,
    /// `W` in `L1(lm) + W * L1(m)` (0.3 in the paper, 0 = off).
    pub temporal_weight: f32,
    pub seed: u64,
    pub min_frames: usize,
    pub max_frames: usize,
    /// Global gradient-norm clip (0 = off).
    pub clip_norm: f32,
    /// Lengths at which the validation loss is measured.
    pub val_lengths: Vec<usize>,
    /// Write a checkpoint every this many epochs (and always after the last).
    pub checkpoint_every: usize,
}

impl Default for LstmTrainConfig {
    fn default() -> Self {
        Self {
            epochs: 30,
            batch_size: 16,
            lr: 2e-3,
            lr_final_factor: 0.05,
            temporal_weight: 0.3,
            seed: 0,
            min_frames: 2,
            max_frames: 60,
            clip_norm: 1.0,
            val_lengths: vec![20, 25, 30],
            checkpoint_every: 1,
        }
    }
}

impl LstmTrainConfig {
    /// Checks the ranges.
    pub fn validate(&self) -> Result<(), TrainError> {
        let bad = |m: &str| Err(TrainError::Config(m.to_string()));
        if self.batch_size == 0 {
            return bad("batch size must be positive");
        }
        if !(self.lr.is_finite() && self.lr > 0.0) {
            return bad("learning rate must be finite and positive");
        }
        if !(0.0..=1.0).contains(&self.lr_final_factor) {
            return bad("lr_final_factor must be in [0, 1]");
        }
        if !(self.temporal_weight.is_finite() && self.temporal_weight >= 0.0) {
            return bad("temporal weight must be finite and >= 0");
        }
        if self.min_frames < 2 || self.max_frames < self.min_frames {
            return bad("need 2 <= min_frames <= max_frames");
        }
        if self.val_lengths.iter().any(|&n| n < 2) {
            return bad("validation lengths must be >= 2");
        }
        if !(self.clip_norm.is_finite() && self.clip_norm >= 0.0) {
            return bad("clip_norm must be finite and >= 0");
        }
        if self.checkpoint_every == 0 {
            return bad("checkpoint_every must be positive");
        }
        Ok(())
    }

    /// The learning rate of epoch `epoch` (0-based).
    pub fn lr_at(&self, epoch: usize) -> f64 {
        let progress = epoch as f64 / self.epochs.max(1) as f64;
        let cosine = 0.5 * (1.0 + (std::f64::consts::PI * progress).cos());
        self.lr * (self.lr_final_factor + (1.0 - self.lr_final_factor) * cosine)
    }
}

/// Loss terms of one batch.
#[derive(Debug, Clone)]
pub struct LossTerms {
    /// `L1(lm) + W * L1(m)` (a scalar tensor in the graph).
    pub total: Tensor,
    pub l1_lm: f32,
    pub l1_m: f32,
}

/// `L1(lm) + W * L1(m)` between predicted and target `[B, n, L, 3]` over frames 1..n-1.
pub fn lstm_loss(
    pred: &Tensor,
    target: &Tensor,
    temporal_weight: f32,
) -> Result<LossTerms, TrainError> {
    if pred.dims() != target.dims() || pred.rank() != 4 || pred.dim(1)? < 2 {
        return Err(TrainError::Source(format!(
            "prediction {:?} and target {:?} must be equal [B, n>=2, L, 3]",
            pred.dims(),
            target.dims()
        )));
    }
    let n = pred.dim(1)?;
    let p = pred.narrow(1, 1, n - 1)?;
    let t = target.narrow(1, 1, n - 1)?;
    let l1_lm = (&p - &t)?.abs()?.mean_all()?;
    let mp = (&p - pred.narrow(1, 0, n - 1)?)?;
    let mt = (&t - target.narrow(1, 0, n - 1)?)?;
    let l1_m = (mp - mt)?.abs()?.mean_all()?;
    let total = (&l1_lm + (&l1_m * temporal_weight as f64)?)?;
    Ok(LossTerms {
        l1_lm: l1_lm.to_scalar::<f32>()?,
        l1_m: l1_m.to_scalar::<f32>()?,
        total,
    })
}

/// One epoch's figures.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpochRecord {
    /// 1-based epoch number.
    pub epoch: usize,
    pub lr: f64,
    pub steps: usize,
    pub train_loss: f32,
    pub train_l1_lm: f32,
    pub train_l1_m: f32,
    pub val_loss: Option<f32>,
    pub val_l1_lm: Option<f32>,
    pub seconds: f32,
}

/// Per-epoch history of a run (written as `history.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainHistory {
    pub variant: Variant,
    pub config: LstmTrainConfig,
    pub parameters: usize,
    pub epochs: Vec<EpochRecord>,
}

/// What `state.json` in a checkpoint directory holds.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CheckpointState {
    pub epochs_done: usize,
    pub optimizer_step: u64,
    pub history: TrainHistory,
}

/// Mean loss of a source at fixed lengths.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EvalStats {
    pub loss: f32,
    pub l1_lm: f32,
}

/// Figures of one training step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepStats {
    pub loss: f32,
    pub l1_lm: f32,
    pub l1_m: f32,
    pub grad_norm: f32,
}

/// Trains one [`LandmarkModel`] (its variables are updated in place).
pub struct LstmTrainer<'a> {
    model: &'a LandmarkModel,
    cfg: LstmTrainConfig,
    adam: Adam,
    history: TrainHistory,
    checkpoint: Option<CheckpointDir>,
    progress: Option<bool>,
}

/// The files of a landmark-generator checkpoint directory.
const CHECKPOINT_WEIGHTS: &str = "model.safetensors";
const CHECKPOINT_SPEC: &str = "model.json";
const CHECKPOINT_ADAM: &str = "optimizer.safetensors";
const CHECKPOINT_HISTORY: &str = "history.json";
const CHECKPOINT_STATE: &str = "state.json";

impl<'a> LstmTrainer<'a> {
    /// A trainer starting at epoch 0.
    pub fn new(model: &'a LandmarkModel, cfg: LstmTrainConfig) -> Result<Self, TrainError> {
        cfg.validate()?;
        let params = AdamParams {
            lr: cfg.lr,
            ..AdamParams::default()
        };
        let adam = Adam::new(model.named_vars(), params)?;
        let history = TrainHistory {
            variant: model.spec().variant,
            config: cfg.clone(),
            parameters: model.parameter_count(),
            epochs: Vec::new(),
        };
        Ok(Self {
            model,
            cfg,
            adam,
            history,
            checkpoint: None,
            progress: None,
        })
    }

    /// Checkpoint into `dir` (created if needed); with `resume`, continue from the checkpoint
    /// there if one exists (its model spec must equal this model's).
    pub fn with_checkpoints(mut self, dir: &Path, resume: bool) -> Result<Self, TrainError> {
        let checkpoint = CheckpointDir::create(dir, CHECKPOINT_STATE)?;
        if resume && checkpoint.has_state() {
            self.resume_from(&checkpoint)?;
        }
        self.checkpoint = Some(checkpoint);
        Ok(self)
    }

    /// Force the progress bar on or off (default: on when stderr is a terminal).
    pub fn with_progress(mut self, show: bool) -> Self {
        self.progress = Some(show);
        self
    }

    /// Epochs completed so far (non-zero after a resume).
    pub fn epochs_done(&self) -> usize {
        self.history.epochs.len()
    }

    /// The history so far.
    pub fn history(&self) -> &TrainHistory {
        &self.history
    }

    /// One optimisation step on `batch` at the current learning rate.
    pub fn train_step(&mut self, batch: &LmBatch) -> Result<StepStats, TrainError> {
        let lm0 = first_frame(&batch.lm)?;
        let n = batch.lm.dim(1)?;
        let pred = self.model.rollout_with(&lm0, &batch.cond, n, batch.fps)?;
        let terms = lstm_loss(&pred, &batch.lm, self.cfg.temporal_weight)?;
        let loss = terms.total.to_scalar::<f32>()?;
        if !loss.is_finite() {
            return Err(TrainError::NonFinite {
                epoch: self.epochs_done() + 1,
                step: self.adam.step_count(),
            });
        }
        let grads = terms.total.backward()?;
        let grad_norm = self.adam.grad_norm(&grads)?;
        let clip = self.cfg.clip_norm;
        let scale = if clip > 0.0 && grad_norm > clip {
            (clip / grad_norm) as f64
        } else {
            1.0
        };
        self.adam.step(&grads, scale)?;
        Ok(StepStats {
            loss,
            l1_lm: terms.l1_lm,
            l1_m: terms.l1_m,
            grad_norm,
        })
    }

    /// Mean loss over every sequence of `source` at each of `lengths` (no update).
    pub fn evaluate(
        &self,
        source: &mut dyn LandmarkBatchSource,
        lengths: &[usize],
    ) -> Result<EvalStats, TrainError> {
        evaluate(
            self.model,
            source,
            lengths,
            self.cfg.batch_size,
            self.cfg.temporal_weight,
        )
    }

    /// Trains up to `cfg.epochs` (from where a resume left off); returns the full history.
    pub fn run(
        &mut self,
        train: &mut dyn LandmarkBatchSource,
        mut val: Option<&mut dyn LandmarkBatchSource>,
    ) -> Result<TrainHistory, TrainError> {
        if train.is_empty() {
            return Err(TrainError::Source(
                "the training source has no sequences".into(),
            ));
        }
        let device = self.model.device();
        let steps_per_epoch = train.len().div_ceil(self.cfg.batch_size);
        let start = self.epochs_done();
        let total_steps = (self.cfg.epochs.saturating_sub(start) * steps_per_epoch) as u64;
        let progress = Progress::new(total_steps, self.progress);
        for epoch in start..self.cfg.epochs {
            let began = Instant::now();
            let lr = self.cfg.lr_at(epoch);
            self.adam.set_lr(lr);
            let mut rng = epoch_rng(self.cfg.seed, epoch);
            let mut order: Vec<usize> = (0..train.len()).collect();
            order.shuffle(&mut rng);
            let mut sums = [0f64; 3];
            let mut seen = 0usize;
            for chunk in order.chunks(self.cfg.batch_size) {
                let n = rng.random_range(self.cfg.min_frames..=self.cfg.max_frames);
                let batch = train.batch(chunk, n, &device)?;
                let stats = self.train_step(&batch)?;
                let w = chunk.len() as f64;
                sums[0] += stats.loss as f64 * w;
                sums[1] += stats.l1_lm as f64 * w;
                sums[2] += stats.l1_m as f64 * w;
                seen += chunk.len();
                progress.step(|| {
                    format!(
                        "epoch {}/{} loss {:.5}",
                        epoch + 1,
                        self.cfg.epochs,
                        sums[0] / seen as f64
                    )
                });
            }
            let val_stats = match val.as_deref_mut() {
                Some(v) if !v.is_empty() && !self.cfg.val_lengths.is_empty() => {
                    let lengths = self.cfg.val_lengths.clone();
                    Some(self.evaluate(v, &lengths)?)
                }
                _ => None,
            };
            let seen = seen.max(1) as f64;
            let record = EpochRecord {
                epoch: epoch + 1,
                lr,
                steps: steps_per_epoch,
                train_loss: (sums[0] / seen) as f32,
                train_l1_lm: (sums[1] / seen) as f32,
                train_l1_m: (sums[2] / seen) as f32,
                val_loss: val_stats.map(|s| s.loss),
                val_l1_lm: val_stats.map(|s| s.l1_lm),
                seconds: began.elapsed().as_secs_f32(),
            };
            progress.log(|| self.log_epoch(&record));
            self.history.epochs.push(record);
            let last = epoch + 1 == self.cfg.epochs;
            if last || (epoch + 1).is_multiple_of(self.cfg.checkpoint_every) {
                self.write_checkpoint()?;
            }
        }
        progress.finish();
        Ok(self.history.clone())
    }

    fn log_epoch(&self, r: &EpochRecord) {
        tracing::info!(
            "epoch {}/{} lr {:.2e} train loss {:.5} (l1 lm {:.5}, l1 m {:.5}){} in {:.1}s",
            r.epoch,
            self.cfg.epochs,
            r.lr,
            r.train_loss,
            r.train_l1_lm,
            r.train_l1_m,
            r.val_loss
                .map(|v| format!(", val loss {v:.5}"))
                .unwrap_or_default(),
            r.seconds
        );
    }

    fn write_checkpoint(&self) -> Result<(), TrainError> {
        let Some(ckpt) = &self.checkpoint else {
            return Ok(());
        };
        ckpt.save_vars(CHECKPOINT_WEIGHTS, self.model.varmap())?;
        ckpt.replace::<TrainError, _>(CHECKPOINT_SPEC, |p| Ok(self.model.save_spec(p)?))?;
        ckpt.save_optimizer(CHECKPOINT_ADAM, &self.adam)?;
        let state = CheckpointState {
            epochs_done: self.epochs_done(),
            optimizer_step: self.adam.step_count(),
            history: self.history.clone(),
        };
        ckpt.finish(CHECKPOINT_HISTORY, &self.history, &state)?;
        tracing::debug!("checkpoint written to {}", ckpt.dir().display());
        Ok(())
    }

    fn resume_from(&mut self, ckpt: &CheckpointDir) -> Result<(), TrainError> {
        let state_path = ckpt.path(CHECKPOINT_STATE);
        let state: CheckpointState = ckpt.read_state()?.ok_or_else(|| TrainError::Checkpoint {
            path: state_path.clone(),
            message: "is missing".into(),
        })?;
        let spec_path = ckpt.path(CHECKPOINT_SPEC);
        let spec = read_spec(&spec_path)?;
        if &spec != self.model.spec() {
            return Err(TrainError::Checkpoint {
                path: spec_path,
                message: format!(
                    "checkpoint is a different model ({} {:?}); use another directory or start fresh",
                    spec.variant, spec.config
                ),
            });
        }
        if state.history.epochs.len() != state.epochs_done {
            return Err(TrainError::Checkpoint {
                path: state_path,
                message: "history length disagrees with epochs_done".into(),
            });
        }
        let other = run_differences(&trajectory(&state.history.config), &trajectory(&self.cfg));
        if !other.is_empty() {
            return Err(TrainError::Checkpoint {
                path: state_path,
                message: format!(
                    "was written by a run with other {}; start over with --fresh",
                    other.join(", ")
                ),
            });
        }
        ckpt.load_vars(CHECKPOINT_WEIGHTS, self.model.varmap())?;
        self.adam.load_state(&ckpt.path(CHECKPOINT_ADAM))?;
        if self.adam.step_count() != state.optimizer_step {
            return Err(TrainError::Checkpoint {
                path: state_path,
                message: "optimizer step disagrees with optimizer.safetensors".into(),
            });
        }
        if state.history.config != self.cfg {
            tracing::warn!(
                "resuming with a changed schedule (epochs, learning rate, checkpoints or \
                 validation lengths); the new one applies"
            );
        }
        self.history.epochs = state.history.epochs;
        tracing::info!(
            "resumed from {} after epoch {}",
            ckpt.dir().display(),
            state.epochs_done
        );
        Ok(())
    }
}

/// The settings of a run that make it another run (the seed, the batches and the loss), for
/// [`run_differences`] (both sides made here from typed configs, so compared exactly): the schedule (epochs, learning rate), the checkpoint
/// interval and the validation lengths may change on a resume.
fn trajectory(cfg: &LstmTrainConfig) -> serde_json::Value {
    serde_json::json!({
        "seed": cfg.seed,
        "batch size": cfg.batch_size,
        "frame range": [cfg.min_frames, cfg.max_frames],
        "temporal weight": cfg.temporal_weight,
        "gradient clip": cfg.clip_norm,
    })
}

/// Mean loss of `model` over every sequence of `source` at each of `lengths`.
pub fn evaluate(
    model: &LandmarkModel,
    source: &mut dyn LandmarkBatchSource,
    lengths: &[usize],
    batch_size: usize,
    temporal_weight: f32,
) -> Result<EvalStats, TrainError> {
    let device = model.device();
    let indices: Vec<usize> = (0..source.len()).collect();
    let (mut loss, mut l1, mut count) = (0f64, 0f64, 0f64);
    for &n in lengths {
        for chunk in indices.chunks(batch_size.max(1)) {
            let batch = source.batch(chunk, n, &device)?;
            let lm0 = first_frame(&batch.lm)?;
            let pred = model.rollout_with(&lm0, &batch.cond, n, batch.fps)?;
            let terms = lstm_loss(&pred.detach(), &batch.lm, temporal_weight)?;
            let w = chunk.len() as f64;
            loss += terms.total.to_scalar::<f32>()? as f64 * w;
            l1 += terms.l1_lm as f64 * w;
            count += w;
        }
    }
    let count = count.max(1.0);
    Ok(EvalStats {
        loss: (loss / count) as f32,
        l1_lm: (l1 / count) as f32,
    })
}

/// `lm[:, 0]` as `[B, L, 3]`.
pub fn first_frame(lm: &Tensor) -> Result<Tensor, TrainError> {
    if lm.rank() != 4 {
        return Err(TrainError::Source(format!(
            "landmark batch must be [B, n, L, 3], got {:?}",
            lm.dims()
        )));
    }
    Ok(lm.narrow(1, 0, 1)?.squeeze(1)?)
}

fn epoch_rng(seed: u64, epoch: usize) -> ChaCha8Rng {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(epoch as u64);
    rng
}

impl From<crate::files::FileError> for TrainError {
    fn from(e: crate::files::FileError) -> Self {
        TrainError::Io {
            path: e.path,
            source: e.source,
        }
    }
}

fn write_json<T: Serialize>(path: &Path, value: &T) -> Result<(), TrainError> {
    Ok(crate::files::write_json(path, value)?)
}

/// A JSON file (the tests read checkpoint files with it).
#[cfg(test)]
fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T, TrainError> {
    Ok(super::checkpoint::read_json(path)?)
}

impl From<CheckpointError> for TrainError {
    fn from(e: CheckpointError) -> Self {
        match e {
            CheckpointError::File(e) => e.into(),
            CheckpointError::Json { path, source } => TrainError::Json { path, source },
            CheckpointError::Tensors { path, message } => TrainError::Checkpoint { path, message },
            CheckpointError::Optimizer(e) => TrainError::Optimizer(e),
        }
    }
}

/// Writes a history as JSON (for plots).
pub fn save_history(path: &Path, history: &TrainHistory) -> Result<(), TrainError> {
    write_json(path, history)
}

/// A complete training job: train, then save the final model beside its provenance.
#[derive(Debug, Clone)]
pub struct LstmJob {
    pub spec: ModelSpec,
    pub train: LstmTrainConfig,
    /// Checkpoint directory (resumed from when `resume` and a checkpoint exists).
    pub checkpoint_dir: PathBuf,
    pub resume: bool,
    /// Final weights (safetensors); the spec goes to `<stem>.json`, the provenance to
    /// `<stem>.training.json`, the history to `<stem>.history.json`.
    pub out_weights: PathBuf,
    /// Label names in index order (recorded in the provenance).
    pub labels: Vec<String>,
    /// Progress bar override (default: on when stderr is a terminal).
    pub progress: Option<bool>,
}

/// `<stem>.training.json`: how a saved generator was made.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct LstmProvenance {
    pub variant: Variant,
    pub config: LstmTrainConfig,
    pub normalizer: Option<LandmarkNormalizer>,
    pub labels: Vec<String>,
    pub parameters: usize,
    pub epochs: usize,
    pub final_train_loss: Option<f32>,
    pub final_val_loss: Option<f32>,
    /// Wall time of this invocation (a resumed run counts only its own part).
    pub wall_seconds: f32,
}

/// Files written by [`run_job`].
#[derive(Debug, Clone)]
pub struct LstmJobOutput {
    pub weights: PathBuf,
    pub spec: PathBuf,
    pub provenance: PathBuf,
    pub history_path: PathBuf,
    pub history: TrainHistory,
}

/// Sibling of `weights` with its extension replaced by `suffix` (e.g. `json`, `history.json`).
pub fn sibling(weights: &Path, suffix: &str) -> PathBuf {
    weights.with_extension(suffix)
}

/// Trains `job.spec` on `train` (validating on `val`), then writes the weights, spec,
/// provenance and history.
pub fn run_job(
    job: &LstmJob,
    train: &mut dyn LandmarkBatchSource,
    val: Option<&mut dyn LandmarkBatchSource>,
) -> Result<LstmJobOutput, TrainError> {
    let began = Instant::now();
    let model = LandmarkModel::new(job.spec.clone(), &Device::Cpu, job.train.seed)?;
    tracing::info!(
        "training {} ({} parameters) on {} sequences, {} epochs",
        job.spec.variant,
        model.parameter_count(),
        train.len(),
        job.train.epochs
    );
    let mut trainer = LstmTrainer::new(&model, job.train.clone())?
        .with_checkpoints(&job.checkpoint_dir, job.resume)?;
    if let Some(show) = job.progress {
        trainer = trainer.with_progress(show);
    }
    let history = trainer.run(train, val)?;
    if let Some(parent) = job
        .out_weights
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
    {
        std::fs::create_dir_all(parent).map_err(|source| TrainError::Io {
            path: parent.to_path_buf(),
            source,
        })?;
    }
    let out = LstmJobOutput {
        weights: job.out_weights.clone(),
        spec: sibling(&job.out_weights, "json"),
        provenance: sibling(&job.out_weights, "training.json"),
        history_path: sibling(&job.out_weights, "history.json"),
        history: history.clone(),
    };
    model.save_weights(&out.weights)?;
    model.save_spec(&out.spec)?;
    let provenance = LstmProvenance {
        variant: job.spec.variant,
        config: job.train.clone(),
        normalizer: job.spec.normalizer,
        labels: job.labels.clone(),
        parameters: model.parameter_count(),
        epochs: history.epochs.len(),
        final_train_loss: history.epochs.last().map(|e| e.train_loss),
        final_val_loss: history.epochs.last().and_then(|e| e.val_loss),
        wall_seconds: began.elapsed().as_secs_f32(),
    };
    write_json(&out.provenance, &provenance)?;
    write_json(&out.history_path, &history)?;
    tracing::info!(
        "saved {} in {:.1}s",
        out.weights.display(),
        provenance.wall_seconds
    );
    Ok(out)
}

/// One sequence as a dataset returns it: `n` frames of landmarks in world units.
#[derive(Debug, Clone, PartialEq)]
pub struct SampledLandmarks {
    pub frames: Vec<Vec<[f32; 3]>>,
    pub cond: Condition,
}

/// The error a sampling closure may return.
pub type SampleError = Box<dyn std::error::Error + Send + Sync>;

/// A [`LandmarkBatchSource`] over a list of dataset sequence ids and a sampling closure
/// `(sequence id, n) -> SampledLandmarks`; it checks the shapes, normalises every point and packs
/// the batch. The adapter for `fc4dfs::data::Dataset::sample_landmarks`.
pub struct FnSource<F> {
    sequences: Vec<usize>,
    n_landmarks: usize,
    normalizer: LandmarkNormalizer,
    fps: f32,
    sample: F,
}

impl<F> FnSource<F>
where
    F: FnMut(usize, usize) -> Result<SampledLandmarks, SampleError>,
{
    /// Batches over `sequences` (ids passed to `sample`), `n_landmarks` points per frame.
    pub fn new(
        sequences: Vec<usize>,
        n_landmarks: usize,
        normalizer: LandmarkNormalizer,
        sample: F,
    ) -> Self {
        Self {
            sequences,
            n_landmarks,
            normalizer,
            fps: 30.0,
            sample,
        }
    }
}

impl<F> LandmarkBatchSource for FnSource<F>
where
    F: FnMut(usize, usize) -> Result<SampledLandmarks, SampleError>,
{
    fn len(&self) -> usize {
        self.sequences.len()
    }

    fn batch(
        &mut self,
        indices: &[usize],
        n: usize,
        device: &Device,
    ) -> Result<LmBatch, TrainError> {
        let mut data: Vec<f32> = Vec::with_capacity(indices.len() * n * self.n_landmarks * 3);
        let mut cond = Vec::with_capacity(indices.len());
        for &i in indices {
            let seq = *self
                .sequences
                .get(i)
                .ok_or_else(|| TrainError::Source(format!("batch index {i} out of range")))?;
            let s = (self.sample)(seq, n)
                .map_err(|e| TrainError::Source(format!("sequence {seq}: {e}")))?;
            if s.frames.len() != n || s.frames.iter().any(|f| f.len() != self.n_landmarks) {
                return Err(TrainError::Source(format!(
                    "sequence {seq}: expected {n} frames of {} landmarks",
                    self.n_landmarks
                )));
            }
            for p in s.frames.iter().flatten() {
                if p.iter().any(|v| !v.is_finite()) {
                    return Err(TrainError::Source(format!(
                        "sequence {seq}: non-finite landmark"
                    )));
                }
                data.extend(self.normalizer.normalize(*p));
            }
            cond.push(s.cond);
        }
        let lm = Tensor::from_vec(data, (indices.len(), n, self.n_landmarks, 3), device)?;
        Ok(LmBatch {
            lm,
            cond,
            fps: self.fps,
        })
    }
}

/// Synthetic landmark sequences in continuous time (any length): per identity a jittered
/// neutral, per label a displacement field, per sequence an intensity and an apex time; the
/// `return` profile rises to the apex and comes back, `hold` rises and stays. Identity-aware:
/// the displacement is scaled per identity.
#[derive(Debug, Clone)]
pub struct SyntheticLandmarks {
    n_landmarks: usize,
    neutrals: Vec<Vec<[f32; 3]>>,
    identity_gain: Vec<f32>,
    directions: Vec<Vec<[f32; 3]>>,
    sequences: Vec<SyntheticSequence>,
    fps: f32,
}

#[derive(Debug, Clone, Copy)]
struct SyntheticSequence {
    identity: usize,
    label: usize,
    profile: usize,
    intensity: f32,
    apex: f32,
}

impl SyntheticLandmarks {
    /// `identities x labels x 2 profiles` sequences of `n_landmarks` points, from `seed`.
    pub fn new(identities: usize, labels: usize, n_landmarks: usize, seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let base: Vec<[f32; 3]> = (0..n_landmarks)
            .map(|_| std::array::from_fn(|_| rng.random_range(-1.0f32..1.0)))
            .collect();
        let neutrals = (0..identities)
            .map(|_| {
                base.iter()
                    .map(|p| std::array::from_fn(|k| p[k] + rng.random_range(-0.1f32..0.1)))
                    .collect()
            })
            .collect();
        let identity_gain = (0..identities)
            .map(|_| rng.random_range(0.7f32..1.3))
            .collect();
        let directions = (0..labels)
            .map(|_| {
                (0..n_landmarks)
                    .map(|_| std::array::from_fn(|_| rng.random_range(-0.3f32..0.3)))
                    .collect()
            })
            .collect();
        let mut sequences = Vec::new();
        for identity in 0..identities {
            for label in 0..labels {
                for profile in 0..2 {
                    sequences.push(SyntheticSequence {
                        identity,
                        label,
                        profile,
                        intensity: rng.random_range(0.7f32..1.2),
                        apex: rng.random_range(0.35f32..0.65),
                    });
                }
            }
        }
        Self {
            n_landmarks,
            neutrals,
            identity_gain,
            directions,
            sequences,
            fps: 30.0,
        }
    }

    /// The motion weight at normalised time `t` in [0, 1].
    fn weight(seq: &SyntheticSequence, t: f32) -> f32 {
        let smooth = |x: f32| {
            let x = x.clamp(0.0, 1.0);
            x * x * (3.0 - 2.0 * x)
        };
        let rise = smooth(t / seq.apex);
        if seq.profile == 0 && t > seq.apex {
            smooth((1.0 - t) / (1.0 - seq.apex))
        } else {
            rise
        }
    }

    /// Landmarks of sequence `index` at normalised time `t`.
    pub fn landmarks_at(&self, index: usize, t: f32) -> Option<Vec<[f32; 3]>> {
        let seq = self.sequences.get(index)?;
        let w = seq.intensity * self.identity_gain[seq.identity] * Self::weight(seq, t);
        let neutral = &self.neutrals[seq.identity];
        let dir = &self.directions[seq.label];
        Some(
            neutral
                .iter()
                .zip(dir)
                .map(|(p, d)| std::array::from_fn(|k| p[k] + w * d[k]))
                .collect(),
        )
    }
}

impl LandmarkBatchSource for SyntheticLandmarks {
    fn len(&self) -> usize {
        self.sequences.len()
    }

    fn batch(
        &mut self,
        indices: &[usize],
        n: usize,
        device: &Device,
    ) -> Result<LmBatch, TrainError> {
        if n < 2 {
            return Err(TrainError::Source(format!("need n >= 2 frames, got {n}")));
        }
        let mut data: Vec<f32> = Vec::with_capacity(indices.len() * n * self.n_landmarks * 3);
        let mut cond = Vec::with_capacity(indices.len());
        for &i in indices {
            let seq = self
                .sequences
                .get(i)
                .ok_or_else(|| TrainError::Source(format!("sequence {i} out of range")))?;
            cond.push(Condition::pure(
                seq.label,
                self.directions.len(),
                Profile::ALL[seq.profile % 2],
            ));
            for f in 0..n {
                let t = f as f32 / (n - 1) as f32;
                let lm = self
                    .landmarks_at(i, t)
                    .ok_or_else(|| TrainError::Source(format!("sequence {i} out of range")))?;
                data.extend(lm.iter().flatten());
            }
        }
        let lm = Tensor::from_vec(data, (indices.len(), n, self.n_landmarks, 3), device)?;
        Ok(LmBatch {
            lm,
            cond,
            fps: self.fps,
        })
    }
}

#[cfg(test)]
mod tests;
