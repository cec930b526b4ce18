//! Expression classifier for the CA metric: a bidirectional LSTM over landmark-displacement sequences.
//!
//! Input: `[B, n, 68*3]` landmark displacements from the sequence's first frame
//! (normalised units). Each direction's hidden states are mean-pooled over time,
//! the two pools are concatenated, and a linear head gives label logits.

use candle_core::{D, DType, Device, Result, Tensor};
use candle_nn::rnn::{Direction, LSTM, LSTMConfig, RNN};
use candle_nn::{Linear, Module, Optimizer, VarBuilder, VarMap};
use serde::{Deserialize, Serialize};

use super::init::seeded_var_builder;

/// Hyper-parameters of the classifier (stored in the bundle manifest).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct ClassifierConfig {
    pub landmark_count: usize,
    pub n_labels: usize,
    pub proj_dim: usize,
    pub hidden: usize,
}

impl Default for ClassifierConfig {
    fn default() -> Self {
        Self {
            landmark_count: 68,
            n_labels: 18,
            proj_dim: 64,
            hidden: 64,
        }
    }
}

/// The bidirectional LSTM classifier.
pub struct ExpressionClassifier {
    cfg: ClassifierConfig,
    proj: Linear,
    forward: LSTM,
    backward: LSTM,
    head: Linear,
}

impl ExpressionClassifier {
    pub fn new(cfg: &ClassifierConfig, vb: VarBuilder) -> Result<Self> {
        let in_dim = cfg.landmark_count * 3;
        let proj = candle_nn::linear(in_dim, cfg.proj_dim, vb.pp("proj"))?;
        let fwd_cfg = LSTMConfig::default();
        let bwd_cfg = LSTMConfig {
            direction: Direction::Backward,
            ..LSTMConfig::default()
        };
        let forward = candle_nn::lstm(cfg.proj_dim, cfg.hidden, fwd_cfg, vb.pp("lstm"))?;
        let backward = candle_nn::lstm(cfg.proj_dim, cfg.hidden, bwd_cfg, vb.pp("lstm"))?;
        let head = candle_nn::linear(2 * cfg.hidden, cfg.n_labels, vb.pp("head"))?;
        Ok(Self {
            cfg: cfg.clone(),
            proj,
            forward,
            backward,
            head,
        })
    }

    pub fn config(&self) -> &ClassifierConfig {
        &self.cfg
    }

    /// Label logits `[B, n_labels]` for displacement sequences `[B, n, L*3]`.
    pub fn logits(&self, disp: &Tensor) -> Result<Tensor> {
        let (_b, n, _f) = disp.dims3()?;
        let x = self.proj.forward(disp)?.tanh()?;
        let fwd = self.forward.states_to_tensor(&self.forward.seq(&x)?)?;
        let rev_idx = Tensor::arange_step(n as i64 - 1, -1, -1, disp.device())?;
        let x_rev = x.index_select(&rev_idx, 1)?;
        let bwd = self
            .backward
            .states_to_tensor(&self.backward.seq(&x_rev)?)?;
        let pooled = Tensor::cat(&[fwd.mean(1)?, bwd.mean(1)?], D::Minus1)?;
        self.head.forward(&pooled)
    }

    /// Predicted label index per sequence.
    pub fn predict(&self, disp: &Tensor) -> Result<Vec<u32>> {
        self.logits(disp)?.argmax(D::Minus1)?.to_vec1::<u32>()
    }
}

/// One training batch: displacement sequences of one length and their labels.
pub struct ClassifierBatch {
    pub disp: Tensor,
    pub labels: Tensor,
}

/// Optimiser settings of [`train`].
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ClassifierTrainConfig {
    pub steps: usize,
    pub lr: f64,
}

/// Train with Adam on cross-entropy; `next_batch(step)` supplies the data.
/// Returns the loss of every step.
pub fn train(
    model: &ExpressionClassifier,
    varmap: &VarMap,
    cfg: &ClassifierTrainConfig,
    mut next_batch: impl FnMut(usize) -> Result<ClassifierBatch>,
    mut on_step: impl FnMut(usize, f32),
) -> Result<Vec<f32>> {
    let params = candle_nn::ParamsAdamW {
        lr: cfg.lr,
        weight_decay: 0.0,
        ..Default::default()
    };
    let mut opt = candle_nn::AdamW::new(varmap.all_vars(), params)?;
    let mut losses = Vec::with_capacity(cfg.steps);
    for step in 0..cfg.steps {
        let batch = next_batch(step)?;
        let logits = model.logits(&batch.disp)?;
        let loss = candle_nn::loss::cross_entropy(&logits, &batch.labels)?;
        opt.backward_step(&loss)?;
        let value = loss.to_scalar::<f32>()?;
        losses.push(value);
        on_step(step, value);
    }
    Ok(losses)
}

/// A fresh classifier with its variables on the CPU, drawn from `seed`: the same seed gives the
/// same weights.
pub fn build(cfg: &ClassifierConfig, seed: u64) -> Result<(ExpressionClassifier, VarMap)> {
    let (varmap, vb) = seeded_var_builder(seed, DType::F32, &Device::Cpu);
    let model = ExpressionClassifier::new(cfg, vb)?;
    Ok((model, varmap))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::test_support::var_values;

    fn tiny() -> ClassifierConfig {
        ClassifierConfig {
            landmark_count: 2,
            n_labels: 3,
            proj_dim: 8,
            hidden: 8,
        }
    }

    /// Class k moves landmark coordinate k linearly over time: separable by design.
    fn toy_batch(n: usize) -> Result<ClassifierBatch> {
        let labels: Vec<u32> = (0..6).map(|i| i % 3).collect();
        let mut data = Vec::new();
        for &l in &labels {
            for t in 0..n {
                for f in 0..6 {
                    data.push(if f == l as usize {
                        t as f32 / n as f32
                    } else {
                        0.0
                    });
                }
            }
        }
        Ok(ClassifierBatch {
            disp: Tensor::from_vec(data, (6, n, 6), &Device::Cpu)?,
            labels: Tensor::new(labels.as_slice(), &Device::Cpu)?,
        })
    }

    #[test]
    fn the_same_seed_builds_the_same_weights_and_another_seed_others() -> Result<()> {
        let weights = |seed| build(&tiny(), seed).map(|(_, vars)| var_values(&vars));
        assert_eq!(weights(7)?, weights(7)?);
        assert_ne!(weights(7)?, weights(8)?);
        Ok(())
    }

    #[test]
    fn logits_shape_and_length_independence() -> Result<()> {
        let (m, _) = build(&tiny(), 0)?;
        for n in [2, 5, 17] {
            let b = toy_batch(n)?;
            assert_eq!(m.logits(&b.disp)?.dims(), &[6, 3]);
        }
        Ok(())
    }

    #[test]
    fn training_learns_a_separable_toy_task_and_grads_reach_all_params() -> Result<()> {
        let (m, varmap) = build(&tiny(), 0)?;
        let b = toy_batch(8)?;
        let loss = candle_nn::loss::cross_entropy(&m.logits(&b.disp)?, &b.labels)?;
        let grads = loss.backward()?;
        for var in varmap.all_vars() {
            let g = grads
                .get(var.as_tensor())
                .expect("every parameter has a gradient");
            assert!(g.abs()?.sum_all()?.to_scalar::<f32>()? > 0.0);
        }
        let cfg = ClassifierTrainConfig {
            steps: 150,
            lr: 1e-2,
        };
        let losses = train(&m, &varmap, &cfg, |_| toy_batch(8), |_, _| {})?;
        assert!(losses[losses.len() - 1] < 0.2 * losses[0], "{losses:?}");
        let pred = m.predict(&b.disp)?;
        assert_eq!(pred, b.labels.to_vec1::<u32>()?);
        Ok(())
    }

    #[test]
    fn save_and_load_give_identical_logits() -> Result<()> {
        let (m, varmap) = build(&tiny(), 0)?;
        let dir = tempfile::tempdir().map_err(candle_core::Error::wrap)?;
        let path = dir.path().join("classifier.safetensors");
        varmap.save(&path)?;
        let tensors = candle_core::safetensors::load(&path, &Device::Cpu)?;
        let vb = VarBuilder::from_tensors(tensors, DType::F32, &Device::Cpu);
        let loaded = ExpressionClassifier::new(&tiny(), vb)?;
        let b = toy_batch(7)?;
        let a = m.logits(&b.disp)?.to_vec2::<f32>()?;
        let c = loaded.logits(&b.disp)?.to_vec2::<f32>()?;
        assert_eq!(a, c);
        Ok(())
    }
}
